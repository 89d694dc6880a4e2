"""Pinhole cameras with the real intrinsics and extrinsics: the world's prism faces (back faces
culled, clipped to the near plane, near to far) and the analytic ground plane (road / sidewalk /
terrain polygons) and sky, drawn z-buffered by raster.py's kernels into one code image per frame
(trainId and shade level per pixel), and that image's look-ups: the trainId label image a
perfect segmenter would output, the shaded colour image and its Bayer mosaic.
Pixel (row i, column j) shows the ray through u = j, v = i (u = fx·y/x + cx, v = fy·z/x + cy
in the camera frame x fwd, y right, z down)."""

from __future__ import annotations

import sys
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.classes import TRAIN_ID
from pipeline.sim.raster import SHIFT, faces_kernel, ground_kernel, jit
from pipeline.sim.world import FRONT, P, ROAD_HALF_M, World

NEAR_M = 0.1
FAR_M = 200.0
SKY = TRAIN_ID["sky"]
_COLOUR = np.zeros((256, 3))
for _name, _c in {"road": (82, 82, 88), "sidewalk": (160, 150, 145), "building": (150, 110, 90),
                  "wall": (170, 160, 140), "fence": (120, 110, 80), "pole": (90, 90, 90),
                  "traffic light": (40, 40, 40), "traffic sign": (210, 200, 30), "vegetation": (50, 110, 40),
                  "terrain": (110, 150, 70), "sky": (150, 190, 235), "person": (180, 60, 70),
                  "rider": (200, 40, 40), "car": (40, 60, 150), "truck": (200, 200, 205), "bus": (200, 50, 40),
                  "bicycle": (120, 20, 60)}.items():
    _COLOUR[TRAIN_ID[_name]] = _c
