"""Windows painted onto the faces the camera drew, without touching depth or labels: vehicle
windows (side windows and windscreens, a bus's window band, a truck's cab) and a grid of
windows on building facades. Each face with windows gets a glass slot (with the face's
trainId); raster.windows_kernel paints it over the pixels that show the face's own slot, so a
window never leaks past its face. Faces nearest the camera get windows first, as long as the
frame's windows fit MAX_DECALS; facades beyond have none.

A face's windows are a grid (Windows): window (i, k) of face f spans [(i + ua) du, (i + ub) du]
metres along the face from a towards b and [(k + ha) dh, (k + hb) dh] metres above its foot
zb; a vehicle face has one window (du, dh: the face's length and height, ua..hb fractions)."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from pipeline.classes import TRAIN_ID
from pipeline.sim import look
from pipeline.sim.look import sky_colours, unit_hash

if TYPE_CHECKING:
    from pipeline.sim.world import World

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
MAX_DECALS = 200               # windows per frame, nearest faces first
WINDOW_MIN_PX = 3.0            # facades whose windows would be less tall than this on screen get none
_DARK = np.array([34.0, 38.0, 46.0])
_FACADE = np.array([0.25, 0.75, 0.3, 0.8])   # a facade window: the middle half of its cell, 0.3-0.8 of its storey


class Windows(NamedTuple):
    """The window grids of some faces (see the module docstring), one entry per face."""

    face: np.ndarray           # (n,) index into the faces given to windows()
    a: np.ndarray              # (n, 2) world
    b: np.ndarray              # (n, 2)
    zb: np.ndarray             # (n,) z of the face's foot (NED)
    n_col: np.ndarray          # (n,) int64
    n_row: np.ndarray          # (n,) int64
    du: np.ndarray             # (n,) m
    dh: np.ndarray             # (n,) m
    frac: np.ndarray           # (n, 4) ua, ub, ha, hb
    glass: np.ndarray          # (n, 3) float colour


def _object_windows(world: World, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per object of `world`: storey height (2.9-3.6 m) and window column pitch (2.6-4 m) of a
    building, and its glass colour (vehicles: kind 0, buildings: one of kinds 1-3)."""
    k = np.arange(len(world.train_id))
    storey, pitch = 2.9 + 0.7 * unit_hash(k, seed, 20), 2.6 + 1.4 * unit_hash(k, seed, 21)
    kind = np.where(world.train_id == T["building"], 1 + (unit_hash(k, seed, 23) * 3).astype(np.int64), 0)
    return storey, pitch, glass(k, kind, seed)


def windows(world: World, side: np.ndarray, face: np.ndarray, tid: np.ndarray, ids: np.ndarray, depth: np.ndarray,
            fy: float, seed: int) -> Windows:
    """The window grids of the drawn side faces side[face] (side: world quads (F, 4, 3) as
    prisms.visible_faces gives them: a at z top, b at z top, b at z bottom, a at z bottom; tid, ids,
    depth of the face's centre per drawn face) of `world`'s objects, nearest faces first while
    their windows fit MAX_DECALS; facade storeys and columns per building, none where a window
    (half a storey) would be less than WINDOW_MIN_PX tall on screen."""
    cand = np.nonzero(_HAS_WINDOWS[tid])[0]
    obj = ids[cand]
    q = side[face[cand]]
    a, b, zt, zb = q[:, 0, :2], q[:, 1, :2], q[:, 0, 2], q[:, 2, 2]
    d = b - a
    L, Hh = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2), zb - zt
    frac = _VEHICLE[tid[cand], (L <= LONG_M).astype(np.int64)]
    vehicle = frac[:, 1] > frac[:, 0]
    storey, pitch, colour = look.per_world(world, seed, "windows", _object_windows)
    storey, pitch = storey[obj], pitch[obj]
    tall = 0.5 * storey * fy / np.maximum(depth[cand], 1e-6) >= WINDOW_MIN_PX
    building = (tid[cand] == T["building"]) & tall
    n_col = np.where(vehicle, 1, np.where(building, np.floor(L / pitch), 0)).astype(np.int64)
    n_row = np.where(vehicle, 1, np.where(n_col > 0, np.maximum(np.floor((Hh - 0.6) / storey), 0), 0)).astype(np.int64)
    n = n_col * n_row
    near = np.argsort(depth[cand], kind="stable")
    chosen = np.zeros(len(cand), bool)
    chosen[near[np.cumsum(n[near]) <= MAX_DECALS]] = True
    k = np.nonzero(chosen & (n > 0))[0]
    veh = vehicle[k]
    return Windows(face=cand[k], a=a[k], b=b[k], zb=zb[k], n_col=n_col[k], n_row=n_row[k],
                   du=np.where(veh, L[k], L[k] / np.maximum(n_col[k], 1)), dh=np.where(veh, Hh[k], storey[k]),
                   frac=np.where(veh[:, None], frac[k], _FACADE), glass=colour[obj[k]])


def window_quads(w: Windows) -> tuple[np.ndarray, np.ndarray]:
    """Every window of w as a world quad (m, 4, 3) (its a-side top, b-side top, b-side bottom,
    a-side bottom corners) with the index of its face entry, computed with the operations of
    raster.windows_kernel (the kernel's reference in the tests)."""
    n = w.n_col * w.n_row
    f = np.repeat(np.arange(len(n)), n)
    j = np.arange(len(f)) - np.repeat(np.cumsum(n) - n, n)
    i, k = j % np.maximum(w.n_col[f], 1), j // np.maximum(w.n_col[f], 1)
    d = w.b[f] - w.a[f]
    nrm = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    t = np.stack([d[:, 0] / nrm, d[:, 1] / nrm], axis=1)
    u0, u1 = (i + w.frac[f, 0]) * w.du[f], (i + w.frac[f, 1]) * w.du[f]
    z_top, z_foot = w.zb[f] - (k + w.frac[f, 3]) * w.dh[f], w.zb[f] - (k + w.frac[f, 2]) * w.dh[f]
    p0, p1 = w.a[f] + u0[:, None] * t, w.a[f] + u1[:, None] * t
    quads = np.stack([np.c_[p0, z_top], np.c_[p1, z_top], np.c_[p1, z_foot], np.c_[p0, z_foot]], axis=1)
    return quads, f


def glass(ids: np.ndarray, kind: np.ndarray, seed: int) -> np.ndarray:
    """Window colours (n, 3) float: kind 0 vehicle glass (dark, a little sky in it), 1 dark
    glass, 2 glass mirroring the sky, 3 lit or curtained; +-10 % brightness per object."""
    zenith = sky_colours(seed)[0]
    table = np.stack([0.8 * _DARK + 0.2 * zenith, 1.1 * _DARK, 0.45 * _DARK + 0.55 * zenith,
                      np.array([160.0, 150.0, 124.0])])
    return table[kind] * (0.9 + 0.2 * unit_hash(ids, seed, 24))[:, None]
