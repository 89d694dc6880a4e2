"""The segment stage's numba paths against the references they replace, on random inputs:
the level-1 deflate kernel against zlib itself, label PNG bytes against cv2.imencode, the
boundary-pixel and component-count kernels against cv2, swaps with and without kernels."""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest

from pipeline.stages import _deflate, _io, oracle, oracle_swaps


def _blocky(shape, seed, k=19, n_rect=60):
    """Random rectangles of k classes (runs, edges, objects touching the border)."""
    rng = np.random.default_rng(seed)
    H, W = shape
    lab = np.full(shape, rng.integers(0, k), np.uint8)
    for _ in range(n_rect):
        y, x = rng.integers(0, H), rng.integers(0, W)
        h, w = rng.integers(1, max(2, H // 3)), rng.integers(1, max(2, W // 3))
        lab[y:y + h, x:x + w] = rng.integers(0, k)
    return lab


def _inputs(seed):
    """Byte strings of many kinds and sizes: random, few symbols, runs, periodic (long
    matches), sizes around zlib's window and its slides."""
    rng = np.random.default_rng(seed)
    yield np.zeros(0, np.uint8)
    yield np.array([5], np.uint8)
    yield np.zeros(2, np.uint8)
    for n in (3, 261, 262, 263, 32768, 65274, 65536, 65537, 98304 + 17):
        yield rng.integers(0, 4, n).astype(np.uint8)
    for _ in range(12):
        n = int(rng.integers(0, 400_000))
        kind = int(rng.integers(0, 4))
        if kind == 0:
            yield rng.integers(0, int(rng.integers(1, 257)), n).astype(np.uint8)
        elif kind == 1:
            vals = rng.integers(0, 30, n // 40 + 1)
            yield np.repeat(vals, rng.integers(1, 80, vals.size)).astype(np.uint8)[:n]
        elif kind == 2:
            yield np.tile(rng.integers(0, 256, int(rng.integers(1, 3000))), n // 1000 + 1).astype(np.uint8)[:n]
        else:
            yield np.zeros(n, np.uint8)


@pytest.mark.parametrize("seed", range(3))
def test_deflate_kernel_gives_zlib_level1_bytes(seed):
    for data in _inputs(seed):
        assert _deflate.compress1(data) == zlib.compress(data.tobytes(), 1), data.size
    assert _deflate.matches_zlib()


def test_deflate_kernel_on_label_rows_with_filter_bytes():
    for seed, shape in enumerate([(1024, 1024), (960, 1280), (300, 97)]):
        lab = _blocky(shape, seed, n_rect=200)
        rows = np.zeros((shape[0], shape[1] + 1), np.uint8)
        rows[:, 1:] = lab
        assert _deflate.compress1(rows) == zlib.compress(rows.tobytes(), 1)


@pytest.mark.parametrize("shape", [(16, 1023), (17, 1023), (128, 127), (129, 128), (5, 4000),
                                   (1024, 1024), (960, 1280), (3000, 5)])
def test_label_png_bytes_are_cv2s(shape, monkeypatch):
    rng = np.random.default_rng(shape[0])
    for lab in (_blocky(shape, 1), rng.integers(0, 256, shape).astype(np.uint8),
                np.zeros(shape, np.uint8)):
        want = cv2.imencode(".png", lab, _io._PNG_FAST)[1].tobytes()
        assert _io.encode_label_png(lab) == want
    monkeypatch.setattr("pipeline.numba_kernels.KERNELS", False)     # RSS_NUMBA=0: cv2 itself
    assert _io.encode_label_png(lab) == want


@pytest.mark.parametrize("shape", [(96, 128), (64, 64), (50, 37), (13, 10), (1, 40), (40, 1),
                                   (3, 5), (257, 250)])
def test_boundary_kernel_matches_cv2(shape):
    for seed in range(5):
        lab = _blocky(shape, seed)
        got = oracle.boundary_points(lab, kernel=True)
        want = oracle.boundary_points(lab, kernel=False)
        assert got.dtype == np.int32 and np.array_equal(got, want)
    flat = np.full(shape, 4, np.uint8)
    assert oracle.boundary_points(flat, kernel=True).shape == (0, 2)


def test_boundary_kernel_grows_its_buffer():
    yy, xx = np.mgrid[:600, :600]
    checker = ((yy + xx) % 2).astype(np.uint8)              # every pixel is a boundary
    got = oracle.boundary_points(checker, kernel=True)
    assert got.shape == (checker.size, 2)
    assert np.array_equal(got, oracle.boundary_points(checker, kernel=False))


def test_component_counts_match_cv2():
    rng = np.random.default_rng(0)
    for t in range(200):
        H, W = int(rng.integers(1, 70)), int(rng.integers(1, 70))
        small = rng.integers(0, int(rng.integers(1, 6)), (H, W)).astype(np.uint8)
        if t % 2:
            small = np.ascontiguousarray(np.repeat(np.repeat(small[::3, ::3], 3, 0), 3, 1)[:H, :W])
        counts = np.zeros(256, np.int64)
        oracle_swaps._component_counts(small, counts)
        for c in range(256):
            mask = cv2.compare(small, c, cv2.CMP_EQ)
            want = cv2.connectedComponents(mask, connectivity=8)[0] - 1 if mask.any() else 0
            assert counts[c] == want, (t, c)


@pytest.mark.parametrize("prob", [0.02, 0.3, 1.0])
def test_swap_kernel_path_equals_the_reference_path(prob):
    for seed, shape in enumerate([(1024, 1024), (240, 320), (50, 37), (9, 9)]):
        lab = _blocky(shape, seed, n_rect=120)
        r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
        got = oracle_swaps.swap_objects(lab, prob, r1, kernel=True)
        want = oracle_swaps.swap_objects(lab, prob, r2, kernel=False)
        assert np.array_equal(got, want)
        assert r1.random() == r2.random()                   # the same draws were made


def test_thin_box_kernel_matches_cv2():
    rng = np.random.default_rng(0)
    for v in range(256):                                  # every value, word and byte paths
        for shape, at in (((2, 17), (1, 9)), ((3, 8), (0, 7)), ((1, 5), (0, 0))):
            lab = np.zeros(shape, np.uint8)
            lab[at] = v
            want = cv2.boundingRect(cv2.LUT(lab, oracle._THIN_CODE))
            assert oracle._thin_rect(lab) == want, (v, shape)
    values = np.array([0, 1, 4, 5, 7, 8, 10, 11, 12, 13, 16, 17, 18, 19, 127, 128, 133, 255], np.uint8)
    for t in range(300):
        shape = (int(rng.integers(1, 40)), int(rng.integers(1, 70)))
        lab = np.where(rng.random(shape) < rng.choice([0.0, 0.002, 0.3]),
                       rng.choice(values, shape), 2).astype(np.uint8)
        assert oracle._thin_rect(lab) == cv2.boundingRect(cv2.LUT(lab, oracle._THIN_CODE))


@pytest.mark.parametrize("px", [1, 2, 3])
def test_bloat_kernel_path_equals_the_reference_path(px):
    for seed, shape in enumerate([(240, 320), (50, 37), (9, 9), (1, 30)]):
        lab = _blocky(shape, seed, n_rect=80)
        assert np.array_equal(oracle.bloat_thin(lab, px, kernel=True),
                              oracle.bloat_thin(lab, px, kernel=False))
    car = np.full((20, 30), 13, np.uint8)
    assert oracle.bloat_thin(car, 2, kernel=True) is car


@pytest.mark.parametrize("fraction", [0.05, 0.3, 1.0])
def test_edge_noise_kernel_path_equals_the_reference_path(fraction):
    for seed, shape in enumerate([(240, 320), (50, 37), (9, 9), (1, 30), (30, 1)]):
        lab = _blocky(shape, seed, n_rect=80)
        r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
        got = oracle.edge_noise(lab, fraction, r1, kernel=True)
        want = oracle.edge_noise(lab, fraction, r2, kernel=False)
        assert np.array_equal(got, want)
        assert r1.random() == r2.random()
        work = lab.copy()
        assert oracle.edge_noise(work, fraction, np.random.default_rng(seed), inplace=True,
                                 kernel=True) is work and np.array_equal(work, got)
