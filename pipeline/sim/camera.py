"""Pinhole cameras with the real intrinsics and extrinsics: the world's prism faces (back faces
culled, clipped to the near plane, near to far) and the analytic ground plane (road / sidewalk /
terrain polygons) and sky, drawn z-buffered by raster.py's kernels into one code image per frame
(a slot per pixel: every drawn face, ground square and face's windows has its own, with its
trainId and its colour from look.py; windows from decals.py are painted over their face only),
and that image's look-ups (frame.py): the trainId label image a perfect segmenter would
output, the shaded colour image and its noisy Bayer mosaic. The labels are those of the faces
and ground alone: materials, shading, haze, windows and noise change colours, never slots'
trainIds or which face a pixel shows.
Pixel (row i, column j) shows the ray through u = j, v = i (u = fx·y/x + cx, v = fy·z/x + cy
in the camera frame x fwd, y right, z down)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from pipeline.classes import TRAIN_ID
from pipeline.sim import decals, look
from pipeline.sim.frame import (NO_NOISE, Frame, Noise, bayer_from_code, bayer_label_rows, label_from_code,
                                rgb_from_code)
from pipeline.sim.raster import faces_kernel, ground_kernel, windows_kernel
from pipeline.sim.prisms import visible_faces
from pipeline.sim.screen import NEAR_M, screen_polys
from pipeline.sim.world import FRONT, P, ROAD_HALF_M, World

__all__ = ["Frame", "Noise", "Pinhole", "bayer_from_code", "bayer_label_rows", "label_from_code", "render",
           "render_code", "rgb_from_code"]

FAR_M = 200.0
SKY = TRAIN_ID["sky"]
# slots of the code image (uint16): the road beyond the ground squares, the sky, then the ground
# squares and the faces a frame draws, each with its own trainId and colour (frame.Frame)
ROAD_SLOT, SKY_SLOT, FIRST_SLOT = 0, 1, 2
MAX_SLOTS = 1 << 16
ROAD_KEY = 1 << 50                     # the road's key for look.materials (ground squares' keys are below)


@dataclass(frozen=True)
class Pinhole:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


@lru_cache(maxsize=16)
def _view_planes(cam: Pinhole, margin_px: float = 4.0) -> np.ndarray:
    """Camera-frame half-spaces n . p >= d (rows n_x, n_y, n_z, d, |n| = 1) outside which no
    point projects into the image (or lies in front of the near plane): left, right, top and
    bottom widened by margin_px pixels beyond the half pixel screen.screen_polys keeps, and the near
    plane."""
    W, H = cam.width, cam.height
    n = np.array([[cam.cx + 0.5 + margin_px, cam.fx, 0.0], [W - 0.5 - cam.cx + margin_px, -cam.fx, 0.0],
                  [cam.cy + 0.5 + margin_px, 0.0, cam.fy], [H - 0.5 - cam.cy + margin_px, 0.0, -cam.fy]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    planes = np.r_[np.c_[n, np.zeros(4)], [[1.0, 0.0, 0.0, NEAR_M]]]
    planes.setflags(write=False)             # cached per camera: shared by its frames
    return planes


def _ground_polys(o_w: np.ndarray, reach: float):
    """Sidewalk and terrain squares (z = 0) of the blocks near o_w (road is the background):
    the polygons (n, 4, 3), their trainIds and keys (a number per block and class, the colour's
    hash), read-only arrays."""
    i0, i1 = int(np.floor((o_w[0] - reach) / P)), int(np.floor((o_w[0] + reach) / P))
    j0, j1 = int(np.floor((o_w[1] - reach) / P)), int(np.floor((o_w[1] + reach) / P))
    return _ground_squares(i0, i1, j0, j1)


@lru_cache(maxsize=64)
def _ground_squares(i0: int, i1: int, j0: int, j1: int) -> tuple:
    """_ground_polys' squares of blocks i0..i1 x j0..j1 (the same for every frame of a stretch
    of road: cached, ~0.35 ms a frame of Python loops before)."""
    polys, cls, keys = [], [], []
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            for m, c in ((ROAD_HALF_M, TRAIN_ID["sidewalk"]), (FRONT, TRAIN_ID["terrain"])):
                x0, x1, y0, y1 = i * P + m, (i + 1) * P - m, j * P + m, (j + 1) * P - m
                polys.append(np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64))
                cls.append(c)
                keys.append(((i & 0xFFFFF) << 24 | (j & 0xFFFFF) << 4) + c)
    out = (np.array(polys), np.asarray(cls, np.int64), np.asarray(keys, np.int64))
    for a in out:
        a.setflags(write=False)
    return out


def _draw_faces(zbuf: np.ndarray, code: np.ndarray, box: tuple, cmax: np.ndarray, coeffs: tuple,
                polys: list, fcode: np.ndarray, ok: np.ndarray) -> None:
    """Z-buffered drawing of faces (near to far) into zbuf (inverse depth, float32) and code, in
    place: face q covers its polygon polys[q] (fixed point) as cv2.fillPoly draws it into a mask
    of its pixel box (X0, X1, Y0, Y1)[q], takes the pixels where its inverse depth A u + B v + C
    (float32) is nearer than zbuf's, and is skipped when its nearest corner cmax[q] is not
    nearer than every pixel already in its box. render_code calls the kernel directly."""
    count = np.array([len(p) for p in polys], np.int64)
    start = np.r_[0, np.cumsum(count)[:-1]].astype(np.int64) if len(count) else count
    pts = np.concatenate(polys).astype(np.int32) if len(count) else np.zeros((0, 2), np.int32)
    faces_kernel(zbuf, code, *box, np.asarray(cmax, np.float64), *coeffs, pts, start, count,
                  np.arange(len(count), dtype=np.int64), fcode, ok)


def render(world: World, T_wc: np.ndarray, t_us: int, cam: Pinhole, obj_seed: int = 0,
           noise: Noise = NO_NOISE) -> tuple[np.ndarray, np.ndarray]:
    """(label (H,W) uint8 trainIds, rgb (H,W,3) uint8 with `noise`) for a camera at pose T_wc
    (camera frame x fwd, y right, z down) at time t_us."""
    frame = render_code(world, T_wc, t_us, cam, obj_seed)
    return label_from_code(frame), rgb_from_code(frame, noise)


def _plane_coeffs(cam: Pinhole, n_c: np.ndarray, c: np.ndarray) -> tuple:
    """Inverse depth (1/x) A u + B v + C on the plane n_c . X = c along the pixel ray (1, (u-cx)/fx, (v-cy)/fy)."""
    A = n_c[..., 1] / cam.fx / c
    B = n_c[..., 2] / cam.fy / c
    C = (n_c[..., 0] - n_c[..., 1] * cam.cx / cam.fx - n_c[..., 2] * cam.cy / cam.fy) / c
    return A, B, C


def _draw_ground(zbuf: np.ndarray, code: np.ndarray, T_wc: np.ndarray, cam: Pinhole, obj_seed: int):
    """The ground's inverse depth into zbuf (0 for sky) and the road / sky / ground square slots
    into code; returns the trainIds and colours (float) of the squares drawn (slots FIRST_SLOT
    on) and each row's haze share (look.haze of the depth of the row's nearest ground)."""
    R_cw, o_w = T_wc[:3, :3].T, T_wc[:3, 3]
    t_cw = -R_cw @ o_w
    gA, gB, gC = (np.float32(c) for c in _plane_coeffs(cam, T_wc[2, :3], np.array(-o_w[2])))
    gpolys, gcls, gkeys = _ground_polys(o_w, FAR_M)
    gi, _, _, _, pts, start, count = screen_polys(gpolys @ R_cw.T + t_cw, cam)
    tid = gcls[gi]
    slots = (FIRST_SLOT + np.arange(len(gi))).astype(np.uint16)
    ground_kernel(zbuf, code, gA, gB, gC, np.float32(1.0 / 2000.0), np.uint16(ROAD_SLOT), np.uint16(SKY_SLOT),
                  pts, start, count, np.arange(len(gi)), slots)
    # the nearest ground in each row (inverse depth is affine along it: an end), so that a rolled
    # camera's near ground does not take the haze of the far ground at the other end of its row
    inv = np.maximum(gA * 0.0, gA * np.float64(cam.width - 1)) + gB * np.arange(cam.height, dtype=np.float64) + gC
    fade = look.haze(np.where(inv > 1.0 / 2000.0, 1.0 / np.maximum(inv, 1e-9), 2000.0), obj_seed)
    keys = tuple(gkeys[gi].tolist())
    return tid, look.ground_colours(keys, tuple(tid.tolist()), int(obj_seed)), fade


def _face_slots(first: int, tid: np.ndarray, rgb: np.ndarray, max_slots: int = MAX_SLOTS) -> tuple:
    """Slots of the faces (first + draw position) with their trainIds and uint8 colours; when
    they would not fit the uint16 code, one slot per distinct (trainId, colour) instead."""
    if first + len(tid) <= max_slots:
        return (first + np.arange(len(tid))).astype(np.uint16), tid, rgb
    rows, inv = np.unique(np.c_[tid, rgb], axis=0, return_inverse=True)
    if first + len(rows) > max_slots:
        raise ValueError(f"{len(rows)} distinct face colours in one frame: more than the code image holds")
    return (first + inv.ravel()).astype(np.uint16), rows[:, 0], rows[:, 1:].astype(np.uint8)


def _draw_objects(zbuf: np.ndarray, code: np.ndarray, world: World, T_wc: np.ndarray, t_us: int, cam: Pinhole,
                  obj_seed: int, first: int) -> tuple:
    """Back-face culled faces, near to far, z-buffered, each into its own slot (from `first`);
    returns the slots' trainIds and uint8 colours (the object's material, shaded by the face's
    normal and the drive's sun)."""
    H, W = zbuf.shape
    R_cw, o_w = T_wc[:3, :3].T, T_wc[:3, 3]
    t_cw = -R_cw @ o_w
    (side, caps), n_w, tid, ids = visible_faces(world, t_us, o_w, FAR_M, (R_cw, t_cw, _view_planes(cam)))
    n_c = n_w @ R_cw.T
    parts = []
    nside = len(side)
    npts = 0
    for off, group in ((0, side), (nside, caps)):
        if len(group):
            gc = group @ R_cw.T + t_cw
            fi, dm, lo, hi, pts, start, count = screen_polys(gc, cam)
            parts.append((fi + off, dm, lo, hi, pts, start + npts, count, gc[fi, 0], gc[fi, :, 0].mean(axis=1)))
            npts += len(pts)
    if not (parts and sum(len(p[0]) for p in parts)):
        return np.zeros(0, np.int64), np.zeros((0, 3), np.uint8)
    order, dm, lo, hi, pts, start, count, p0, depth = (np.concatenate([p[k] for p in parts]) for k in range(9))
    srt = np.argsort(dm, kind="stable")                   # near to far
    order, lo, hi, p0, depth = order[srt], lo[srt], hi[srt], p0[srt], depth[srt]
    nn = n_c[order]
    A, B, C = (c.astype(np.float32) for c in _plane_coeffs(cam, nn, np.einsum("ij,ij->i", nn, p0)))
    X0 = np.maximum(np.floor(lo[:, 0]), 0).astype(np.int64)
    X1 = np.minimum(np.ceil(hi[:, 0]) + 1, W).astype(np.int64)
    Y0 = np.maximum(np.floor(lo[:, 1]), 0).astype(np.int64)
    Y1 = np.minimum(np.ceil(hi[:, 1]) + 1, H).astype(np.int64)
    # nearest point of each face's plane over its box (affine: a corner)
    cmax = np.maximum.reduce([A * X0 + B * Y0, A * (X1 - 1) + B * Y0, A * X0 + B * (Y1 - 1),
                              A * (X1 - 1) + B * (Y1 - 1)]) + C
    ok = (X1 > X0) & (Y1 > Y0)
    obj, ftid = ids[order], tid[order].astype(np.int64)
    colour = look.object_colours(world, obj_seed)[obj] * look.shade(n_w[order], look.sun(obj_seed))[:, None]
    haze = look.haze(depth, obj_seed)
    slots, stid, srgb = _face_slots(first, ftid, look.hazed(look.to_rgb(colour), haze, obj_seed))
    faces_kernel(zbuf, code, X0, X1, Y0, Y1, cmax, A, B, C, pts, start, count, srt, slots, ok)
    if len(stid) == len(ftid):                          # one slot per face: its windows can find it
        drawn = np.nonzero(ok & (order < nside))[0]
        wtid, wrgb = _draw_windows(zbuf, code, world, cam, (R_cw, t_cw), side, order[drawn], slots[drawn], ftid[drawn],
                                   obj[drawn], depth[drawn], haze[drawn], obj_seed, first + len(stid))
        stid, srgb = np.r_[stid, wtid], np.concatenate([srgb, wrgb])
    return stid, srgb