# Colour = class colour x shade, both in one uint8 code per pixel: code = trainId * 13 + level
# (19 x 13 < 256), so one table look-up gives the label and one the colour.
LEVELS = 13
GROUND_LEVEL = 9                                   # factor 1.0
_CODE_LABEL = np.array([c // LEVELS if c // LEVELS < 19 else 255 for c in range(256)], dtype=np.uint8)
_CODE_RGB = np.clip(np.array([_COLOUR[min(c // LEVELS, 255)] * (0.4 + 0.8 * (c % LEVELS) / (LEVELS - 1))
                              for c in range(256)]), 0, 255).astype(np.uint8)[:, None, :]
_SUN = np.array([0.4, 0.3, -0.87]) / np.linalg.norm([0.4, 0.3, -0.87])


@dataclass(frozen=True)
class Pinhole:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (n,3) to x >= NEAR_M."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[0] >= NEAR_M, b[0] >= NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            f = (NEAR_M - a[0]) / (b[0] - a[0])
            out.append(a + f * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _project(pc: np.ndarray, cam: Pinhole) -> np.ndarray:
    return np.stack([cam.fx * pc[..., 1] / pc[..., 0] + cam.cx, cam.fy * pc[..., 2] / pc[..., 0] + cam.cy], -1)


def _view_planes(cam: Pinhole, margin_px: float = 4.0) -> np.ndarray:
    """Camera-frame half-spaces n . p >= d (rows n_x, n_y, n_z, d, |n| = 1) outside which no
    point projects into the image (or lies in front of the near plane): left, right, top and
    bottom widened by margin_px pixels beyond the half pixel _screen_polys keeps, and the near
    plane."""
    W, H = cam.width, cam.height
    n = np.array([[cam.cx + 0.5 + margin_px, cam.fx, 0.0], [W - 0.5 - cam.cx + margin_px, -cam.fx, 0.0],
                  [cam.cy + 0.5 + margin_px, 0.0, cam.fy], [H - 0.5 - cam.cy + margin_px, 0.0, -cam.fy]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.r_[np.c_[n, np.zeros(4)], [[1.0, 0.0, 0.0, NEAR_M]]]


def _faces(world: World, t_us: int, o_w: np.ndarray, reach: float, view: tuple | None = None):
    """World-frame faces visible from o_w (back faces culled): list of (F, M, 3) vertex arrays,
    world normals (F, 3), trainIds (F,), object ids (F,). view = (R_cw, t_cw, planes of
    _view_planes) also drops the objects whose bounding sphere lies wholly outside one of the
    planes (with 1 mm to spare): none of their faces would reach _screen_polys' output, and the
    others keep their order."""
    c = world.centres_at(t_us)
    near = np.nonzero(np.linalg.norm(c - o_w[:2], axis=1) - world.radius < reach)[0]
    if view is not None:
        R_cw, t_cw, planes = view
        m_c = np.c_[c[near], 0.5 * (world.z_top[near] + world.z_bot[near])] @ R_cw.T + t_cw
        rho = np.hypot(world.radius[near], 0.5 * (world.z_top[near] - world.z_bot[near]))
        out = (m_c @ planes[:, :3].T - planes[:, 3] < -(rho[:, None] + 1e-3)).any(axis=1)
        near = near[~out]
    V = world.verts_at(t_us, near)                                # (K, M, 2)
    M = V.shape[1]
    zt, zb = world.z_top[near], world.z_bot[near]
    E = np.roll(V, -1, axis=1) - V
    Nxy = np.stack([E[..., 1], -E[..., 0]], axis=-1)
    # every edge of the padded polygon that has a length (the closing edge is the last one)
    facing = ((o_w[None, None, :2] - V) * Nxy).sum(-1) > 1e-9
    kk, jj = np.nonzero(facing & (np.linalg.norm(E, axis=-1) > 1e-6))
    a, b = V[kk, jj], np.roll(V, -1, axis=1)[kk, jj]
    side = np.stack([np.c_[a, zt[kk]], np.c_[b, zt[kk]], np.c_[b, zb[kk]], np.c_[a, zb[kk]]], axis=1)
    n_side = np.c_[Nxy[kk, jj] / np.linalg.norm(Nxy[kk, jj], axis=1, keepdims=True), np.zeros(len(kk))]
    top = np.nonzero(o_w[2] < zt)[0]
    bot = np.nonzero(o_w[2] > zb)[0]
    caps = np.concatenate([np.concatenate([V[top], zt[top, None, None].repeat(M, 1)], -1),
                           np.concatenate([V[bot], zb[bot, None, None].repeat(M, 1)], -1)])
    n_caps = np.r_[np.tile([0.0, 0.0, -1.0], (len(top), 1)), np.tile([0.0, 0.0, 1.0], (len(bot), 1))]
    ids = np.r_[near[kk], near[top], near[bot]]
    return [side, caps], np.r_[n_side, n_caps], world.train_id[ids], ids


def _ground_polys(o_w: np.ndarray, reach: float):
    """Sidewalk and terrain squares (z = 0) of the blocks near o_w; road is the background."""
    polys, cls = [], []
    i0, i1 = int(np.floor((o_w[0] - reach) / P)), int(np.floor((o_w[0] + reach) / P))
    j0, j1 = int(np.floor((o_w[1] - reach) / P)), int(np.floor((o_w[1] + reach) / P))
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            for m, c in ((ROAD_HALF_M, TRAIN_ID["sidewalk"]), (FRONT, TRAIN_ID["terrain"])):
                x0, x1, y0, y1 = i * P + m, (i + 1) * P - m, j * P + m, (j + 1) * P - m
                polys.append(np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64))
                cls.append(c)
    return polys, cls


def _fixed(uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates -> cv2 fixed point (SHIFT fractional bits), int32, clamped."""
    return np.clip(np.round(uv * float(1 << SHIFT)), -(1 << 26), 1 << 26).astype(np.int32)


def _screen_polys(faces_c: np.ndarray, cam: Pinhole):
    """Camera-frame faces (F, n, 3) -> face indices, min depths, pixel bounding boxes (lo, hi)
    and pixel polygons (fixed point, all vertices in one (P, 2) int32 array; polygon j is
    pts[start[j]:start[j] + count[j]]), for faces in front of the near plane whose box meets
    the image (faces crossing the near plane are clipped)."""
    x = faces_c[..., 0]
    n = faces_c.shape[1]
    xmin, xmax = x.min(axis=1), x.max(axis=1)
    idx, dmin, los, his, pts, counts = [], [], [], [], [], []
    inside = np.nonzero(xmin >= NEAR_M)[0]
    if len(inside):
        uv = _project(faces_c[inside], cam)
        lo, hi = uv.min(axis=1), uv.max(axis=1)
        vis = (hi[:, 0] >= -0.5) & (hi[:, 1] >= -0.5) & (lo[:, 0] <= cam.width - 0.5) & (lo[:, 1] <= cam.height - 0.5)
        k = np.nonzero(vis)[0]
        idx.append(inside[k])
        dmin.append(xmin[inside[k]])
        los.append(lo[k])
        his.append(hi[k])
        pts.append(_fixed(uv[k]).reshape(-1, 2))
        counts.append(np.full(len(k), n, np.int64))
    for i in np.nonzero((xmin < NEAR_M) & (xmax > NEAR_M))[0]:
        pc = _clip_near(faces_c[i])
        if len(pc) >= 3:
            uv = _project(pc, cam)
            idx.append(np.array([i]))
            dmin.append(np.array([NEAR_M]))
            los.append(uv.min(axis=0)[None])
            his.append(uv.max(axis=0)[None])
            pts.append(_fixed(uv))
            counts.append(np.array([len(uv)], np.int64))
    count = np.concatenate(counts) if counts else np.zeros(0, np.int64)
    if not len(count):
        return (np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)),
                np.zeros((0, 2), np.int32), count, count)
    start = np.r_[0, np.cumsum(count)[:-1]].astype(np.int64)
    return (np.concatenate(idx), np.concatenate(dmin), np.concatenate(los), np.concatenate(his),
            np.concatenate(pts), start, count)


@jit
def _pair_lut_kernel(c16, tables, out16):
    H, W2 = c16.shape
    for y in range(H):
        t, cr, orow = tables[y & 1], c16[y], out16[y]
        for x in range(W2):
            orow[x] = t[cr[x]]


@jit
def _bayer_kernel(code, luts, out):
    H, W = code.shape
    for y in range(H):
        la, lb = luts[2 * (y & 1)], luts[2 * (y & 1) + 1]
        for x in range(0, W - 1, 2):
            out[y, x] = la[code[y, x]]
            out[y, x + 1] = lb[code[y, x + 1]]
        if W & 1:
            out[y, W - 1] = la[code[y, W - 1]]


def render(world: World, T_wc: np.ndarray, t_us: int, cam: Pinhole, obj_seed: int = 0):
    """(label (H,W) uint8 trainIds, rgb (H,W,3) uint8) for a camera at pose T_wc (camera frame
    x fwd, y right, z down) at time t_us."""
    code = render_code(world, T_wc, t_us, cam, obj_seed)
    return label_from_code(code), cv2.LUT(cv2.merge([code, code, code]), _CODE_RGB)


def label_from_code(code: np.ndarray) -> np.ndarray:
    """trainId image (H, W) uint8 from a render code image."""
    if _pairs_ok(code):
        return _pair_lut(code, _PAIR_LABEL)
    return cv2.LUT(code, _CODE_LABEL)


_BAYER_LUT = {c: np.ascontiguousarray(_CODE_RGB[:, 0, i]) for i, c in enumerate("rgb")}
_LITTLE = sys.byteorder == "little"


def _pair_table(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Look-up of two neighbouring pixels at once: entry lo | hi << 8 (the uint16 of the pair
    on a little-endian machine) is left[lo] | right[hi] << 8."""
    return (left.astype(np.uint16)[None, :] | (right.astype(np.uint16)[:, None] << 8)).ravel()


def _pairs_ok(code: np.ndarray) -> bool:
    return _LITTLE and code.dtype == np.uint8 and code.ndim == 2 and code.shape[1] % 2 == 0


_PAIR_LABEL = np.stack([_pair_table(_CODE_LABEL, _CODE_LABEL)] * 2)
_PAIR_BAYER: dict[str, np.ndarray] = {}


def _pair_lut(code: np.ndarray, tables: np.ndarray) -> np.ndarray:
    """(H, W) uint8, W even: row y's pixel pairs looked up in tables[y % 2] (see _pair_table)."""
    out = np.empty(code.shape, dtype=np.uint8)
    _pair_lut_kernel(np.ascontiguousarray(code).view(np.uint16), tables, out.view(np.uint16))
    return out


def bayer_from_code(code: np.ndarray, pattern: str) -> np.ndarray:
    """The Bayer mosaic (`pattern` names the top-left 2x2 block row by row, e.g. gbrg) of the
    colour image of `code`, looked up only at the pixels each channel keeps: equal to
    pipeline.robotcar.mosaic(render's rgb, pattern) without building the 3-channel image."""
    pattern = pattern.lower()
    if _pairs_ok(code):
        if pattern not in _PAIR_BAYER:
            _PAIR_BAYER[pattern] = np.stack([_pair_table(_BAYER_LUT[pattern[0]], _BAYER_LUT[pattern[1]]),
                                             _pair_table(_BAYER_LUT[pattern[2]], _BAYER_LUT[pattern[3]])])
        return _pair_lut(code, _PAIR_BAYER[pattern])
    luts = np.stack([_BAYER_LUT[c] for c in pattern])
    out = np.empty(code.shape, dtype=np.uint8)
    _bayer_kernel(np.ascontiguousarray(code), luts, out)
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


def render_code(world: World, T_wc: np.ndarray, t_us: int, cam: Pinhole, obj_seed: int = 0) -> np.ndarray:
    """The render's code image (H, W) uint8: trainId * LEVELS + shade level per pixel (see
    label_from_code, bayer_from_code, render)."""
    H, W = cam.height, cam.width
    R_cw = T_wc[:3, :3].T
    o_w = T_wc[:3, 3]
    t_cw = -R_cw @ o_w

    def plane_coeffs(n_c: np.ndarray, c: np.ndarray):
        # inverse depth (1/x) on plane n_c . X = c along the pixel ray (1, (u-cx)/fx, (v-cy)/fy)
        A = n_c[..., 1] / cam.fx / c
        B = n_c[..., 2] / cam.fy / c
        C = (n_c[..., 0] - n_c[..., 1] * cam.cx / cam.fx - n_c[..., 2] * cam.cy / cam.fy) / c
        return A, B, C

    # ground: inverse depth of z = 0; road below the horizon, sidewalk / terrain squares, sky above
    gA, gB, gC = (np.float32(c) for c in plane_coeffs(T_wc[2, :3], np.array(-o_w[2])))
    zbuf = np.empty((H, W), np.float32)
    code = np.empty((H, W), np.uint8)
    gpolys, gcls = _ground_polys(o_w, FAR_M)
    gfaces = np.array(gpolys) @ R_cw.T + t_cw
    gi, _, _, _, gpts, gstart, gcount = _screen_polys(gfaces, cam)
    gcode = (np.asarray(gcls, np.int64)[gi] * LEVELS + GROUND_LEVEL).astype(np.uint8)
    ground_kernel(zbuf, code, gA, gB, gC, np.float32(1.0 / 2000.0), np.uint8(TRAIN_ID["road"] * LEVELS + GROUND_LEVEL),
                   np.uint8(SKY * LEVELS + GROUND_LEVEL), gpts, gstart, gcount, np.arange(len(gi)), gcode)

    # objects: back-face culled faces, near-to-far, z-buffered; label and shade written per face
    (side, caps), n_w, tid, ids = _faces(world, t_us, o_w, FAR_M, (R_cw, t_cw, _view_planes(cam)))
    shade = 0.55 + 0.45 * np.clip(n_w @ -_SUN, 0, 1)
    tint = 0.8 + 0.4 * ((ids * 2654435761 + obj_seed) % 1000 / 1000.0)
    level = np.clip(np.round((shade * tint - 0.4) / 0.8 * (LEVELS - 1)), 0, LEVELS - 1)
    face_code = (tid.astype(np.int64) * LEVELS + level).astype(np.uint8)
    n_c = n_w @ R_cw.T
    parts = []
    nside = len(side)
    npts = 0
    for off, group in ((0, side), (nside, caps)):
        if len(group):
            gc = group @ R_cw.T + t_cw
            fi, dm, lo, hi, pts, start, count = _screen_polys(gc, cam)
            parts.append((fi + off, dm, lo, hi, pts, start + npts, count, gc[fi, 0]))
            npts += len(pts)
    if parts and sum(len(p[0]) for p in parts):
        order, dm, lo, hi, pts, start, count, p0 = (np.concatenate([p[k] for p in parts]) for k in range(8))
        srt = np.argsort(dm, kind="stable")                   # near to far
        order, lo, hi, p0 = order[srt], lo[srt], hi[srt], p0[srt]
        nn = n_c[order]
        A, B, C = (c.astype(np.float32) for c in plane_coeffs(nn, np.einsum("ij,ij->i", nn, p0)))
        X0 = np.maximum(np.floor(lo[:, 0]), 0).astype(np.int64)
        X1 = np.minimum(np.ceil(hi[:, 0]) + 1, W).astype(np.int64)
        Y0 = np.maximum(np.floor(lo[:, 1]), 0).astype(np.int64)
        Y1 = np.minimum(np.ceil(hi[:, 1]) + 1, H).astype(np.int64)
        # nearest point of each face's plane over its box (affine: a corner)
        cmax = np.maximum.reduce([A * X0 + B * Y0, A * (X1 - 1) + B * Y0, A * X0 + B * (Y1 - 1),
                                  A * (X1 - 1) + B * (Y1 - 1)]) + C
        ok = (X1 > X0) & (Y1 > Y0)
        faces_kernel(zbuf, code, X0, X1, Y0, Y1, cmax, A, B, C, pts, start, count, srt, face_code[order], ok)
    return code