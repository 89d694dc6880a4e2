"""Pinhole cameras with the real intrinsics and extrinsics: a z-buffered rasteriser of the
world's prism faces (cv2.fillPoly with sub-pixel shift, per-face inverse depth, which is affine
in the pixel coordinates), the analytic ground plane (road / sidewalk / terrain polygons) and
sky. Gives the trainId label image a perfect segmenter would output and a shaded colour image.
Pixel (row i, column j) shows the ray through u = j, v = i (u = fx·y/x + cx, v = fy·z/x + cy
in the camera frame x fwd, y right, z down)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.classes import TRAIN_ID
from pipeline.sim.world import FRONT, P, ROAD_HALF_M, World

NEAR_M = 0.1
FAR_M = 200.0
SHIFT = 3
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


def _faces(world: World, t_us: int, o_w: np.ndarray, reach: float):
    """World-frame faces visible from o_w (back faces culled): list of (F, M, 3) vertex arrays,
    world normals (F, 3), trainIds (F,), object ids (F,)."""
    c = world.centres_at(t_us)
    near = np.nonzero(np.linalg.norm(c - o_w[:2], axis=1) - world.radius < reach)[0]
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
    and pixel polygons, for faces in front of the near plane whose box meets the image (faces
    crossing the near plane are clipped)."""
    x = faces_c[..., 0]
    xmin, xmax = x.min(axis=1), x.max(axis=1)
    idx, dmin, los, his, polys = [], [], [], [], []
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
        polys += list(_fixed(uv[k]))
    for i in np.nonzero((xmin < NEAR_M) & (xmax > NEAR_M))[0]:
        pc = _clip_near(faces_c[i])
        if len(pc) >= 3:
            uv = _project(pc, cam)
            idx.append(np.array([i]))
            dmin.append(np.array([NEAR_M]))
            los.append(uv.min(axis=0)[None])
            his.append(uv.max(axis=0)[None])
            polys.append(_fixed(uv))
    if not polys:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), []
    return np.concatenate(idx), np.concatenate(dmin), np.concatenate(los), np.concatenate(his), polys




def render(world: World, T_wc: np.ndarray, t_us: int, cam: Pinhole, obj_seed: int = 0):
    """(label (H,W) uint8 trainIds, rgb (H,W,3) uint8) for a camera at pose T_wc (camera frame
    x fwd, y right, z down) at time t_us."""
    code = render_code(world, T_wc, t_us, cam, obj_seed)
    return label_from_code(code), cv2.LUT(cv2.merge([code, code, code]), _CODE_RGB)


def label_from_code(code: np.ndarray) -> np.ndarray:
    """trainId image (H, W) uint8 from a render code image."""
    return cv2.LUT(code, _CODE_LABEL)


_BAYER_LUT = {c: np.ascontiguousarray(_CODE_RGB[:, 0, i]) for i, c in enumerate("rgb")}


def bayer_from_code(code: np.ndarray, pattern: str) -> np.ndarray:
    """The Bayer mosaic (`pattern` names the top-left 2x2 block row by row, e.g. gbrg) of the
    colour image of `code`, looked up only at the pixels each channel keeps: equal to
    pipeline.robotcar.mosaic(render's rgb, pattern) without building the 3-channel image."""
    out = np.empty(code.shape, dtype=np.uint8)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] = _BAYER_LUT[pattern[k].lower()][code[dy::2, dx::2]]
    return out


def _draw_faces(zbuf: np.ndarray, code: np.ndarray, box: tuple, cmax: np.ndarray, coeffs: tuple,
                polys: list, fcode: np.ndarray, ok: np.ndarray) -> None:
    """Z-buffered drawing of faces (near to far) into zbuf (inverse depth, float32) and code, in
    place: face q covers its polygon polys[q] (fixed point) inside its pixel box (X0, X1, Y0,
    Y1)[q], with inverse depth A u + B v + C, and is skipped when its nearest corner cmax[q] is
    not nearer than the nearest pixel drawn in its box. Same arithmetic as a per-face numpy
    loop, with less overhead per face (python ints and floats, cv2.minMaxLoc, np.copyto)."""
    A, B, C = coeffs
    X0, X1, Y0, Y1 = (v.tolist() for v in box)
    cm = cmax.tolist()                                   # float64, compared exactly with the float32 min
    W, H = zbuf.shape[1], zbuf.shape[0]
    uu = np.arange(W, dtype=np.float32)
    vv = np.arange(H, dtype=np.float32)[:, None]
    for q in np.nonzero(ok)[0].tolist():
        x0, x1, y0, y1 = X0[q], X1[q], Y0[q], Y1[q]
        sub = zbuf[y0:y1, x0:x1]
        if cm[q] <= cv2.minMaxLoc(sub)[0]:
            continue                                   # fully behind what is drawn already
        inv = A[q] * uu[x0:x1] + B[q] * vv[y0:y1]
        inv += C[q]
        m = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(m, [polys[q] - np.array([x0 << SHIFT, y0 << SHIFT], np.int32)], 1,
                     lineType=cv2.LINE_8, shift=SHIFT)
        upd = m.view(bool)
        upd &= inv > sub
        np.copyto(sub, inv, where=upd)
        np.copyto(code[y0:y1, x0:x1], fcode[q], where=upd)


