"""Per-thread scratch arrays for the temporaries of a stage's per-item passes.

A radar scan's passes allocate arrays of a few MB each (the points near the band, their cells,
the padded polar grid of a resampling); glibc returns freed memory of that size to the system,
so each new one faults its pages in again (accumulate: ~3 500 page faults a radar scan, ~10 %
of its time; stack ~1 000 an item). A named buffer per thread, grown as needed and reused by the
next item, keeps those pages mapped (and warm in cache). What ``scratch`` hands out is valid
until the next call with the same name in the same thread: only for temporaries that never
leave the function that takes them.
"""

from __future__ import annotations

import threading

import numpy as np

_LOCAL = threading.local()


def scratch(name: str, shape: int | tuple[int, ...], dtype) -> np.ndarray:
    """An uninitialised C-contiguous array of ``shape`` and ``dtype`` on this thread's buffer
    ``name`` (grown to 1.25x what is asked when too small, never shrunk)."""
    shape = (int(shape),) if np.ndim(shape) == 0 else tuple(int(s) for s in shape)
    dtype = np.dtype(dtype)
    need = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    bufs = getattr(_LOCAL, "bufs", None)
    if bufs is None:
        bufs = _LOCAL.bufs = {}
    buf = bufs.get(name)
    if buf is None or buf.size < need:
        buf = bufs[name] = np.empty(max(need, int(1.25 * (0 if buf is None else buf.size))), np.uint8)
    return buf[:need].view(dtype).reshape(shape)
