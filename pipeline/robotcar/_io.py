"""Small I/O helpers shared by the format modules: atomic writes and PNG decoding that turns
every failure into a FormatError naming the file."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import FormatError


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to a temporary file beside ``path`` and rename it into place, so a crash
    never leaves a half-written file under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def read_bytes(path: str | os.PathLike, what: str) -> bytes:
    """The file's bytes; a missing or unreadable file is a FormatError."""
    try:
        with open(path, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise FormatError(path, f"{what} file does not exist") from None
    except IsADirectoryError:
        raise FormatError(path, f"{what} path is a directory, not a file") from None
    except OSError as e:
        raise FormatError(path, f"cannot read {what} file: {e.strerror or e}") from None


def read_png(path: str | os.PathLike, what: str) -> np.ndarray:
    """Decode a PNG as stored (no colour conversion, any bit depth)."""
    data = read_bytes(path, what)
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise FormatError(path, f"{what} is not a PNG file ({len(data)} bytes, bad signature)")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError(path, f"{what} PNG could not be decoded (truncated or corrupt, "
                                f"{len(data)} bytes)")
    if not _png_complete(data):
        raise FormatError(path, f"{what} PNG is truncated (no IEND chunk, {len(data)} bytes)")
    return img


def _png_complete(data: bytes) -> bool:
    # IEND chunk: length 0, type IEND, CRC AE 42 60 82
    return data.rstrip(b"\x00").endswith(b"IEND\xaeB`\x82")


def encode_png(img: np.ndarray, path: str | os.PathLike, compression: int = 3) -> bytes:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise OSError(f"{path}: cv2 could not encode the PNG")
    return buf.tobytes()


def write_png(path: str | os.PathLike, img: np.ndarray, compression: int = 3) -> Path:
    """Lossless PNG, written atomically. ``img`` is stored as is (uint8 or uint16, 1 or 3
    channels in OpenCV's BGR order)."""
    return atomic_write_bytes(path, encode_png(img, path, compression))


def png_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR without decoding it; None when unreadable."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or not head.startswith(b"\x89PNG\r\n\x1a\n") or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
