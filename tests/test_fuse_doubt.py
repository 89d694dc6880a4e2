"""Doubt in fuse: no label from a camera near a class boundary, or where the label belongs to a
nearer surface (small synthetic scenes and random arrays against slow references)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.classes import TRAIN_ID
from pipeline.robotcar import CameraModel
from pipeline.stages.fuse import Params, label_points
from pipeline.stages.projection import (NO_LABEL, borrowed_label, near_other_class, pixel_indices,
                                        zbuffer_visible)

POLE, BUILDING = TRAIN_ID["pole"], TRAIN_ID["building"]
# camera frame x forward: u = f*y/x + c, v = f*z/x + c
G = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], float)
F, C, SIZE = 200.0, 100.0, 200


def _params(**kw) -> Params:
    """fuse.Params with doubt off unless asked for (the defaults doubt: stages.yaml's 1 px, 8 px, 0.1)."""
    return Params(**{"boundary_px": 0, "depth_doubt_px": 0, "depth_doubt_rel": 0.0, **kw})


def _model() -> CameraModel:
    return CameraModel("mono_left", F, F, C, C, G, SIZE, SIZE)


def _at_pixels(u: np.ndarray, v: np.ndarray, x: float) -> np.ndarray:
    """Camera-frame points at depth x that project to pixel centres (u, v)."""
    return np.column_stack([np.full(u.size, x), (u - C) * x / F, (v - C) * x / F])


def _pole_scene():
    """A pole 10 m ahead (columns 97..103) in front of a wall 15 m ahead, and a segmentation
    that bloats the pole by 3 px (columns 94..106). LiDAR-like sampling: points on rows 8 px
    apart (ring gaps), 2 px apart along a row; wall points also between the pole's rows."""
    label_map = np.full((SIZE, SIZE), BUILDING, np.uint8)
    label_map[:, 94:107] = POLE
    rows = np.arange(20, 181, 8)
    pu, pv = np.meshgrid(np.arange(97, 104, 2), rows)
    pole = _at_pixels(pu.ravel().astype(float), pv.ravel().astype(float), 10.0)
    wu, wv = np.meshgrid(np.arange(40, 161, 2), np.concatenate([rows, rows + 4]))
    wu, wv = wu.ravel(), wv.ravel()
    visible = (wu < 97) | (wu > 103) | np.isin(wv, rows + 4)     # not hidden on the pole's rows
    wall = _at_pixels(wu[visible].astype(float), wv[visible].astype(float), 15.0)
    in_bloat = (wu[visible] >= 94) & (wu[visible] <= 106)
    return label_map, pole, wall, in_bloat


def test_wall_behind_a_bloated_pole_takes_no_pole_label_and_the_pole_keeps_it():
    label_map, pole, wall, in_bloat = _pole_scene()
    pts = np.vstack([pole, wall])
    n = pole.shape[0]
    today = label_points(pts, label_map, _model(), np.eye(4), _params())
    assert (today[n:][in_bloat] == POLE).sum() > 20          # the failure being fixed
    doubt = _params(boundary_px=1, depth_doubt_px=8, depth_doubt_rel=0.05)
    lab = label_points(pts, label_map, _model(), np.eye(4), doubt)
    assert (lab[:n] == POLE).all()                           # the pole's own points keep it
    assert not (lab[n:] == POLE).any()                       # no wall point borrows it
    assert (lab[n:][~in_bloat] == BUILDING).mean() > 0.9     # the wall away from it keeps its own
    # each rule alone: the boundary mask takes the bloat's outer pixel, the depth test the rest
    only_b = label_points(pts, label_map, _model(), np.eye(4), _params(boundary_px=1))
    assert 0 < (only_b[n:] == POLE).sum() < (today[n:] == POLE).sum()
    only_d = label_points(pts, label_map, _model(), np.eye(4), _params(depth_doubt_px=8))
    assert not (only_d[n:] == POLE).any() and (only_d[:n] == POLE).all()


def test_a_point_inside_a_large_uniform_region_keeps_its_label():
    label_map = np.full((SIZE, SIZE), BUILDING, np.uint8)
    label_map[:, :30] = POLE                                 # another class, far away
    u, v = np.meshgrid(np.arange(60, 181, 3.0), np.arange(20, 181, 8.0))
    pts = _at_pixels(u.ravel(), v.ravel(), 12.0)
    for p in (_params(boundary_px=3), _params(boundary_px=3, depth_doubt_px=12, depth_doubt_rel=0.05)):
        assert (label_points(pts, label_map, _model(), np.eye(4), p) == BUILDING).all()
    # and a point right at that boundary does not
    edge = _at_pixels(np.array([31.0]), np.array([100.0]), 12.0)
    assert label_points(edge, label_map, _model(), np.eye(4), _params(boundary_px=3))[0] == NO_LABEL


def test_an_oblique_wall_keeps_its_labels_with_the_relative_tolerance():
    """A wall turned 31 degrees away from facing the camera, 10-14 m ahead: across a block
    neighbourhood (up to 15 px, ~1 m of wall) its depth changes by more than 0.5 m, which is
    no occluder; a tolerance of 5 % of the depth (0.5-0.7 m here) lets it be."""
    y, z = np.meshgrid(np.linspace(-4, 4, 200), np.linspace(-1.0, 1.0, 12))
    pts = np.column_stack([(12 + 0.6 * y).ravel(), y.ravel(), z.ravel()])
    label_map = np.full((SIZE, SIZE), BUILDING, np.uint8)
    base = label_points(pts, label_map, _model(), np.eye(4), _params())
    abs_only = label_points(pts, label_map, _model(), np.eye(4), _params(depth_doubt_px=8))
    rel = label_points(pts, label_map, _model(), np.eye(4), _params(depth_doubt_px=8, depth_doubt_rel=0.05))
    kept = lambda lab: (lab == BUILDING).sum() / (base == BUILDING).sum()  # noqa: E731
    assert (base == BUILDING).sum() > 2000
    assert kept(abs_only) < 0.9 and kept(rel) > 0.97


def _today(points, label_map, model, params: Params) -> np.ndarray:
    """The labels before doubt existed: project, z-buffer, read the pixel."""
    H, W = label_map.shape
    uv, depth, valid = model.project(points)
    out = np.full(points.shape[0], NO_LABEL, np.uint8)
    idx = np.nonzero(valid)[0]
    row, col = pixel_indices(uv[idx], (H, W))
    if params.zbuffer:
        keep = zbuffer_visible(row, col, depth[idx], (H, W), params.zbuffer_splat_px, params.zbuffer_tolerance_m)
        idx, row, col = idx[keep], row[keep], col[keep]
    out[idx] = label_map[row, col]
    return out


@pytest.mark.parametrize("zbuffer", [True, False])
def test_no_doubt_reproduces_the_labels_of_before_exactly(zbuffer):
    rng = np.random.default_rng(4)
    label_map = rng.integers(0, 19, (SIZE // 8, SIZE // 8)).astype(np.uint8).repeat(8, 0).repeat(8, 1)
    pts = np.column_stack([rng.uniform(1, 30, 5000), rng.uniform(-20, 20, 5000), rng.uniform(-10, 10, 5000)])
    p = _params(zbuffer=zbuffer, boundary_px=0, depth_doubt_px=0)
    lab = label_points(pts, label_map, _model(), np.eye(4), p)
    assert np.array_equal(lab, _today(pts, label_map, _model(), p))
    assert (lab != NO_LABEL).sum() > 1000
    # a doubting setting does change them (the comparison can fail)
    assert not np.array_equal(label_points(pts, label_map, _model(), np.eye(4), _params(boundary_px=1)), lab)


def _near_other_class_slow(label_map: np.ndarray, r: int) -> np.ndarray:
    H, W = label_map.shape
    out = np.zeros((H, W), bool)
    for i in range(H):
        for j in range(W):
            win = label_map[max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1]
            out[i, j] = (win != label_map[i, j]).any()
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_near_other_class_matches_a_slow_reference(seed):
    rng = np.random.default_rng(seed)
    H, W = rng.integers(15, 40, 2)
    # blobs of a few labels (coarse cells upsampled) plus isolated single pixels
    lab = rng.integers(0, 4, (H // 5 + 1, W // 5 + 1)).astype(np.uint8).repeat(5, 0).repeat(5, 1)[:H, :W]
    lab = np.ascontiguousarray(lab)
    lab[rng.integers(0, H, 6), rng.integers(0, W, 6)] = 255
    row, col = np.divmod(np.arange(H * W), W)                 # every pixel, in any order
    perm = rng.permutation(row.size)
    for r in (0, 1, 2, 3):
        got = near_other_class(lab, row[perm], col[perm], r)
        assert np.array_equal(got, _near_other_class_slow(lab, r).ravel()[perm]), r


def _borrowed_slow(row, col, depth, labels, B, tol, rel):
    out = np.zeros(row.size, bool)
    for i in range(row.size):
        same = ((np.abs(row // B - row[i] // B) <= 1) & (np.abs(col // B - col[i] // B) <= 1)
                & (labels == labels[i]))
        out[i] = (depth[same] < depth[i] - max(tol, rel * depth[i])).any()
    return out


@pytest.mark.parametrize("B", [1, 3, 8])
def test_borrowed_label_matches_a_slow_reference(B):
    rng = np.random.default_rng(B)
    H, W, n = 45, 70, 800
    row, col = rng.integers(0, H, n), rng.integers(0, W, n)
    depth = rng.uniform(2, 30, n).astype(np.float32)
    labels = rng.choice(np.array([0, 2, 5, 13, 255], np.uint8), n)
    got = borrowed_label(row, col, depth, labels, (H, W), B, 0.5, 0.05)
    assert np.array_equal(got, _borrowed_slow(row, col, depth, labels, B, 0.5, 0.05))
    assert 0 < got.sum() < n
    assert borrowed_label(row[:0], col[:0], depth[:0], labels[:0], (H, W), B, 0.5, 0.05).size == 0


def test_choose_labels_random_is_the_kth_labelling_camera_as_before():
    """The per-column pass picks what the cumsum/argmax formulation picked, draw for draw."""
    from pipeline.stages.projection import choose_labels
    rng = np.random.default_rng(9)
    for C in (1, 2, 4, 5):
        cand = np.where(rng.random((3000, C)) < 0.4, rng.integers(0, 19, (3000, C)), NO_LABEL).astype(np.uint8)
        has = cand != NO_LABEL
        n_has = has.sum(axis=1)
        k = np.floor(np.random.default_rng(C).random(3000) * n_has).astype(np.int64)
        pick = has & (np.cumsum(has, axis=1) - 1 == k[:, None])
        cam_ref = np.where(n_has > 0, np.argmax(pick, axis=1), -1)
        label, cam = choose_labels(cand, "random", np.random.default_rng(C))
        assert np.array_equal(cam, cam_ref) and cam.dtype == np.int8
        assert np.array_equal(label[cam >= 0], cand[np.flatnonzero(cam >= 0), cam[cam >= 0]])
        assert (label[cam < 0] == NO_LABEL).all() and (cam < 0).sum() == (n_has == 0).sum()
