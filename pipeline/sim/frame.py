"""A rendered camera frame as table look-ups, and the images made from it: the code image
holds one slot per pixel (camera.render_code gives every drawn face, window and ground square
its own), and each slot has a trainId and a colour, so the label image is label[code] and the
colour image colour[code], except for the slots whose colour changes down the image (the
ground's distance haze per row, the sky's gradient). Sensor noise is added last. The numba
kernels give the numpy references' results bit for bit (RSS_NUMBA=0 runs the references)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from pipeline.numba_kernels import jit, jit_inline, use_kernels
from pipeline.robotcar import mosaic
from pipeline.sim.png import FILTER_NONE, filter_rows


@dataclass(frozen=True)
class Frame:
    """A rendered frame as table look-ups: pixel (i, j) shows slot s = code[i, j], whose
    trainId is label[s]. Its colour is colour[s] for s >= ground (faces, hazed by their depth
    already); the ground slots s < ground fade towards `horizon` by fade[i] / 256 (the ground's
    depth in row i), and sky_slot (one of them) is sky[i]."""

    code: np.ndarray           # (H, W) uint16
    label: np.ndarray          # (n,) uint8
    colour: np.ndarray         # (n, 3) uint8
    ground: int
    fade: np.ndarray           # (H,) int64 in [0, 256]
    horizon: np.ndarray        # (3,) uint8
    sky_slot: int
    sky: np.ndarray            # (H, 3) uint8

    def __post_init__(self) -> None:
        if not 0 <= self.sky_slot < self.ground <= len(self.label) == len(self.colour):
            raise ValueError(f"a frame needs 0 <= sky_slot < ground <= slots, got sky_slot {self.sky_slot}, "
                             f"ground {self.ground}, {len(self.label)} labels, {len(self.colour)} colours")

    def row_colours(self) -> np.ndarray:
        """Colours (H, ground, 3) uint8 of the ground slots in each row."""
        f = self.fade[:, None, None]
        c = self.colour[:self.ground].astype(np.int64)[None]
        out = ((c * (256 - f) + self.horizon.astype(np.int64) * f + 128) >> 8).astype(np.uint8)
        out[:, self.sky_slot] = self.sky
        return out


@dataclass(frozen=True)
class Noise:
    """One frame's noise: pixel (i, j) adds tile[(i + dy) % th, (j + dx) % tw] (int8) and is
    clipped to 0..255."""

    tile: np.ndarray           # (th, tw) int8
    dy: int
    dx: int

    def image(self, height: int, width: int) -> np.ndarray:
        """The (height, width) int8 noise of the frame."""
        th, tw = self.tile.shape
        rows = (np.arange(height) + self.dy) % th
        cols = (np.arange(width) + self.dx) % tw
        return self.tile[rows[:, None], cols[None, :]]


NO_NOISE = Noise(tile=np.zeros((1, 1), np.int8), dy=0, dx=0)


@lru_cache(maxsize=8)
def _signed_planes(tile_bytes: bytes, shape: tuple[int, int], height: int, width: int) -> tuple:
    """The tile repeated over (height + th, width + tw), as its positive and negative parts
    (uint8), for OpenCV's saturating add and subtract at the frame's offset."""
    tile = np.frombuffer(tile_bytes, np.int8).reshape(shape).astype(np.int16)
    reps = (-(-(height + shape[0]) // shape[0]), -(-(width + shape[1]) // shape[1]))
    big = np.tile(tile, reps)
    return np.maximum(big, 0).astype(np.uint8), np.maximum(-big, 0).astype(np.uint8)


@jit
def _label_kernel(code, table, out):
    """out = table[code], row by row (a plain gather that vectorises)."""
    H, W = code.shape
    for y in range(H):
        cr, orow = code[y], out[y]
        for x in range(W):
            orow[x] = table[cr[x]]


@jit_inline
def _row_colours(tab, y, chans, ground, base, fade, horizon, sky_slot, sky, last, keep) -> None:
    """Row y's two Bayer positions of the table: the ground slots blended towards the horizon
    colour by the row's fade (only where it changed since the last row of that parity: ``last``)
    and the sky slot set to the row's sky colour; ``keep``: the bits of an entry left as they
    are (0, or _rows_kernel's label byte 0xFF00)."""
    p, f = 2 * (y & 1), fade[y]
    for q in range(p, p + 2):
        ch = chans[q]
        if f != last[y & 1]:
            for s in range(ground):
                v = (np.int64(base[s, ch]) * (256 - f) + np.int64(horizon[ch]) * f + 128) >> 8
                tab[4 * s + q] = (tab[4 * s + q] & keep) | v
        tab[4 * sky_slot + q] = (tab[4 * sky_slot + q] & keep) | sky[y, ch]
    last[y & 1] = f


@jit
def _mosaic_kernel(code, tab, chans, ground, base, fade, horizon, sky_slot, sky, out):
    """out[y, x] = tab[4 code[y, x] + 2 (y & 1) + (x & 1)] (slot-major, one entry per Bayer
    position; one flat table, so that the pixel loop stays a plain gather), with row y's two
    positions of the ground slots set to Frame.row_colours' first (again only where the fade
    changed since the last row of that parity) and of the sky slot to the row's sky colour."""
    H, W = code.shape
    last = np.full(2, -1, np.int64)
    for y in range(H):
        p = 2 * (y & 1)
        _row_colours(tab, y, chans, ground, base, fade, horizon, sky_slot, sky, last, 0)
        cr, orow = code[y], out[y]
        for x in range(W):
            orow[x] = tab[4 * np.intp(cr[x]) + p + (x & 1)]


def label_from_code(frame: Frame, kernel: bool | None = None) -> np.ndarray:
    """trainId image (H, W) uint8 of a frame: label[code] (kernel None = RSS_NUMBA)."""
    if not use_kernels(kernel):
        return frame.label[frame.code]
    out = np.empty(frame.code.shape, np.uint8)
    _label_kernel(np.ascontiguousarray(frame.code), frame.label, out)
    return out


def _rgb_reference(frame: Frame, noise: Noise) -> np.ndarray:
    H, W = frame.code.shape
    rgb = frame.colour[frame.code]
    rows = np.broadcast_to(np.arange(H)[:, None], (H, W))
    ground = frame.code < frame.ground
    rgb[ground] = frame.row_colours()[rows[ground], frame.code[ground]]
    return np.clip(rgb + noise.image(H, W)[..., None].astype(np.int16), 0, 255).astype(np.uint8)


def _looked_up(frame: Frame, chans: np.ndarray, noise: Noise) -> np.ndarray:
    """(H, W) uint8: channel chans[2 (i & 1) + (j & 1)] of pixel (i, j)'s colour, plus its
    noise (the kernel's gather, then OpenCV's saturating add and subtract)."""
    H, W = frame.code.shape
    tab = np.ascontiguousarray(frame.colour[:, chans])                   # (n, 4), rows per Bayer position
    out = np.empty((H, W), np.uint8)
    _mosaic_kernel(np.ascontiguousarray(frame.code), tab.reshape(-1), chans, int(frame.ground), frame.colour,
                   frame.fade, frame.horizon, int(frame.sky_slot), np.ascontiguousarray(frame.sky), out)
    if noise.tile.any():
        th, tw = noise.tile.shape
        pos, neg = _signed_planes(noise.tile.tobytes(), (th, tw), H, W)
        cv2.add(out, pos[noise.dy:noise.dy + H, noise.dx:noise.dx + W], dst=out)
        cv2.subtract(out, neg[noise.dy:noise.dy + H, noise.dx:noise.dx + W], dst=out)
    return out


def rgb_from_code(frame: Frame, noise: Noise = NO_NOISE, kernel: bool | None = None) -> np.ndarray:
    """The colour image (H, W, 3) uint8 of a frame, the noise of pixel (i, j) added to each of
    its channels: what the sensor would see through a colour filter at every pixel (kernel
    None = RSS_NUMBA; the kernel path looks up each channel like bayer_from_code)."""
    if not use_kernels(kernel):
        return _rgb_reference(frame, noise)
    return cv2.merge([_looked_up(frame, np.full(4, c, np.int64), noise) for c in range(3)])


def bayer_from_code(frame: Frame, pattern: str, noise: Noise = NO_NOISE, kernel: bool | None = None) -> np.ndarray:
    """The Bayer mosaic (`pattern` names the top-left 2x2 block row by row, e.g. gbrg) of a
    frame with noise: pipeline.robotcar.mosaic(rgb_from_code(frame, noise), pattern), which it
    is when the kernels are off; else the kernel looks up only the channel each pixel keeps and
    OpenCV adds the noise."""
    pattern = pattern.lower()
    if not use_kernels(kernel):
        return mosaic(_rgb_reference(frame, noise), pattern)
    return _looked_up(frame, np.array(["rgb".index(c) for c in pattern], np.int64), noise)


@jit
def _rows_kernel(code, tab, chans, ground, base, fade, horizon, sky_slot, sky, pos, neg, dy, dx,
                 bayer_rows, label_rows):
    """_mosaic_kernel's look-up and label[code] as one gather (tab: uint16 entries, the
    label in the high byte), then OpenCV's saturating add of pos and subtract of neg (the noise
    planes at the frame's offset), each image written after a 0 (PNG filter None) per row:
    png.encode_rows' layout."""
    H, W = code.shape
    last = np.full(2, -1, np.int64)
    buf = np.empty(W, np.uint16)
    for y in range(H):
        p = 2 * (y & 1)
        _row_colours(tab, y, chans, ground, base, fade, horizon, sky_slot, sky, last, 0xFF00)
        cr, pr, nr = code[y], pos[dy + y, dx:dx + W], neg[dy + y, dx:dx + W]
        brow, lrow = bayer_rows[y, 1:], label_rows[y, 1:]
        bayer_rows[y, 0] = 0
        label_rows[y, 0] = 0
        for x in range(W):                        # plain loops over the row: each vectorises
            buf[x] = tab[4 * np.intp(cr[x]) + p + (x & 1)]
        for x in range(W):
            v = min(np.int16(buf[x] & 0xFF) + np.int16(pr[x]), np.int16(255))
            brow[x] = max(v - np.int16(nr[x]), np.int16(0))
            lrow[x] = buf[x] >> 8


def bayer_label_rows(frame: Frame, pattern: str, noise: Noise = NO_NOISE,
                     kernel: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """bayer_from_code and label_from_code of a frame as the rows png.encode_rows writes:
    (H, W + 1) uint8 each, a 0 (filter None) before every row (kernel None = RSS_NUMBA: one
    pass over the code image instead of two, and no copy into PNG rows)."""
    pattern = pattern.lower()
    if not use_kernels(kernel):
        return (filter_rows(bayer_from_code(frame, pattern, noise, kernel=False), FILTER_NONE),
                filter_rows(label_from_code(frame, kernel=False), FILTER_NONE))
    H, W = frame.code.shape
    chans = np.array(["rgb".index(c) for c in pattern], np.int64)
    th, tw = noise.tile.shape
    pos, neg = _signed_planes(noise.tile.tobytes(), (th, tw), H, W)
    tab = frame.colour[:, chans].astype(np.uint16) | (frame.label.astype(np.uint16)[:, None] << 8)
    bayer, label = np.empty((H, W + 1), np.uint8), np.empty((H, W + 1), np.uint8)
    _rows_kernel(np.ascontiguousarray(frame.code), tab.reshape(-1), chans, int(frame.ground), frame.colour,
                 frame.fade, frame.horizon, int(frame.sky_slot), np.ascontiguousarray(frame.sky),
                 pos, neg, int(noise.dy), int(noise.dx), bayer, label)
    return bayer, label
