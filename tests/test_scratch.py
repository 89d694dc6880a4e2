"""``geometry.scratch``: per-thread named buffers for per-item temporaries (reused, grown,
never shared between names or threads), and the padded polar grid made on one."""

from __future__ import annotations

import threading

import numpy as np

from pipeline.geometry.polar.resampler import _seam_padded
from pipeline.geometry.scratch import scratch


def test_scratch_reuses_grows_and_keeps_names_apart():
    a = scratch("t.a", 1000, np.float32)
    assert a.shape == (1000,) and a.dtype == np.float32 and a.flags.c_contiguous
    a[:] = 1.0
    b = scratch("t.b", (10, 3), np.int64)
    assert b.shape == (10, 3) and not np.shares_memory(a, b)
    again = scratch("t.a", 500, np.float32)
    assert np.shares_memory(again, a) and again.base is a.base      # the same pages, reused
    big = scratch("t.a", 10_000, np.uint8)
    assert big.size == 10_000
    other = []
    t = threading.Thread(target=lambda: other.append(scratch("t.a", 1000, np.float32)))
    t.start()
    t.join()
    assert not np.shares_memory(other[0], scratch("t.a", 1000, np.float32))


def test_seam_padded_is_the_concatenation():
    rng = np.random.default_rng(0)
    for dtype in (np.uint8, np.float32):
        polar = (rng.random((400, 37)) * 200).astype(dtype)
        got = _seam_padded(polar)
        assert np.array_equal(got, np.concatenate([polar[-1:], polar, polar[:1]], axis=0))