def _draw_windows(zbuf: np.ndarray, code: np.ndarray, world: World, cam: Pinhole, pose: tuple, side: np.ndarray,
                  face: np.ndarray, slots: np.ndarray, tid: np.ndarray, obj: np.ndarray, depth: np.ndarray,
                  haze: np.ndarray, obj_seed: int, first: int) -> tuple:
    """The windows (decals.windows) of the drawn side faces side[face] (slots, trainIds, object
    ids, depths and haze shares per face): each face with windows gets a glass slot (from
    `first`) that raster.windows_kernel paints over the face's slot. Returns the glass slots'
    trainIds and uint8 colours."""
    w = decals.windows(world, side, face, tid, obj, depth, cam.fy, obj_seed)
    if not len(w.face) or first + len(w.face) > MAX_SLOTS:
        return np.zeros(0, np.int64), np.zeros((0, 3), np.uint8)
    R_cw, t_cw = pose
    windows_kernel(zbuf, code, R_cw, t_cw, cam.fx, cam.fy, cam.cx, cam.cy, NEAR_M, w.a, w.b, w.zb, w.n_col, w.n_row,
                   w.du, w.dh, w.frac, slots[w.face].astype(np.uint16), (first + np.arange(len(w.face))).astype(np.uint16))
    return tid[w.face], look.hazed(look.to_rgb(w.glass), haze[w.face], obj_seed)


