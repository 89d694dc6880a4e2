"""Unit tests of the stages' pure array algorithms on synthetic arrays (no simulator needed)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.classes import EMPTY, IGNORE, TRAIN_ID
from pipeline.stages import binning, oracle, oracle_swaps, projection, splits


def test_zbuffer_hides_points_behind_a_nearer_surface():
    rng = np.random.default_rng(1)
    H, W = 40, 60
    n = 500
    row = rng.integers(0, H, n)
    col = rng.integers(0, W, n)
    depth = rng.uniform(5, 5.4, n)        # a "wall" at 5-5.4 m (within tolerance) ...
    # ... and points 3 m behind it, one pixel off their occluder (splat covers them)
    hidden_row = np.clip(row + 1, 0, H - 1)
    all_row = np.concatenate([row, hidden_row])
    all_col = np.concatenate([col, col])
    all_depth = np.concatenate([depth, depth + 3.0])
    vis = projection.zbuffer_visible(all_row, all_col, all_depth, (H, W), splat_px=1, tolerance_m=0.5)
    assert vis[:n].all()                   # the wall's points are their own nearest surface...
    assert not vis[n:].any()               # ...the ones behind it are occluded
    # without splatting, only points sharing a pixel with a wall point are hidden
    vis0 = projection.zbuffer_visible(all_row, all_col, all_depth, (H, W), splat_px=0, tolerance_m=0.5)
    shares = np.isin(hidden_row * W + col, row * W + col)
    assert np.array_equal(~vis0[n:], shares)


def test_pixel_indices_stay_inside_the_image():
    uv = np.array([[0.5, 0.5], [60.0, 40.0], [30.2, 10.9], [0.49, 3.5]])
    r, c = projection.pixel_indices(uv, (40, 60))
    assert r.tolist() == [1, 39, 11, 4] and c.tolist() == [1, 59, 30, 0]


def test_choose_labels_random_is_uniform_among_labelling_cameras_and_seeded():
    N = 40000
    cand = np.full((N, 4), 255, np.uint8)
    cand[:, 0] = 1
    cand[:, 2] = 7
    cand[:, 3] = 9
    cand[:100] = 255                        # no camera sees these
    lab, cam = projection.choose_labels(cand, "random", np.random.default_rng(0))
    assert (cam[:100] == -1).all() and (lab[:100] == 255).all()
    frac = np.bincount(cam[100:], minlength=4) / (N - 100)
    assert frac[1] == 0 and np.allclose(frac[[0, 2, 3]], 1 / 3, atol=0.01)
    assert np.array_equal(lab[100:], cand[np.arange(100, N), cam[100:]])
    lab2, cam2 = projection.choose_labels(cand, "random", np.random.default_rng(0))
    assert np.array_equal(cam, cam2)


def test_choose_labels_vote_takes_the_majority():
    cand = np.array([[3, 5, 5, 255], [255, 255, 255, 255], [2, 255, 2, 4], [8, 9, 255, 255]], np.uint8)
    lab, cam = projection.choose_labels(cand, "vote", np.random.default_rng(0))
    assert lab.tolist() == [5, 255, 2, 8]
    assert cam.tolist() == [1, -1, 0, 0]


def test_resolve_cells_random_matches_point_proportions_and_vote_majority():
    rng = np.random.default_rng(3)
    n_cells = 2000
    # every cell holds 3 points of class 1 and 1 of class 4
    cell = np.repeat(np.arange(n_cells), 4)
    cls = np.tile([1, 1, 1, 4], n_cells)
    perm = rng.permutation(cell.size)
    lab, cnt = binning.resolve_cells(cell[perm], cls[perm], n_cells + 10, "random",
                                     np.random.default_rng(5), "empty")
    assert (cnt[:n_cells] == 4).all() and (cnt[n_cells:] == 0).all()
    assert set(np.unique(lab[:n_cells])) <= {1, 4}
    assert abs((lab[:n_cells] == 1).mean() - 0.75) < 0.03
    assert (lab[n_cells:] == EMPTY).all()
    lab_v, _ = binning.resolve_cells(cell, cls, n_cells + 10, "vote", rng, "ignore")
    assert (lab_v[:n_cells] == 1).all() and (lab_v[n_cells:] == IGNORE).all()


def test_azimuth_index_fast_path_agrees_with_geometry_points_to_polar():
    from pipeline.geometry.polar import azimuth_index, points_to_polar, range_bin
    az = (np.arange(400) * 14 + 13) / 5600 * 2 * np.pi
    p = np.random.default_rng(0).uniform(-150, 150, (20000, 3))
    a_ref, r_ref = points_to_polar(p, az)
    a = azimuth_index(p[:, 0], p[:, 1], az)
    ok = a_ref >= 0
    assert np.mean(a[ok] == a_ref[ok]) > 0.9999
    r = range_bin(p[:, 0], p[:, 1], 0.0432)
    assert np.array_equal(r[ok], r_ref[ok])


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    lab = np.full((120, 160), TRAIN_ID["road"], np.uint8)
    lab[:40] = TRAIN_ID["building"]
    lab[:, 100:] = TRAIN_ID["vegetation"]
    for x in rng.integers(5, 95, 6):
        lab[20:100, x:x + 2] = TRAIN_ID["pole"]
    lab[60:90, 20:40] = TRAIN_ID["car"]
    lab[70:95, 60:66] = TRAIN_ID["person"]
    return lab


def test_oracle_corruption_is_seeded_and_moderate():
    lab = _scene()
    kw = dict(bloat_px=2, edge_fraction=0.3, swap_prob=0.02)
    a = oracle.corrupt(lab, rng=np.random.default_rng(7), **kw)
    b = oracle.corrupt(lab, rng=np.random.default_rng(7), **kw)
    c = oracle.corrupt(lab, rng=np.random.default_rng(8), **kw)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    wrong = (a != lab).mean()
    assert 0.005 < wrong < 0.2


def test_oracle_bloat_grows_poles_and_swaps_whole_objects():
    lab = _scene()
    pole = TRAIN_ID["pole"]
    grown = oracle.bloat_thin(lab, 2)
    assert (grown == pole).sum() > (lab == pole).sum()
    assert ((lab == pole) <= (grown == pole)).all()
    swapped = oracle_swaps.swap_objects(lab, 1.0, np.random.default_rng(0))
    car = lab == TRAIN_ID["car"]
    assert (swapped[car] == TRAIN_ID["truck"]).all()        # the whole car became a truck
    assert oracle.edge_noise(lab, 0.0, np.random.default_rng(0)) is lab


def test_split_by_location_fractions_padding_and_determinism():
    fr = {"train": 0.7, "val": 0.15, "test": 0.15}
    rng = np.random.default_rng(0)
    xy = rng.uniform(-2000, 2000, (3000, 2))
    got = splits.assign_splits(xy, 0, 200.0, fr, 10.0)
    assert got == splits.assign_splits(xy, 0, 200.0, fr, 10.0)            # deterministic
    perm = rng.permutation(len(xy))                                          # order-free
    assert [got[i] for i in perm] == splits.assign_splits(xy[perm], 0, 200.0, fr, 10.0)
    # every square has one split; interior samples take it, border samples may be "none"
    own = {}
    for (x, y), s in zip(xy, got):
        sq = splits.square_of(x, y, 200.0)
        fx, fy = x / 200 - np.floor(x / 200), y / 200 - np.floor(y / 200)
        if min(fx, 1 - fx, fy, 1 - fy) * 200 > 10.0:
            assert s != "none"
        if s != "none":
            assert own.setdefault(sq, s) == s
    # fractions met to within the largest square's share (samples counted before padding)
    nopad = splits.assign_splits(xy, 0, 200.0, fr, 0.0)
    biggest = max(np.unique([splits.square_of(x, y, 200.0) for x, y in xy], axis=0, return_counts=True)[1])
    for k, f in fr.items():
        assert abs(nopad.count(k) - f * len(xy)) <= biggest
    # a sample 1 m from the border with a square of another split is dropped
    xs = np.array([[x, 100.0] for x in np.arange(0.0, 2000.0, 5.0)])
    line = splits.assign_splits(xs, 0, 200.0, fr, 10.0)
    line_np = splits.assign_splits(xs, 0, 200.0, fr, 0.0)
    for i in range(1, len(xs)):
        if xs[i, 0] % 200 == 0 and line_np[i] != line_np[i - 1]:
            assert line[i] == "none" and line[i - 1] == "none"


def test_short_drive_fills_every_split():
    """A few squares (a short drive) still give train, val and test: the assignment is joint,
    not an independent draw per square (which often leaves a split empty)."""
    fr = {"train": 0.7, "val": 0.15, "test": 0.15}
    for seed in range(20):
        path = np.stack([np.linspace(0, 400, 160), np.full(160, 30.0)], axis=1)   # 400 m, 8 squares
        got = splits.assign_splits(path, seed, 50.0, fr, 10.0, 25.0)
        assert {"train", "val", "test"} <= set(got), (seed, sorted(set(got)))
        assert got.count("train") > got.count("val")


def _az():
    return (np.arange(400) * 14 + 13) / 5600 * 2 * np.pi


def test_accumulate_points_bins_known_cells_and_applies_azimuth_poses():
    from pipeline.stages.label_grid import accumulate_points
    az = _az()
    rng = np.random.default_rng(0)
    a_true = rng.integers(0, 400, 300)
    r_true = rng.integers(50, 3700, 300)
    rad = (r_true + 0.5) * 0.0432
    pts = np.stack([rad * np.cos(az[a_true]), rad * np.sin(az[a_true]), np.full(300, -0.5)], 1).astype(np.float32)
    cls = rng.integers(1, 7, 300).astype(np.uint8)
    I4 = np.eye(4)
    label, count = accumulate_points([(pts.T, cls)], az, I4, None, (-1.0, 2.5), np.random.default_rng(0),
                                     "vote", "ignore")
    # cells hit by exactly one point carry its class; everything else is ignore
    cell = a_true * 3768 + r_true
    uniq, n = np.unique(cell, return_counts=True)
    single = np.isin(cell, uniq[n == 1])
    assert np.array_equal(label.ravel()[cell[single]], cls[single])
    assert count.sum() == 300 and (label.ravel()[np.setdiff1d(np.arange(label.size), cell)] == 255).all()
    # a point 3 m below the radar plane is outside the band [-1, 2.5] m
    low = pts.copy()
    low[:, 2] = 3.0
    _, c2 = accumulate_points([(low.T, cls)], az, I4, None, (-1.0, 2.5), np.random.default_rng(0), "vote", "ignore")
    assert c2.sum() == 0
    # per-azimuth correction: every azimuth's pose shifts x by +2 m -> points land 2 m further
    C = np.tile(np.eye(4), (400, 1, 1))
    C[:, 0, 3] = 2.0
    ahead = np.array([[10.0, 0.01, 0.0]], np.float32)
    _, c3 = accumulate_points([(ahead.T, np.array([2], np.uint8))], az, I4, C, (-1.0, 2.5),
                              np.random.default_rng(0), "vote", "ignore")
    a3, r3 = np.nonzero(c3)
    assert r3[0] == int(12.0 / 0.0432)


def test_fuse_label_points_reads_the_pixel_and_hides_the_occluded():
    from pipeline.robotcar import CameraModel
    from pipeline.stages.fuse import Params, firing_fraction, label_points
    G = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], float)
    model = CameraModel("mono_left", 50.0, 50.0, 50.0, 40.0, G, 100, 80)
    label_map = np.zeros((80, 100), np.uint8)
    label_map[:, 50:] = 13                           # right half "car"
    rng = np.random.default_rng(0)
    # a wall 10 m ahead (camera frame: x forward), and points 20 m ahead behind it
    yz = rng.uniform(-3, 3, (2000, 2))
    wall = np.column_stack([np.full(2000, 10.0), yz])
    far = np.column_stack([np.full(2000, 20.0), yz * 2])
    pts = np.vstack([wall, far])
    off = dict(boundary_px=0, depth_doubt_px=0, depth_doubt_rel=0.0)      # the pixel as it is: no doubt
    lab = label_points(pts, label_map, model, np.eye(4), Params(zbuffer=True, **off))
    # u = fx*y/x + cx = 5y + 50; pixel column floor(u + 0.5) >= 50  <=>  y >= -0.1
    assert np.array_equal(lab[:2000] == 13, wall[:, 1] >= -0.1)
    assert (lab[2000:] == 255).mean() > 0.95                            # hidden behind the wall
    lab_nz = label_points(pts, label_map, model, np.eye(4), Params(zbuffer=False, **off))
    assert (lab_nz[2000:] != 255).mean() > 0.95                         # the SDK labels them anyway
    # behind the camera: never labelled
    assert (label_points(-pts, label_map, model, np.eye(4), Params(**off)) == 255).all()
    # firing order: azimuth swept since the first point, as a fraction of a revolution
    az = np.linspace(0.3, 0.3 + 2 * np.pi * 0.999, 50)
    p = np.stack([np.sin(az), -np.cos(az), np.zeros(50)], 1)
    assert np.allclose(firing_fraction(p), (az - 0.3) / (2 * np.pi))


def test_firing_time_blend_matches_per_point_poses():
    from pipeline.geometry import PoseChain, se3_from_xyzrpy
    from pipeline.stages.fuse import point_world_poses, points_to_world
    from pipeline.geometry.se3 import transform_points
    ts = np.arange(0, 1_000_001, 20_000, dtype=np.int64)
    v = np.zeros((ts.size, 6))
    v[:, 0] = ts / 1e6 * 12.0                       # 12 m/s
    v[:, 5] = ts / 1e6 * 0.6                        # turning at 0.6 rad/s
    chain = PoseChain(ts, se3_from_xyzrpy(v))
    rng = np.random.default_rng(0)
    az = np.sort(rng.uniform(0, 2 * np.pi * 0.999, 3000))
    r = rng.uniform(2, 90, 3000)
    pts = np.stack([np.sin(az) * r, -np.cos(az) * r, rng.uniform(-2, 1, 3000)], 1).astype(np.float32)
    T_vl = se3_from_xyzrpy(np.array([0.5, 0.3, -1.0, 0, 0, 3.1]))
    exact = transform_points(point_world_poses(chain, T_vl, pts, 500_000, 49_800, "firing")[0], pts)
    blend = points_to_world(chain, T_vl, pts, 500_000, 49_800, "firing")
    assert np.abs(blend - exact).max() < 0.001                  # 1 mm at up to 90 m, 0.6 rad/s
    scan = points_to_world(chain, T_vl, pts, 500_000, 49_800, "scan")
    assert np.abs(scan - exact).max() > 0.2                     # the scan time alone is off


def _random_azimuth_poses(rng, n=400, tilt=0.08, shift_m=3.0):
    """Per-azimuth radar poses (A, 4, 4) of a pitched, moving, turning radar (world -> radar)."""
    from pipeline.geometry.se3 import se3_from_xyzrpy
    s = np.linspace(-0.5, 0.5, n)
    rows = np.column_stack([s * shift_m, s * shift_m * 0.3, s * 0.2, np.full(n, rng.uniform(-tilt, tilt)),
                            np.full(n, rng.uniform(-tilt, tilt)) + s * 0.01, s * rng.uniform(-0.1, 0.1)])
    return np.stack([se3_from_xyzrpy(r) for r in rows])


def test_accumulate_height_prefilter_drops_only_points_the_exact_band_drops(monkeypatch):
    """The mid-frame height pre-filter (widened by band_slack) must give exactly the grid that
    binning every point gives: compare with the slack made huge, on random pitched motion."""
    import pipeline.stages.label_grid as grid
    az = _az()
    for seed in range(4):
        rng = np.random.default_rng(seed)
        n = 60000
        xyz = np.stack([rng.uniform(-170, 170, n), rng.uniform(-170, 170, n), rng.uniform(-12, 12, n)])
        xyz = xyz.astype(np.float32)
        cls = rng.integers(0, 7, n).astype(np.uint8)
        C = _random_azimuth_poses(rng)
        T_mid = C[200]                                   # the scan's mid-time pose
        args = ([(xyz[:, :n // 2], cls[:n // 2]), (xyz[:, n // 2:], cls[n // 2:])], az, T_mid, C, (-1.0, 2.5))
        got = grid.accumulate_points(*args, np.random.default_rng(0), "vote", "ignore")
        with monkeypatch.context() as m:
            m.setattr(grid, "band_slack", lambda *a: 1e9)
            want = grid.accumulate_points(*args, np.random.default_rng(0), "vote", "ignore")
        assert got[1].sum() > 1000, "the test must bin something"
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), seed


def test_band_slack_bounds_the_height_change_of_binned_points():
    from pipeline.geometry.se3 import se3_inverse
    from pipeline.stages.label_grid import mid_to_azimuth
    from pipeline.stages.point_gates import band_slack
    rng = np.random.default_rng(7)
    for _ in range(5):
        C = _random_azimuth_poses(rng, shift_m=rng.uniform(0, 6))
        T_mid = C[200]
        K = C @ se3_inverse(T_mid)
        assert np.allclose(mid_to_azimuth(T_mid, C), K)
        slack = band_slack(K, (-1.0, 2.5))
        # points that end inside the reach and the band, in each azimuth's frame ...
        a = rng.integers(0, 400, 20000)
        r, th = rng.uniform(0, 3768 * 0.0438, a.size), rng.uniform(-np.pi, np.pi, a.size)
        p_a = np.column_stack([r * np.cos(th), r * np.sin(th), rng.uniform(-2.5, 1.0, a.size), np.ones(a.size)])
        q = np.einsum("nij,nj->ni", np.linalg.inv(K[a]), p_a)        # ... and where they were at mid time
        assert np.max(np.abs(q[:, 2] - p_a[:, 2])) <= slack
        assert slack < 1.0                      # small enough to filter: the band is 3.5 m


def test_height_sorted_point_groups_bin_exactly_like_plain_points(monkeypatch):
    """A PointGroup is cut to a height slice before the exact band test: on random scans seen
    from random other (tilted, moved, turned) radar frames, the grid must equal the one from
    the same points given plainly."""
    from pipeline.geometry.se3 import se3_from_xyzrpy
    from pipeline.stages.label_grid import accumulate_points
    from pipeline.stages.point_groups import PointGroup
    az = _az()
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        C = _random_azimuth_poses(rng)                   # the target scan: pitched, moving
        groups, plain = [], []
        for _ in range(5):                                # five LiDAR scans along a drive:
            W = se3_from_xyzrpy(np.r_[rng.uniform(-60, 60, 2), 0, 0, 0, rng.uniform(-0.3, 0.3)])
            T_scan = C[200] @ W                           # the radar moved and turned on the ground
            p = np.column_stack([rng.uniform(-120, 120, (8000, 2)), rng.uniform(-6, 6, 8000)])
            cls = rng.integers(0, 7, 8000).astype(np.uint8)
            groups.append(PointGroup.of_points(p, cls, T_scan))
            plain.append((p.T.astype(np.float32), cls))
        args = (az, C[200], C, (-1.0, 2.5), np.random.default_rng(0), "vote", "ignore")
        got, want = accumulate_points(groups, *args), accumulate_points(plain, *args)
        assert want[1].sum() > 1000
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), seed
        cut = sum(g.near_band(C[200], -1.0, 2.5).stop - g.near_band(C[200], -1.0, 2.5).start for g in groups)
        assert cut < sum(len(g.cls) for g in groups)          # the slice does cut something


def test_polar_labels_round_trip_sparse_and_reject_bad_files(tmp_path):
    from pipeline.errors import FormatError
    from pipeline.stages._io import write_npz
    from pipeline.stages.polar_labels import read_polar_labels, write_polar_labels
    rng = np.random.default_rng(5)
    for fill in (0, 255):
        label = np.full((400, 3768), fill, np.uint8)
        count = np.zeros((400, 3768), np.uint16)
        hit = rng.choice(label.size, 40000, replace=False)
        label.ravel()[hit] = rng.integers(0, 7, hit.size)
        count.ravel()[hit] = rng.integers(1, 65535, hit.size)
        write_polar_labels(tmp_path / "a.npz", label, count)
        got_l, got_c = read_polar_labels(tmp_path / "a.npz")
        assert np.array_equal(got_l, label) and np.array_equal(got_c, count)
        assert (tmp_path / "a.npz").stat().st_size < label.nbytes / 4
    write_npz(tmp_path / "bad.npz", shape=np.array([400, 3768]), fill=np.uint8(0),
              cells=np.array([400 * 3768], np.int32), cell_label=np.zeros(1, np.uint8),
              cell_count=np.ones(1, np.uint16))
    with pytest.raises(FormatError, match="bad.npz.*outside"):
        read_polar_labels(tmp_path / "bad.npz")
    write_npz(tmp_path / "old.npz", label=label, count=count)
    with pytest.raises(FormatError, match="old.npz.*missing"):
        read_polar_labels(tmp_path / "old.npz")
