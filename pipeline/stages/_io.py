"""Small I/O helpers shared by the stages: label PNGs and npz files written to the engine's
temporary output path, read back with errors that name the file."""

from __future__ import annotations

import io
import os
import re
import threading
import zipfile
import zlib
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from pipeline.errors import FormatError

class FileCache:
    """A small per-process LRU of decoded files, keyed by (path, mtime) so that an edited file
    is read again. Consecutive items share inputs (an image serves several LiDAR scans, a radar
    scan serves ``scans`` stack items): this reads each once per worker."""

    def __init__(self, size: int, load: Callable[[str], Any]):
        self.size, self.load = int(size), load
        self.data: "OrderedDict[tuple, Any]" = OrderedDict()

    def get(self, path: str | os.PathLike) -> Any:
        try:
            key = (str(path), os.path.getmtime(path))
        except OSError:
            return self.load(str(path))          # the loader raises the error naming the file
        if key in self.data:
            self.data.move_to_end(key)
            return self.data[key]
        value = self.data[key] = self.load(str(path))
        while len(self.data) > self.size:
            self.data.popitem(last=False)
        return value


# Label maps are long runs of one value, so PNG's row filters buy nothing: with no filter,
# libpng skips the per-row filter search (3x faster encoding than its adaptive choice) and
# decoding skips unfiltering; zlib level 1 then compresses the runs about 60:1.
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")


def _fast_png_ok(shape: tuple[int, int]) -> bool:
    """Whether the deflate kernel may write this map: libpng shrinks zlib's window (other
    bytes) for images of at most 16 KiB, the kernel must be on (RSS_NUMBA) and must give this
    zlib's bytes (checked once per process)."""
    if (shape[1] + 1) * shape[0] <= 16384:
        return False
    from . import _deflate
    from pipeline.numba_kernels import use_kernels
    return use_kernels(None) and _deflate.matches_zlib()


_ROWS = threading.local()


def _row_buffer(h: int, w: int) -> np.ndarray:
    """A zeroed (h, w + 1) uint8 buffer per thread and size, reused by the next map of that
    size (cameras differ in size; a fresh 1 MB buffer per item costs page faults)."""
    bufs = getattr(_ROWS, "bufs", None)
    if bufs is None:
        bufs = _ROWS.bufs = {}
    buf = bufs.get((h, w))
    if buf is None:
        if len(bufs) >= 8:
            bufs.clear()
        buf = bufs[(h, w)] = np.zeros((h, w + 1), np.uint8)
    return buf


def encode_label_png(label: np.ndarray) -> bytes | None:
    """The PNG bytes cv2.imencode gives for a 2-D uint8 map with _PNG_FAST (libpng: rows with
    filter byte 0, one zlib level-1 stream cut into 8192-byte IDAT chunks); None if encoding
    failed. Maps over 16 KiB are deflated by the numba kernel (same bytes, ~3x faster, see
    _deflate), smaller ones by cv2."""
    h, w = label.shape
    if not _fast_png_ok((h, w)):
        ok, buf = cv2.imencode(".png", label, _PNG_FAST)
        return buf.tobytes() if ok else None
    from ._deflate import compress1
    rows = _row_buffer(h, w)                     # column 0: filter type None (stays 0)
    rows[:, 1:] = label
    z = compress1(rows)
    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes((8, 0, 0, 0, 0))
    parts = [b"\x89PNG\r\n\x1a\n", _png_chunk(b"IHDR", ihdr)]
    parts += [_png_chunk(b"IDAT", z[i:i + 8192]) for i in range(0, len(z), 8192)]
    parts.append(_png_chunk(b"IEND", b""))
    return b"".join(parts)


def write_label_png(path: str | os.PathLike, label: np.ndarray) -> None:
    """Write a 2-D uint8 map as PNG at ``path`` (any file name: encoded in memory first)."""
    label = np.ascontiguousarray(label, dtype=np.uint8)
    if label.ndim != 2:
        raise ValueError(f"label map must be 2-D, got shape {label.shape}")
    data = encode_label_png(label)
    if data is None:
        raise FormatError(path, "PNG encoding failed")
    with open(path, "wb") as f:
        f.write(data)


