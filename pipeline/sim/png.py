"""PNG writing for the simulator's greyscale images (Bayer mosaics, label maps, radar scans and
truths): the rows filtered with numpy (None, Sub or Up, one filter per image), deflated by
python-isal (Intel ISA-L's deflate: ~10x zlib's speed at a similar size on these images),
wrapped in a minimal PNG container (signature, IHDR, one IDAT, IEND). Any reader decodes the
files to the pixels cv2.imencode's give. ``RSS_ISAL=0`` (or reference=True) writes with
cv2.imencode instead: the reference, the same decoded pixels."""

from __future__ import annotations

import os
import struct

import cv2
import numpy as np

from pipeline.errors import PipelineError

FILTER_NONE, FILTER_SUB, FILTER_UP = 0, 1, 2
SIGNATURE = b"\x89PNG\r\n\x1a\n"
# RSS_ISAL=0 keeps cv2.imencode (like RSS_LIBDEFLATE=0 keeps zlib's inflate)
REFERENCE = os.environ.get("RSS_ISAL", "1") == "0"


class MissingIsal(PipelineError, ImportError):
    """python-isal is not installed in the running environment."""


def isal_zlib():
    """The isal.isal_zlib module, or MissingIsal naming the package and the fix."""
    try:
        from isal import isal_zlib as mod
    except ImportError as err:
        raise MissingIsal(
            f"the simulator writes its PNGs with python-isal (PyPI package 'isal', a dependency "
            f"in pyproject.toml) and this Python cannot import it ({err}): run `make setup` or "
            f"`pip install -e .[dev]` (RSS_ISAL=0 writes them with cv2 instead, several times slower)") from None
    return mod


def filter_rows(img: np.ndarray, filt: int) -> np.ndarray:
    """(H, W * bytes per pixel + 1) uint8: each row's filter byte, then the row filtered by
    `filt` (FILTER_NONE, FILTER_SUB: minus the pixel to the left, FILTER_UP: minus the row
    above; modulo 256, byte by byte, as PNG defines them). 16-bit pixels are big-endian."""
    H, W = img.shape
    bpp = img.dtype.itemsize
    data = img.astype(">u2", copy=False).view(np.uint8).reshape(H, W * 2) if bpp == 2 else img
    raw = np.empty((H, W * bpp + 1), np.uint8)
    raw[:, 0] = filt
    if filt == FILTER_NONE:
        raw[:, 1:] = data
    elif filt == FILTER_SUB:
        raw[:, 1:1 + bpp] = data[:, :bpp]
        np.subtract(data[:, bpp:], data[:, :-bpp], out=raw[:, 1 + bpp:])
    elif filt == FILTER_UP:
        raw[0, 1:] = data[0]
        np.subtract(data[1:], data[:-1], out=raw[1:, 1:])
    else:
        raise ValueError(f"filter {filt}: only None (0), Sub (1) and Up (2) are written")
    return raw


def _chunk(kind: bytes, body: bytes, crc32) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc32(body, crc32(kind)))


def encode_png(img: np.ndarray, filt: int = FILTER_NONE, level: int = 1) -> bytes:
    """Greyscale PNG (8- or 16-bit) of img (H, W) uint8 / uint16: rows filtered by `filt`,
    one IDAT of isal_zlib.compress at `level` (0-3)."""
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16) or img.size == 0:
        raise ValueError(f"encode_png takes non-empty (H, W) uint8 or uint16 images, got {img.dtype} {img.shape}")
    return encode_rows(filter_rows(np.ascontiguousarray(img), filt), 8 * img.dtype.itemsize, level)


def encode_rows(raw: np.ndarray, bit_depth: int = 8, level: int = 1) -> bytes:
    """Greyscale PNG of rows already filtered (filter_rows' layout, (H, W * bytes per pixel + 1)
    uint8, C-contiguous): for images made in that layout (frame.bayer_label_rows), no copy."""
    if raw.ndim != 2 or raw.dtype != np.uint8 or bit_depth not in (8, 16) or not raw.flags.c_contiguous:
        raise ValueError(f"encode_rows takes C-contiguous (H, W * bytes + 1) uint8 rows, got {raw.dtype} {raw.shape}")
    H, W = raw.shape[0], (raw.shape[1] - 1) // (bit_depth // 8)
    if H == 0 or W == 0:
        raise ValueError(f"encode_rows: an empty image ({raw.shape} rows)")
    z = isal_zlib()
    idat = z.compress(raw, level)
    ihdr = struct.pack(">IIBBBBB", W, H, bit_depth, 0, 0, 0, 0)
    return (SIGNATURE + _chunk(b"IHDR", ihdr, z.crc32) + _chunk(b"IDAT", idat, z.crc32)
            + _chunk(b"IEND", b"", z.crc32))


def png_bytes(img: np.ndarray, filt: int, level: int, cv2_params: list[int],
              reference: bool | None = None) -> bytes:
    """The PNG of img: encode_png (reference None = not RSS_ISAL=0), else cv2.imencode with
    cv2_params (the reference: the same decoded pixels)."""
    if not (REFERENCE if reference is None else reference):
        return encode_png(img, filt, level)
    ok, buf = cv2.imencode(".png", img, cv2_params)
    if not ok:
        raise OSError("cv2 could not encode the PNG")
    return buf.tobytes()
