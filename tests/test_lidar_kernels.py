"""The LiDAR point path's storage and kernels: fuse's output layout (float32 world offsets from
the sequence origin, and the earlier float64 layout still read), and each numba kernel against
its numpy reference on random inputs (fuse's per-camera labelling and firing-time blend,
accumulate's height groups, the radar header's inflate)."""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import pytest

from pipeline.errors import FormatError
from pipeline.robotcar import CameraModel
from pipeline.stages.point_groups import PointGroup
from pipeline.stages import _inflate, fuse
from pipeline.stages.projection import signed_permutation

# camera frame x forward -> image frame (x right, y down, z forward)
G = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], float)


def _scan(rng, n=3000):
    pw = np.column_stack([rng.uniform(-80, 80, (n, 2)), rng.uniform(-3, 3, n)]) + [5123.4, -812.9, 40.2]
    return (rng.normal(size=(n, 3)).astype(np.float32), pw, rng.integers(0, 20, n).astype(np.uint8),
            rng.integers(-1, 4, n).astype(np.int8))


def test_fused_scan_round_trip_stores_float32_offsets_from_the_origin(tmp_path):
    rng = np.random.default_rng(0)
    pts, pw, lab, cam = _scan(rng)
    origin = np.array([5123.0, -813.0, 40.0])
    fuse.write_fused(tmp_path / "a.npz", pts, pw, origin, lab, cam, 123)
    f = fuse.read_fused(tmp_path / "a.npz")
    assert f.world.dtype == np.float32 and np.array_equal(f.world, (pw - origin).astype(np.float32))
    assert np.array_equal(f.origin, origin) and f.timestamp == 123
    assert np.array_equal(f.points, pts) and np.array_equal(f.label, lab) and np.array_equal(f.camera, cam)
    assert np.abs(f.world.astype(np.float64) + f.origin - pw).max() < 1e-3     # a millimetre
    # another origin: re-based (float32 rounding), not the stored bits
    other = fuse.read_fused(tmp_path / "a.npz", origin + [10.0, 0.0, 0.0])
    assert np.abs(other.world.astype(np.float64) + origin + [10, 0, 0] - pw).max() < 1e-3
    # 26 bytes a point instead of 38
    old = tmp_path / "old.npz"
    np.savez(old, points=pts, points_world=pw, label=lab, camera=cam, timestamp=np.int64(123))
    assert (tmp_path / "a.npz").stat().st_size < 0.7 * old.stat().st_size


