"""The oracle's cropped / cv2 fast paths against the plain whole-image versions they replaced
(kept here as the reference): same pixels, same random draws, on random blocky label maps."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.classes import TRAIN_ID
from pipeline.stages import oracle, oracle_swaps
from pipeline.stages._io import read_label_png, write_label_png

SHAPES = [(96, 128), (64, 64), (50, 37), (3, 5), (1, 9), (130, 101)]


def _ref_bloat_thin(label, px):
    if px <= 0:
        return label
    code = cv2.LUT(label, oracle._THIN_CODE)
    if cv2.countNonZero(code) == 0:
        return label
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    grown = cv2.dilate(code, kernel).ravel()
    idx = np.flatnonzero(grown)
    idx = idx[code.ravel()[idx] == 0]
    out = label.copy()
    out.ravel()[idx] = oracle._THIN_FROM_CODE[grown[idx]]
    return out


def _ref_edge_noise(label, fraction, rng):
    if fraction <= 0:
        return label
    H, W = label.shape
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    boundary = cv2.dilate(label, cross, borderType=cv2.BORDER_REPLICATE) != \
        cv2.erode(label, cross, borderType=cv2.BORDER_REPLICATE)
    r, c = np.nonzero(boundary)
    flip = rng.random(r.size) < fraction
    r, c = r[flip], c[flip]
    d = oracle._NEIGHBOURS[rng.integers(0, len(oracle._NEIGHBOURS), r.size)]
    out = label.copy()
    out[r, c] = label[np.clip(r + d[:, 0], 0, H - 1), np.clip(c + d[:, 1], 0, W - 1)]
    return out


def _ref_swap_objects(label, prob, rng):
    if prob <= 0:
        return label
    g = oracle_swaps._SWAP_GRID
    small = label[g // 2::g, g // 2::g]
    H, W = label.shape
    out = label.copy()
    present = np.unique(small)
    for c in sorted(oracle_swaps._SWAPS):
        if c not in present:
            continue
        n, comp = cv2.connectedComponents((small == c).view(np.uint8), connectivity=8)
        if n <= 1:
            continue
        swap = rng.random(n) < prob
        partner = np.asarray(oracle_swaps._SWAPS[c])[rng.integers(0, len(oracle_swaps._SWAPS[c]), n)]
        swap[0] = False
        if not swap.any():
            continue
        code_small = np.where(swap[comp], partner[comp] + 1, 0).astype(np.uint8)
        code = cv2.resize(code_small, (W, H), interpolation=cv2.INTER_NEAREST)
        code = cv2.dilate(code, np.ones((g + 1, g + 1), np.uint8))
        sel = (code > 0) & (label == c)
        out[sel] = code[sel] - 1
    return out


_CLASSES = np.array(sorted(set(oracle_swaps._SWAPS) | set(oracle.THIN_CLASSES) | {255}), np.uint8)


def _blocky(shape, seed, classes=_CLASSES, n_rect=40):
    """A label map of random rectangles (objects of many sizes, some touching the border)."""
    rng = np.random.default_rng(seed)
    H, W = shape
    lab = np.full(shape, rng.choice(classes), np.uint8)
    for _ in range(n_rect):
        y, x = rng.integers(0, H), rng.integers(0, W)
        h, w = rng.integers(1, max(2, H // 3)), rng.integers(1, max(2, W // 3))
        lab[y:y + h, x:x + w] = rng.choice(classes)
    return lab


@pytest.mark.parametrize("shape", SHAPES)
def test_boundary_points_are_numpys_nonzero_of_the_cross_gradient(shape):
    for seed in range(5):
        lab = _blocky(shape, seed)
        cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        want = np.nonzero(cv2.dilate(lab, cross, borderType=cv2.BORDER_REPLICATE)
                          != cv2.erode(lab, cross, borderType=cv2.BORDER_REPLICATE))
        got = oracle.boundary_points(lab)
        assert got.shape == (want[0].size, 2)
        assert np.array_equal(got[:, 0], want[0]) and np.array_equal(got[:, 1], want[1])
    assert oracle.boundary_points(np.full(shape, 7, np.uint8)).shape == (0, 2)


@pytest.mark.parametrize("shape", SHAPES)
def test_edge_noise_matches_the_whole_image_reference(shape):
    for seed in range(5):
        lab = _blocky(shape, seed)
        got = oracle.edge_noise(lab, 0.4, np.random.default_rng(seed))
        rng = np.random.default_rng(seed)
        want = _ref_edge_noise(lab, 0.4, rng)
        assert np.array_equal(got, want)
        assert (got != lab).any() or lab.size < 20
    flat = np.full(shape, 3, np.uint8)
    assert np.array_equal(oracle.edge_noise(flat, 0.5, np.random.default_rng(0)), flat)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("px", [1, 2, 4])
def test_bloat_thin_in_the_thin_box_matches_the_whole_image_reference(shape, px):
    for seed in range(4):
        lab = _blocky(shape, seed)
        want = _ref_bloat_thin(lab, px)
        got = oracle.bloat_thin(lab, px)
        assert np.array_equal(got, want)
    # one thin pixel in a corner: the box is clipped at the image edge
    lab = np.full(shape, TRAIN_ID["road"], np.uint8)
    lab[-1, -1] = TRAIN_ID["pole"]
    assert np.array_equal(oracle.bloat_thin(lab, px), _ref_bloat_thin(lab, px))
    no_thin = np.full(shape, TRAIN_ID["car"], np.uint8)
    assert oracle.bloat_thin(no_thin, px) is no_thin


@pytest.mark.parametrize("shape", SHAPES + [(960, 1280), (257, 250)])
@pytest.mark.parametrize("prob", [0.05, 0.5, 1.0])
def test_swap_objects_in_the_swap_box_matches_the_whole_image_reference(shape, prob):
    for seed in range(4):
        lab = _blocky(shape, seed, n_rect=60)
        r_got, r_want = np.random.default_rng(seed), np.random.default_rng(seed)
        got = oracle_swaps.swap_objects(lab, prob, r_got)
        want = _ref_swap_objects(lab, prob, r_want)
        assert np.array_equal(got, want)
        assert r_got.random() == r_want.random()        # the same number of draws was made
        if prob == 1.0 and min(shape) >= 50:
            assert (got != lab).any()


def test_corrupt_matches_the_reference_chain():
    lab = _blocky((240, 320), 3, n_rect=80)
    kw = dict(bloat_px=2, edge_fraction=0.3, swap_prob=0.3)
    got = oracle.corrupt(lab, rng=np.random.default_rng(5), **kw)
    rng = np.random.default_rng(5)
    want = _ref_edge_noise(_ref_bloat_thin(_ref_swap_objects(lab, 0.3, rng), 2), 0.3, rng)
    assert np.array_equal(got, want)
    before = lab.copy()
    oracle.corrupt(lab, rng=np.random.default_rng(5), **kw)
    assert np.array_equal(lab, before)                  # the input is never written


def test_label_png_is_a_plain_8bit_greyscale_png_that_round_trips(tmp_path):
    lab = _blocky((97, 131), 1)
    p = tmp_path / "x.png"
    write_label_png(p, lab)
    data = p.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    assert data[24] == 8 and data[25] == 0               # bit depth 8, colour type 0 (grey)
    assert np.array_equal(read_label_png(p), lab)
    assert np.array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), lab)
    assert len(data) < lab.size // 4                      # runs compress
    with pytest.raises(ValueError):
        write_label_png(tmp_path / "y.png", np.zeros((4, 4, 3), np.uint8))


def test_inplace_steps_equal_the_copying_ones():
    lab = _blocky((120, 160), 4, n_rect=80)
    want = oracle.bloat_thin(lab, 2)
    work = lab.copy()
    assert oracle.bloat_thin(work, 2, inplace=True) is work and np.array_equal(work, want)
    want = oracle.edge_noise(lab, 0.5, np.random.default_rng(1))
    work = lab.copy()
    assert oracle.edge_noise(work, 0.5, np.random.default_rng(1), inplace=True) is work
    assert np.array_equal(work, want)
    clean = oracle.corrupt(lab, bloat_px=0, edge_fraction=0.0, swap_prob=0.0, rng=np.random.default_rng(0))
    assert clean is not lab and np.array_equal(clean, lab)