def render_code(world: World, T_wc: np.ndarray, t_us: int, cam: Pinhole, obj_seed: int = 0) -> np.ndarray:
    """The render's code image (H, W) uint8: trainId * LEVELS + shade level per pixel (see
    label_from_code, bayer_from_code, render)."""
    H, W = cam.height, cam.width
    R_cw = T_wc[:3, :3].T
    o_w = T_wc[:3, 3]
    t_cw = -R_cw @ o_w
    uu = np.arange(W, dtype=np.float32)
    vv = np.arange(H, dtype=np.float32)

    def plane_coeffs(n_c: np.ndarray, c: np.ndarray):
        # inverse depth (1/x) on plane n_c . X = c along the pixel ray (1, (u-cx)/fx, (v-cy)/fy)
        A = n_c[..., 1] / cam.fx / c
        B = n_c[..., 2] / cam.fy / c
        C = (n_c[..., 0] - n_c[..., 1] * cam.cx / cam.fx - n_c[..., 2] * cam.cy / cam.fy) / c
        return A, B, C

    def fill(img: np.ndarray, pts: np.ndarray, value: int) -> None:
        cv2.fillPoly(img, [pts], value, lineType=cv2.LINE_8, shift=SHIFT)

    # ground: inverse depth of z = 0; road below the horizon, sidewalk / terrain squares, sky above
    gA, gB, gC = (np.float32(c) for c in plane_coeffs(T_wc[2, :3], np.array(-o_w[2])))
    zbuf = gA * uu[None, :] + gB * vv[:, None]
    zbuf += gC
    sky = zbuf <= 1.0 / 2000.0
    zbuf[sky] = 0.0
    code = np.full((H, W), TRAIN_ID["road"] * LEVELS + GROUND_LEVEL, dtype=np.uint8)
    gpolys, gcls = _ground_polys(o_w, FAR_M)
    gfaces = np.array(gpolys) @ R_cw.T + t_cw
    gi, _, _, _, guv = _screen_polys(gfaces, cam)
    for i, uv in zip(gi, guv):
        fill(code, uv, int(gcls[i]) * LEVELS + GROUND_LEVEL)
    code[sky] = SKY * LEVELS + GROUND_LEVEL

    # objects: back-face culled faces, near-to-far, z-buffered; label and shade written per face
    (side, caps), n_w, tid, ids = _faces(world, t_us, o_w, FAR_M)
    shade = 0.55 + 0.45 * np.clip(n_w @ -_SUN, 0, 1)
    tint = 0.8 + 0.4 * ((ids * 2654435761 + obj_seed) % 1000 / 1000.0)
    level = np.clip(np.round((shade * tint - 0.4) / 0.8 * (LEVELS - 1)), 0, LEVELS - 1)
    face_code = (tid.astype(np.int64) * LEVELS + level).astype(np.uint8)
    n_c = n_w @ R_cw.T
    parts = []
    nside = len(side)
    for off, group in ((0, side), (nside, caps)):
        if len(group):
            gc = group @ R_cw.T + t_cw
            fi, dm, lo, hi, polys = _screen_polys(gc, cam)
            parts.append((fi + off, dm, lo, hi, polys, gc[fi, 0]))
    if parts and sum(len(p[0]) for p in parts):
        order = np.concatenate([p[0] for p in parts])
        dm = np.concatenate([p[1] for p in parts])
        lo = np.concatenate([p[2] for p in parts])
        hi = np.concatenate([p[3] for p in parts])
        p0 = np.concatenate([p[5] for p in parts])
        polys = [uv for p in parts for uv in p[4]]
        srt = np.argsort(dm, kind="stable")                   # near to far
        order, lo, hi, p0 = order[srt], lo[srt], hi[srt], p0[srt]
        polys = [polys[j] for j in srt]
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
        _draw_faces(zbuf, code, (X0, X1, Y0, Y1), cmax, (A, B, C), polys, face_code[order], ok)
    return code
