"""Windows painted onto the faces the camera drew, without touching depth or labels: vehicle
windows (side windows and windscreens, a bus's window band, a truck's cab) and a grid of
windows on building facades. Every window is a rectangle in its face's plane that
raster.decals_kernel paints, in the face's glass slot (with the face's trainId), over the
pixels that show the face's own slot, so a window never leaks past its face. Faces nearest the
camera get windows first, as long as the frame's windows fit MAX_DECALS (each window costs
about a microsecond and a half; facades beyond have none)."""

from __future__ import annotations

import numpy as np

from pipeline.classes import TRAIN_ID
from pipeline.sim import look
from pipeline.sim.look import sky_colours, unit_hash

T = TRAIN_ID
# vehicle windows: (along from, along to) as fractions of the face's width and (from, to) of
# the vehicle's height, on long faces (> LONG_M) and short ones; zeros: none
VEHICLE_WINDOWS = {
    T["car"]: ((0.2, 0.8, 0.56, 0.9), (0.1, 0.9, 0.56, 0.9)),
    T["bus"]: ((0.04, 0.96, 0.42, 0.86), (0.08, 0.92, 0.4, 0.86)),
    T["truck"]: ((0.0, 0.0, 0.0, 0.0), (0.12, 0.88, 0.55, 0.85)),
}
_HAS_WINDOWS = np.zeros(256, bool)
_HAS_WINDOWS[[*VEHICLE_WINDOWS, T["building"]]] = True
_VEHICLE = np.zeros((256, 2, 4))
for _cls, _spec in VEHICLE_WINDOWS.items():
    _VEHICLE[_cls] = _spec
LONG_M = 2.6
MAX_DECALS = 300               # per frame, nearest faces first; beyond, facades and vehicles have none
WINDOW_MIN_PX = 3.0            # facades whose windows would be less tall than this on screen get none
_DARK = np.array([34.0, 38.0, 46.0])


def _rects(a: np.ndarray, b: np.ndarray, zb: np.ndarray, u: np.ndarray, h: np.ndarray) -> np.ndarray:
    """World quads (n, 4, 3) on the vertical faces from a to b (n, 2) standing on z = zb:
    along [u0, u1] metres from a, heights [h0, h1] metres above zb (u, h: (n, 2))."""
    d = b - a
    t = d / np.sqrt(d[:, :1] ** 2 + d[:, 1:] ** 2)
    out = np.empty((len(a), 4, 3))
    out[:, 0, :2] = out[:, 3, :2] = a + u[:, :1] * t
    out[:, 1, :2] = out[:, 2, :2] = a + u[:, 1:] * t
    out[:, :2, 2] = (zb - h[:, 1])[:, None]
    out[:, 2:, 2] = (zb - h[:, 0])[:, None]
    return out


def _object_windows(world, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per object of `world`: storey height (2.9-3.6 m) and window column pitch (2.6-4 m) of a
    building, and its glass colour (vehicles: kind 0, buildings: one of kinds 1-3)."""
    k = np.arange(len(world.train_id))
    storey, pitch = 2.9 + 0.7 * unit_hash(k, seed, 20), 2.6 + 1.4 * unit_hash(k, seed, 21)
    kind = np.where(world.train_id == T["building"], 1 + (unit_hash(k, seed, 23) * 3).astype(np.int64), 0)
    return storey, pitch, glass(k, kind, seed)


def _grid(L: np.ndarray, Hh: np.ndarray, storey: np.ndarray, pitch: np.ndarray, depth: np.ndarray, fy: float):
    """Facade grids: (columns, storeys, column width, storey height) per face, none where a
    window (half a storey) would be less than WINDOW_MIN_PX tall on screen."""
    ok = 0.5 * storey * fy / np.maximum(depth, 1e-6) >= WINDOW_MIN_PX
    nc = np.where(ok, np.floor(L / pitch), 0).astype(np.int64)
    nr = np.where(ok & (nc > 0), np.floor((Hh - 0.6) / storey), 0).astype(np.int64)
    return nc, np.maximum(nr, 0), L / np.maximum(nc, 1), storey


def _facades(a: np.ndarray, b: np.ndarray, zb: np.ndarray, grid: tuple):
    """A facade's windows: in each of its cells (column x storey) the middle half of the
    width, from 0.3 to 0.8 of the storey up. (quads, face index of each)."""
    nc, nr, cell, storey = grid
    n = nc * nr
    f = np.repeat(np.arange(len(nc)), n)
    k = np.arange(len(f)) - np.repeat(np.cumsum(n) - n, n)            # window number within its face
    col, row = k % np.maximum(nc[f], 1), k // np.maximum(nc[f], 1)
    u = (col[:, None] + np.array([0.25, 0.75])) * cell[f, None]
    h = (row[:, None] + np.array([0.3, 0.8])) * storey[f, None]
    return _rects(a[f], b[f], zb[f], u, h), f


def windows(world, side: np.ndarray, face: np.ndarray, tid: np.ndarray, ids: np.ndarray, depth: np.ndarray,
            fy: float, seed: int):
    """The windows of the drawn side faces side[face] (side: world quads (F, 4, 3) as
    camera._faces gives them: a at z top, b at z top, b at z bottom, a at z bottom; tid, ids,
    depth of the face's centre per drawn face) of `world`'s objects: (quads (m, 4, 3), index
    into face of each, the faces with windows (sorted), their glass colours (float))."""
    cand = np.nonzero(_HAS_WINDOWS[tid])[0]
    obj = ids[cand]
    q = side[face[cand]]
    a, b, zt, zb = q[:, 0, :2], q[:, 1, :2], q[:, 0, 2], q[:, 2, 2]
    d = b - a
    L, Hh = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2), zb - zt
    frac = _VEHICLE[tid[cand], (L <= LONG_M).astype(np.int64)]
    vehicle = frac[:, 1] > frac[:, 0]
    storey, pitch, colour = look.per_world(world, seed, "windows", _object_windows)
    grid = _grid(L, Hh, storey[obj], pitch[obj], depth[cand], fy)
    building = tid[cand] == T["building"]
    n = np.where(vehicle, 1, np.where(building, grid[0] * grid[1], 0))
    near = np.argsort(depth[cand], kind="stable")          # whole faces, nearest first, while they fit
    chosen = np.zeros(len(cand), bool)
    chosen[near[np.cumsum(n[near]) <= MAX_DECALS]] = True
    chosen &= n > 0
    v = np.nonzero(vehicle & chosen)[0]
    vq = _rects(a[v], b[v], zb[v], frac[v, :2] * L[v, None], frac[v, 2:] * Hh[v, None])
    k = np.nonzero(building & chosen)[0]
    bq, bf = _facades(a[k], b[k], zb[k], tuple(g[k] for g in grid))
    has = np.nonzero(chosen)[0]
    return np.concatenate([vq, bq]), cand[np.concatenate([v, k[bf]])], cand[has], colour[obj[has]]


def glass(ids: np.ndarray, kind: np.ndarray, seed: int) -> np.ndarray:
    """Window colours (n, 3) float: kind 0 vehicle glass (dark, a little sky in it), 1 dark
    glass, 2 glass mirroring the sky, 3 lit or curtained; +-10 % brightness per object."""
    zenith = sky_colours(seed)[0]
    table = np.stack([0.8 * _DARK + 0.2 * zenith, 1.1 * _DARK, 0.45 * _DARK + 0.55 * zenith,
                      np.array([160.0, 150.0, 124.0])])
    return table[kind] * (0.9 + 0.2 * unit_hash(ids, seed, 24))[:, None]