def test_fused_scan_of_the_earlier_layout_reads_the_same_bits(tmp_path):
    rng = np.random.default_rng(1)
    pts, pw, lab, cam = _scan(rng)
    origin = np.array([5123.0, -813.0, 40.0])
    old = tmp_path / "old.npz"
    np.savez(old, points=pts, points_world=pw, label=lab, camera=cam, timestamp=np.int64(7))
    fuse.write_fused(tmp_path / "new.npz", pts, pw, origin, lab, cam, 7)
    a, b = fuse.read_fused(old, origin), fuse.read_fused(tmp_path / "new.npz", origin)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_read_fused_names_the_file_of_a_bad_one(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(FormatError, match="bad.npz"):
        fuse.read_fused(bad)
    other = tmp_path / "other.npz"
    np.savez(other, label=np.zeros(3, np.uint8))
    with pytest.raises(FormatError, match="other.npz.*missing"):
        fuse.read_fused(other)
    short = tmp_path / "short.npz"
    np.savez(short, points=np.zeros((2, 3), np.float32), world=np.zeros((3, 3), np.float32),
             origin=np.zeros(3), label=np.zeros(3, np.uint8), camera=np.zeros(3, np.int8), timestamp=np.int64(0))
    with pytest.raises(FormatError, match="short.npz.*points"):
        fuse.read_fused(short)


def test_signed_permutation_only_for_axis_swaps():
    axes, signs = signed_permutation(np.linalg.inv(G))
    p = np.random.default_rng(0).normal(size=(50, 3))
    Ginv = np.linalg.inv(G)
    assert np.array_equal(signs * p[:, axes], p @ Ginv[:3, :3].T + Ginv[:3, 3])
    R = np.eye(4)
    R[:2, :2] = [[0.6, -0.8], [0.8, 0.6]]
    assert signed_permutation(R) is None
    shifted = np.linalg.inv(G)
    shifted[0, 3] = 0.1
    assert signed_permutation(shifted) is None


def _camera_scene(rng, n):
    """Random points in front of and behind a 120 x 90 camera, a blocky random label map."""
    W, H = 120, 90
    model = CameraModel("mono_left", 60.0, 55.0, 59.3, 44.7, G, W, H)
    blocks = rng.integers(0, 6, (H // 6 + 1, W // 8 + 1)).astype(np.uint8)
    label_map = np.repeat(np.repeat(blocks, 6, 0), 8, 1)[:H, :W].copy()
    depth = rng.choice([4.0, 9.0, 20.0], n) + rng.normal(0, 0.3, n)
    u, v = rng.uniform(-10, W + 10, n), rng.uniform(-10, H + 10, n)
    x = depth * np.where(rng.random(n) < 0.1, -1, 1)          # a tenth behind the camera
    pts = np.column_stack([x, (u - 59.3) * depth / 60.0, (v - 44.7) * depth / 55.0])
    return pts, label_map, model


@pytest.mark.parametrize("seed", range(6))
def test_label_points_kernel_gives_the_reference_labels(seed):
    rng = np.random.default_rng(seed)
    pts, label_map, model = _camera_scene(rng, 4000)
    T = np.eye(4)
    T[:3, 3] = rng.normal(0, 0.2, 3)
    off = fuse.Params(boundary_px=0, depth_doubt_px=0, depth_doubt_rel=0.0)     # no doubt
    for params in (off, dataclasses.replace(off, zbuffer=False),
                   dataclasses.replace(off, boundary_px=1, depth_doubt_px=8, depth_doubt_rel=0.1),
                   dataclasses.replace(off, zbuffer_splat_px=0, boundary_px=2, depth_doubt_px=3, zbuffer_tolerance_m=0.2),
                   dataclasses.replace(off, depth_doubt_px=1, depth_doubt_rel=0.3)):
        want = fuse.label_points(pts, label_map, model, T, params, kernel=False)
        got = fuse.label_points(pts, label_map, model, T, params, kernel=True)
        assert (want != 255).sum() > 50
        assert np.array_equal(got, want), params


def test_label_points_kernel_falls_back_on_non_finite_points():
    rng = np.random.default_rng(9)
    pts, label_map, model = _camera_scene(rng, 500)
    pts[7] = np.nan
    params = fuse.Params(boundary_px=1, depth_doubt_px=8, depth_doubt_rel=0.0)
    want = fuse.label_points(pts, label_map, model, np.eye(4), params, kernel=False)
    assert np.array_equal(fuse.label_points(pts, label_map, model, np.eye(4), params, kernel=True), want)


def test_firing_time_blend_kernel_gives_the_reference_bits():
    from pipeline.geometry import PoseChain, se3_from_xyzrpy
    ts = np.arange(0, 1_000_001, 20_000, dtype=np.int64)
    v = np.zeros((ts.size, 6))
    v[:, 0], v[:, 5] = ts / 1e6 * 12.0, ts / 1e6 * 0.6
    chain = PoseChain(ts, se3_from_xyzrpy(v))
    rng = np.random.default_rng(3)
    pts = rng.uniform(-60, 60, (5000, 3)).astype(np.float32)
    T_vl = se3_from_xyzrpy(np.array([0.5, 0.3, -1.0, 0, 0, 3.1]))
    args = (chain, T_vl, pts, 500_000, 49_800, "firing")
    assert np.array_equal(fuse.points_to_world(*args, kernel=True), fuse.points_to_world(*args, kernel=False))


def test_height_group_kernel_gives_the_reference_group():
    from pipeline.geometry.se3 import se3_from_xyzrpy
    rng = np.random.default_rng(4)
    world = np.column_stack([rng.uniform(-100, 100, (20000, 2)), rng.uniform(-5, 5, 20000)]).astype(np.float32)
    cls_all = rng.choice(np.r_[np.arange(7), 255], 20000).astype(np.uint8)
    T = se3_from_xyzrpy(np.array([3.0, -2.0, 1.5, 0.03, -0.05, 0.7]))
    for moving in (False, True):
        got = PointGroup.of_scan(world, cls_all, moving, T, kernel=True)
        want = PointGroup.of_scan(world, cls_all, moving, T, kernel=False)
        assert len(want.cls) > 1000
        for name in ("xyz", "cls", "bucket", "normal", "centre"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        assert got.offset == want.offset and got.reach == pytest.approx(want.reach, rel=1e-12)


def test_inflate_gives_zlib_bytes_and_none_on_a_wrong_size():
    data = np.random.default_rng(5).integers(0, 40, 300_000).astype(np.uint8).tobytes()
    comp = zlib.compress(data, 6)
    assert bytes(_inflate.inflate(comp, len(data))) == data
    if _inflate._libdeflate() is not None:
        assert _inflate.inflate(comp, len(data) - 1) is None
        assert _inflate.inflate(comp[:-20], len(data)) is None


def test_plain_png_reader_gives_the_label_maps_cv2_decodes(tmp_path):
    import cv2
    from pipeline.stages._io import read_label_png, write_label_png
    rng = np.random.default_rng(6)
    lab = np.repeat(np.repeat(rng.integers(0, 19, (30, 40)), 9, 0), 7, 1).astype(np.uint8)
    write_label_png(tmp_path / "a.png", lab)
    got = _inflate.read_plain_png(tmp_path / "a.png")
    assert got is not None and got.flags.c_contiguous and np.array_equal(got, read_label_png(tmp_path / "a.png"))
    # filtered rows (cv2's default), colour, or not a PNG: left to libpng
    cv2.imwrite(str(tmp_path / "f.png"), lab)
    got = _inflate.read_plain_png(tmp_path / "f.png")
    assert got is None or np.array_equal(got, lab)
    cv2.imwrite(str(tmp_path / "c.png"), np.dstack([lab] * 3))
    assert _inflate.read_plain_png(tmp_path / "c.png") is None
    (tmp_path / "x.png").write_bytes(b"\x89PNG\r\n\x1a\nshort")
    assert _inflate.read_plain_png(tmp_path / "x.png") is None
    assert _inflate.read_plain_png(tmp_path / "missing.png") is None


def test_resolve_cells_fast_reuses_its_buffers_cleanly():
    from pipeline.stages import binning
    rng = np.random.default_rng(7)
    for n_cells in (1003, 1003, 64, 1003):                # reused, and a tail past the last word
        cell = rng.integers(0, n_cells, rng.integers(1, 3000))
        cls = rng.integers(0, 7, cell.size).astype(np.uint8)
        for rule in ("random", "vote"):
            got = binning.resolve_cells_fast(cell, cls, n_cells, rule, np.random.default_rng(1), "ignore")
            want = binning.resolve_cells(cell, cls, n_cells, rule, np.random.default_rng(1), "ignore")
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_choose_labels_kernel_draws_the_reference_labels():
    from pipeline.stages.projection import choose_labels
    rng = np.random.default_rng(8)
    for C in (1, 2, 4):
        cand = rng.integers(0, 19, (5000, C)).astype(np.uint8)
        cand[rng.random(cand.shape) < 0.5] = 255
        want = choose_labels(cand, "random", np.random.default_rng(3), kernel=False)
        got = choose_labels(cand, "random", np.random.default_rng(3), kernel=True)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        assert (want[1] == -1).any() and (want[1] >= 0).any()