def read_label_png(path: str | os.PathLike) -> np.ndarray:
    """Read a single-channel 8-bit PNG label map; FormatError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "label image not found")
    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise FormatError(path, "not a readable PNG (corrupt or truncated)")
    if img.ndim != 2 or img.dtype != np.uint8:
        raise FormatError(path, f"expected a single-channel uint8 label map, got shape "
                                f"{img.shape} dtype {img.dtype}")
    return img


def write_npz(path: str | os.PathLike, **arrays) -> None:
    """np.savez at exactly ``path`` (np.savez would append .npz to a temporary name)."""
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def read_npz(path: str | os.PathLike, keys: tuple[str, ...], *layouts: tuple[str, ...], what: str = "",
             in_place: bool = False) -> dict[str, np.ndarray]:
    """Load the named arrays of an npz (no pickles); FormatError naming the file otherwise.

    ``layouts``: other key sets an older writer used; the first set the file holds whole is
    read (a file holding none is named with the set it comes closest to). ``what`` names the
    kind of file in that message (``"not a fuse output: missing arrays ..."``). ``in_place``:
    an uncompressed npz is read in one go and its arrays viewed in place (read-only)."""
    layouts = (keys,) + layouts
    if in_place and (stored := _stored_npz(path)) is not None:
        whole = next((ks for ks in layouts if all(k in stored for k in ks)), None)
        if whole is not None:
            return {k: stored[k] for k in whole}
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = max(layouts, key=lambda ks: sum(k in z.files for k in ks))   # ties: the first
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise FormatError(path, f"{'not ' + what + ': ' if what else ''}missing arrays {missing} "
                                        f"(has {z.files})")
            return {k: z[k] for k in keys}
    except FormatError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise FormatError(path, f"unreadable npz: {err}") from err


_NPY_HEADER = re.compile(r"\{'descr': '([<>|][a-z][0-9]+)', 'fortran_order': False, 'shape': \(([0-9, ]*)\), \}")


def _stored_npz(path: str | os.PathLike) -> dict[str, np.ndarray] | None:
    """The arrays of an uncompressed npz (``np.savez``), read in one go and viewed in place
    (read-only; 0.3 ms instead of np.load's 1.4 for a fuse output: zipfile and the header's
    literal_eval per array cost more than the bytes); CRCs checked. None for anything else
    (compressed members, other headers, a damaged file), which np.load then reads or names."""
    try:
        with open(path, "rb") as f:
            data = f.read()
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
    except (OSError, zipfile.BadZipFile, ValueError, EOFError):
        return None
    out = {}
    for info in infos:
        start = info.header_offset + 30
        if (info.compress_type != zipfile.ZIP_STORED or not info.filename.endswith(".npy")
                or data[info.header_offset:info.header_offset + 4] != b"PK\x03\x04"):
            return None
        start += int.from_bytes(data[start - 4:start - 2], "little") + int.from_bytes(data[start - 2:start], "little")
        blob = memoryview(data)[start:start + info.file_size]
        if len(blob) != info.file_size or zlib.crc32(blob) != info.CRC or bytes(blob[:6]) != b"\x93NUMPY":
            return None
        wide = blob[6] >= 2
        hlen = int.from_bytes(blob[8:12] if wide else blob[8:10], "little")
        body = 12 if wide else 10
        m = _NPY_HEADER.match(bytes(blob[body:body + hlen]).decode("latin1"))
        if m is None:
            return None
        dtype = np.dtype(m.group(1))
        shape = tuple(int(v) for v in m.group(2).replace(" ", "").split(",") if v)
        count = int(np.prod(shape)) if shape else 1
        if body + hlen + count * dtype.itemsize != info.file_size:
            return None
        arr = np.frombuffer(data, dtype, count, offset=start + body + hlen).reshape(shape)
        out[info.filename[:-4]] = arr
    return out


def peak_rss_mb() -> float:
    """This process's peak resident memory so far (MB), reported in each item's info."""
    import resource
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
