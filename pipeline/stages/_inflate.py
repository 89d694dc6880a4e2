"""Reading zlib streams and plain PNGs fast: the system's libdeflate through ctypes where it is
installed (3x zlib's inflate), zlib otherwise, the same bytes either way (``RSS_LIBDEFLATE=0``
keeps zlib). Used by segment (truth maps), fuse (label maps), radar_header (the radar header rows)
and stack (radar and truth scans); ``_deflate`` writes."""

from __future__ import annotations

import ctypes
import os
import struct
import threading
import zlib

import numpy as np

from pipeline.geometry.scratch import scratch


def read_plain_png(path) -> np.ndarray | None:
    """(H, W) uint8 of an 8-bit greyscale, non-interlaced PNG whose rows are all unfiltered
    (what ``_io.write_label_png`` writes), by ``inflate`` (libdeflate: 0.4 ms instead of cv2's
    1.3 for a 1280 x 960 label map); None for anything else or an unreadable file (the
    caller's reader then decodes it, or names the file in its error)."""
    rows = png_rows(path, scratch_name="png_rows")
    if rows is None or rows[:, 0].any():          # a filtered row: leave it to libpng
        return None
    return np.ascontiguousarray(rows[:, 1:])       # a copy: the rows are scratch


def png_rows(path, shape: tuple[int, int] | None = None, scratch_name: str | None = None) -> np.ndarray | None:
    """(H, W + 1) uint8 of an 8-bit greyscale, non-interlaced PNG (of ``shape`` (H, W) if
    given): each row's filter byte, then its (still filtered) bytes; None for any other PNG or
    an unreadable file. ``scratch_name``: inflated into this thread's scratch buffer of that
    name (``geometry.scratch``; valid until its next use), for a caller that copies what it
    keeps: a fresh 1-2 MB buffer per image faulted its pages in each time."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    pos, idat, ihdr, kind = 8, [], None, b""
    try:
        while pos + 8 <= len(data):
            size, kind = struct.unpack(">I4s", data[pos:pos + 8])
            body = data[pos + 8:pos + 8 + size]
            if kind == b"IHDR":
                ihdr = struct.unpack(">IIBBBBB", body)
            elif kind == b"IDAT":
                idat.append(body)
            elif kind == b"IEND":
                break
            pos += 12 + size
    except struct.error:
        return None
    if kind != b"IEND" or ihdr is None or ihdr[2:] != (8, 0, 0, 0, 0):
        return None
    W, H = int(ihdr[0]), int(ihdr[1])
    if shape is not None and (H, W) != tuple(shape):
        return None
    try:
        raw = inflate(b"".join(idat), H * (W + 1),
                      None if scratch_name is None else scratch(scratch_name, H * (W + 1), np.uint8))
    except zlib.error:
        return None
    if raw is None or len(raw) != H * (W + 1):
        return None
    return np.frombuffer(raw, np.uint8).reshape(H, W + 1)


def inflate(data: bytes, size: int, out: np.ndarray | None = None) -> bytes | np.ndarray | None:
    """The zlib stream ``data`` inflated, ``size`` bytes expected: by libdeflate when the system
    has it (3x faster than zlib on a radar scan: 4 ms instead of 11, the largest single cost of
    the stage), else zlib; the same bytes either way. None when libdeflate finds the stream
    corrupt or of another size (zlib.error from zlib). ``out``: a uint8 array of ``size`` that
    libdeflate fills and returns (zlib returns new bytes)."""
    dec = _libdeflate()
    if dec is None:
        return zlib.decompress(data)
    lib, handle = dec
    if out is None or out.dtype != np.uint8 or out.size != int(size) or not out.flags.c_contiguous:
        out = np.empty(int(size), np.uint8)
    n = ctypes.c_size_t(0)
    rc = lib.libdeflate_zlib_decompress(handle, data, len(data), out.ctypes.data, out.size, ctypes.byref(n))
    return out if rc == 0 and n.value == out.size else None


_DEFLATE = threading.local()


def library():
    """The system's libdeflate (ctypes), or None when it is not installed or RSS_LIBDEFLATE=0.
    Optional: every caller falls back to zlib, with the same bytes."""
    if not _LIB:
        lib = None
        if os.environ.get("RSS_LIBDEFLATE", "1") != "0":
            try:
                lib = ctypes.CDLL("libdeflate.so.0")
            except OSError:
                lib = None
        _LIB.append(lib)
    return _LIB[0]


_LIB: list = []


def _libdeflate():
    """(library, decompressor) of the system's libdeflate, one decompressor per thread (they
    are not thread-safe); None when it is not installed or RSS_LIBDEFLATE=0."""
    if not hasattr(_DEFLATE, "dec"):
        _DEFLATE.dec = None
        lib = library()
        if lib is not None:
            try:
                lib.libdeflate_alloc_decompressor.restype = ctypes.c_void_p
                lib.libdeflate_zlib_decompress.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t,
                                                           ctypes.c_void_p, ctypes.c_size_t,
                                                           ctypes.POINTER(ctypes.c_size_t)]
                lib.libdeflate_zlib_decompress.restype = ctypes.c_int
                handle = lib.libdeflate_alloc_decompressor()
                _DEFLATE.dec = (lib, handle) if handle else None
            except AttributeError:
                _DEFLATE.dec = None
    return _DEFLATE.dec