@lru_cache(maxsize=64)
def _road_rgb(obj_seed: int) -> np.ndarray:
    """The road's colour (1, 3) uint8: one per drive (read-only, cached)."""
    road = look.to_rgb(look.materials(np.array([ROAD_KEY]), np.array([TRAIN_ID["road"]]), obj_seed, jitter=0.0))
    road.setflags(write=False)
    return road


def render_code(world: World, T_wc: np.ndarray, t_us: int, cam: Pinhole, obj_seed: int = 0) -> Frame:
    """The render as a frame.Frame: the code image (H, W) uint16 of slots and each slot's
    trainId and colour (see label_from_code, bayer_from_code, render)."""
    H, W = cam.height, cam.width
    zbuf = np.empty((H, W), np.float32)
    code = np.empty((H, W), np.uint16)
    gtid, gcol, fade = _draw_ground(zbuf, code, T_wc, cam, obj_seed)
    ground = FIRST_SLOT + len(gtid)
    ftid, frgb = _draw_objects(zbuf, code, world, T_wc, t_us, cam, obj_seed, ground)
    label = np.r_[TRAIN_ID["road"], SKY, gtid, ftid].astype(np.uint8)
    colour = np.concatenate([_road_rgb(int(obj_seed)), np.zeros((1, 3), np.uint8), look.to_rgb(gcol), frgb])
    sky = look.sky_rows(T_wc[:3, :3], cam.fy, cam.cy, H, obj_seed)
    return Frame(code=code, label=label, colour=colour, ground=ground, fade=fade, horizon=look.horizon(obj_seed),
                 sky_slot=SKY_SLOT, sky=sky)
