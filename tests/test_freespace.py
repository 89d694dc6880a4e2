"""Observed free space (pipeline/stages/freespace/) and the numba kernels of accumulate, on
small synthetic scenes and random arrays (no simulator needed).

Frames as in the radar: x forward, y right, z down, height = -z; the LiDAR origin sits 0.5 m
off the radar and 0.28 m below its plane, as on the RobotCar rig."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.classes import CONSTRUCTION, EMPTY, IGNORE, VEHICLE
from pipeline.geometry.polar import N_BINS, RADAR_RESOLUTION_M, azimuth_index
from pipeline.geometry.se3 import se3_from_xyzrpy
from tests.synthetic_scans import random_scene
from pipeline.stages import accumulate as acc
from pipeline.stages import label_grid, point_groups, polar_labels, radar_header
from pipeline.stages import binning
from pipeline.stages import freespace as fs
from pipeline.stages.freespace import bins, kernels, reference

BAND = (-1.0, 2.5)
MARGIN = 0.2
R0 = 2.0
ORIGIN = np.array([0.1, -0.46, 0.28])          # LiDAR origin in the radar frame


def _az() -> np.ndarray:
    return (np.arange(400) * 14 + 13) / 5600 * 2 * np.pi


def _cell(x: float, y: float) -> tuple[int, int]:
    """The (azimuth, range bin) of a point in the radar frame."""
    a = bins.azimuth_bins_reference(np.array([x]), np.array([y]), _az())[0]
    return int(a), int(np.floor(np.hypot(x, y) / RADAR_RESOLUTION_M))


def _scan(points: np.ndarray, unlabelled: np.ndarray | None = None, origin=ORIGIN) -> fs.RayScan:
    """A RayScan of returns (n, 3) seen from one fixed origin, every ray kept."""
    n = len(points)
    unl = np.zeros(n, bool) if unlabelled is None else unlabelled
    return fs.ray_scan(np.asarray(points, np.float32).T, np.zeros(n, np.float32), unl,
                       np.tile(np.asarray(origin, float), (3, 1)), np.eye(4), BAND, MARGIN, None)


def _labels(evidence: list[tuple[np.ndarray, np.ndarray]], scans: list[fs.RayScan],
            kernel: bool | None = None) -> np.ndarray:
    """accumulate's free-space grid from labelled points (pairs of (n, 3) points, classes) and
    ray scans, all in the radar frame of a still radar."""
    parts = [(np.asarray(p, np.float32).T, np.asarray(c, np.uint8)) for p, c in evidence]
    label, count = label_grid.accumulate_points(parts, _az(), np.eye(4), None, BAND,
                                                np.random.default_rng(0), "vote", "ignore", kernel=kernel)
    return label_grid.free_space_labels(label, count, scans, _az(), np.eye(4), None, BAND, BAND, MARGIN, R0)


def _wall(x: float, ys: np.ndarray, z: float = 0.0) -> np.ndarray:
    return np.column_stack([np.full(ys.size, x), ys, np.full(ys.size, z)])


def _seen_through(points: np.ndarray, x_block: float, gap: tuple[float, float], origin=ORIGIN) -> np.ndarray:
    """The points whose ray from the origin crosses x = x_block inside the gap (y range)."""
    t = (x_block - origin[0]) / (points[:, 0] - origin[0])
    y = origin[1] + t * (points[:, 1] - origin[1])
    return points[(y > gap[0]) & (y < gap[1])]


def test_wall_seen_through_a_gap():
    """Rays carve free space in front of a wall and through its gap; behind the wall nothing
    was observed (ignore), the walls keep their class."""
    ys = np.arange(-8.0, 8.0, 0.02)
    near = _wall(20.0, ys[np.abs(ys) > 1.0])
    far = _seen_through(_wall(40.0, np.arange(-20.0, 20.0, 0.02)), 20.0, (-1.0, 1.0))
    pts = np.vstack([near, far])
    cls = np.full(len(pts), CONSTRUCTION)
    for kernel in (True, False):
        grid = _labels([(pts, cls)], [_scan(pts)], kernel=kernel)
        assert grid[_cell(10.0, -4.0)] == EMPTY              # in front of the wall
        assert grid[_cell(30.0, 0.0)] == EMPTY               # through the gap
        assert grid[_cell(30.0, -5.0)] == IGNORE             # behind the wall
        assert grid[_cell(45.0, 0.0)] == IGNORE              # behind the far wall
        assert grid[_cell(20.0, -4.0)] == CONSTRUCTION
        assert grid[_cell(40.0, 0.0)] == CONSTRUCTION
        assert grid[_cell(1.0, 0.0)] == IGNORE               # inside the near disc (r < R0)


def test_a_car_that_drives_away_stays_a_car_inside_the_moving_window():
    """The car drives along y at x = 15: at -0.8 s, 0 s, +0.8 s it is at y = -6, 0, +6. Only
    the scan within moving_window_s (0 s) gives it as a label; rays of all three scans (the
    free window) carve. Where it is now stays a Vehicle although the earlier and later rays
    crossed that place; where it was and will be is free."""
    times = np.array([-800_000, 0, 800_000])
    take_moving, take_rays = acc.window_masks(times, 0, 0.5, 1.0)
    assert take_moving.tolist() == [False, True, False] and take_rays.all()
    wall = _wall(30.0, np.arange(-15.0, 15.0, 0.02))
    evidence, scans = [(wall, np.full(len(wall), CONSTRUCTION))], []
    for y_car, moving in zip((-6.0, 0.0, 6.0), take_moving):
        car = np.vstack([_wall(15.0, y_car + np.arange(-1.0, 1.0, 0.02), z) for z in (0.0, 0.5)])
        pts = np.vstack([car, _seen_through(wall, 15.0, (-20.0, 20.0))])
        visible = np.ones(len(pts), bool)            # the wall behind the car is hidden
        t = (15.0 - ORIGIN[0]) / (pts[len(car):, 0] - ORIGIN[0])
        y15 = ORIGIN[1] + t * (pts[len(car):, 1] - ORIGIN[1])
        visible[len(car):] = np.abs(y15 - y_car) > 1.0
        scans.append(_scan(pts[visible]))
        if moving:
            evidence.append((car, np.full(len(car), VEHICLE)))
    grid = _labels(evidence, scans)
    assert grid[_cell(15.0, 0.0)] == VEHICLE                 # the car now: not erased
    assert _labels(evidence[:1], scans)[_cell(15.0, 0.0)] == EMPTY      # ...though rays crossed it
    assert grid[_cell(15.0, -6.0)] == EMPTY                  # where it was
    assert grid[_cell(15.0, 6.0)] == EMPTY                   # where it will be
    assert grid[_cell(22.0, 0.0)] == EMPTY                   # hidden now, seen free before/after
    assert grid[_cell(30.0, 0.0)] == CONSTRUCTION
    # with the moving classes from the whole window the car smears over all three places
    smear = evidence + [(np.vstack([_wall(15.0, y + np.arange(-1.0, 1.0, 0.02)) for y in (-6.0, 6.0)]),
                         np.full(200, VEHICLE))]
    grid = _labels(smear, scans)
    assert grid[_cell(15.0, -6.0)] == VEHICLE and grid[_cell(15.0, 6.0)] == VEHICLE


def test_rays_to_the_ground_carve_only_their_in_band_part():
    """A ray from 0.28 m below the radar plane to the ground 1.95 m below it at 20 m leaves
    the band (1 m below) after 43 % of its length: free up to ~8.5 m, unobserved beyond, and the
    ground point (road, below the band) is no label."""
    ys = np.arange(-3.0, 3.0, 0.01)
    ground = np.column_stack([np.full(ys.size, 20.0), ys, np.full(ys.size, 1.95)])
    grid = _labels([(ground, np.full(ys.size, EMPTY))], [_scan(ground)])      # road: class Empty
    assert grid[_cell(5.0, 0.0)] == EMPTY
    assert grid[_cell(8.0, 0.0)] == EMPTY
    assert grid[_cell(9.5, 0.0)] == IGNORE
    assert grid[_cell(20.0, 0.0)] == IGNORE
    # the same ray ending on a wall inside the band carves all the way (short of the return)
    wall = ground.copy()
    wall[:, 2] = 0.0
    diff, _ = fs.carve([_scan(wall)], np.eye(4), None, _az(), BAND, BAND, MARGIN, R0)
    free = (np.cumsum(diff[:-1], axis=0) > 0).T
    a, r = _cell(20.0, 0.0)
    assert free[a, r - int(0.3 / RADAR_RESOLUTION_M)] and not free[a, r]    # margin: not its own cell


def test_an_unlabelled_return_blocks_its_cell():
    """An unlabelled return at 10 m inside the band: another scan's ray that passes through
    its cell does not make it Empty (something is there); the cells around are free."""
    thing = np.array([[10.0, 0.0, 0.0]])
    wall = _wall(20.0, np.arange(-0.3, 0.3, 0.02))
    scans = [_scan(thing, unlabelled=np.array([True])), _scan(wall, origin=ORIGIN + [0.0, 0.3, 0.0])]
    for kernel in (True, False):
        grid = _labels([(wall, np.full(len(wall), CONSTRUCTION))], scans, kernel=kernel)
        a, r = _cell(10.0, 0.0)
        assert grid[a, r] == IGNORE
        assert grid[a, r - 20] == EMPTY and grid[a, r + 20] == EMPTY
    # without the unlabelled return the cell is carved like its neighbours
    grid = _labels([(wall, np.full(len(wall), CONSTRUCTION))], scans[1:])
    assert grid[_cell(10.0, 0.0)] == EMPTY


# ------------------------------------------------------------------ kernels == reference
def _random_rays(rng: np.random.Generator, n: int, spread_m: float = 30.0) -> fs.RayScan:
    """Rays from an origin up to ``spread_m`` off the radar to returns anywhere in reach, a
    third of them unlabelled; firing fractions spread over the revolution, a moving origin."""
    end = np.stack([rng.uniform(-120, 120, n), rng.uniform(-120, 120, n), rng.uniform(-4, 3, n)])
    o = np.r_[rng.uniform(-spread_m, spread_m, 2), 0.28]
    knots = o + np.array([[-0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 0.05, -0.01]])
    return fs.ray_scan(end.astype(np.float32), rng.uniform(0, 1, n).astype(np.float32),
                       rng.random(n) < 0.3, knots, np.eye(4), BAND, MARGIN, None)


def _random_motion(rng: np.random.Generator):
    """A target frame (4x4) and per-azimuth poses K (A, 4, 4) of a pitched, moving, turning radar."""
    M = se3_from_xyzrpy(np.r_[rng.uniform(-2, 2, 3), rng.uniform(-0.05, 0.05, 2), rng.uniform(-3, 3)])
    s = np.linspace(-0.5, 0.5, 400)
    K = np.stack([se3_from_xyzrpy(np.r_[v * 2.5, v * 0.5, v * 0.1, 0.01, -0.02, v * 0.05]) for v in s])
    return M, K


@pytest.mark.parametrize("seed", range(4))
def test_carve_kernel_equals_the_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    scans = [_random_rays(rng, 3000, spread) for spread in (0.5, 5.0, 40.0)]
    M, K = _random_motion(rng)
    for Kx in (K, None):
        for r0, carve_band, cells in ((0.0, BAND, 10000), (R0, (-1.0, 0.0), 10000),
                                      (R0, (-3.0, 1.0, 0.02), 1000)):      # sloped: fewer rays carve
            got = fs.carve(scans, M, Kx, _az(), BAND, carve_band, MARGIN, r0, kernel=True)
            want = fs.carve(scans, M, Kx, _az(), BAND, carve_band, MARGIN, r0, kernel=False)
            assert got[1].sum() > 100 and (np.cumsum(got[0][:-1], axis=0) > 0).sum() > cells
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_azimuth_bins_match_the_nearest_azimuth_and_the_kernel():
    """The boundary test agrees with ``geometry.polar.azimuth_index`` (nearest azimuth) away from the
    boundaries; radial rays along the exact boundaries paint like the reference, one azimuth
    each."""
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-100, 100, (2, 50000))
    a = bins.azimuth_bins_reference(x, y, _az())
    near = azimuth_index(x, y, _az())
    assert (a == near).mean() > 0.999
    beta = _az() + 0.5 * (_az()[1] - _az()[0])
    p1 = np.column_stack([40 * np.cos(beta), 40 * np.sin(beta)])          # end on a boundary
    for kernel in (True, False):
        diff, _ = fs.new_grids(400)
        if kernel:
            for (px, py) in p1:
                kernels._paint(0.0, 0.0, px, py, _az()[0], 1 / (_az()[1] - _az()[0]),
                               *bins.boundaries(_az()), bins.INV_RES, diff)
        else:
            reference.paint_segments_reference(np.zeros(400), np.zeros(400), p1[:, 0], p1[:, 1], _az(), diff)
        if kernel:
            got = diff.copy()
        else:
            assert np.array_equal(got, diff)
    # a radial ray along a boundary lies in one of its two bins (whichever side rounding puts
    # it on), never in both: each painted azimuth is free from 0 to 40 m, the others not at all
    free = (np.cumsum(got[:-1], axis=0) > 0).T
    rows = free.any(axis=1)
    assert free[rows, :int(40 / RADAR_RESOLUTION_M) + 1].all() and rows.sum() > 200
    assert free.sum() == rows.sum() * (int(40 / RADAR_RESOLUTION_M) + 1)


def test_select_rays_kernel_equals_reference_and_only_drops_free_cells():
    """One ray per firing column: the kernel picks the reference's rays, and the free cells
    they carve are a subset of every ray's (dropping rays never adds Empty)."""
    rng = np.random.default_rng(11)
    n = 20000
    frac = (np.round(rng.uniform(0, 1, n) * 700) / 700).astype(np.float32)     # 700 columns
    az = frac.astype(np.float64) * 2 * np.pi
    r = rng.uniform(3, 60, n)
    end = np.stack([0.1 + r * np.cos(az), -0.46 + r * np.sin(az), rng.uniform(-2.5, 2.0, n)]).astype(np.float32)
    knots = np.tile(ORIGIN, (3, 1))
    M, _ = _random_motion(rng)
    got = fs.select_rays(end, frac, knots, np.eye(4), BAND, MARGIN, 2048, kernel=True)
    want = fs.select_rays(end, frac, knots, np.eye(4), BAND, MARGIN, 2048, kernel=False)
    assert np.array_equal(got, want) and 600 < got.size <= 700
    unl = np.zeros(n, bool)
    every = fs.ray_scan(end, frac, unl, knots, np.eye(4), BAND, MARGIN, None)
    one = fs.ray_scan(end, frac, unl, knots, np.eye(4), BAND, MARGIN, 2048)
    # carved in a frame near the scan's own (as the scans of the free window are), the column's
    # furthest ray covers nearly all the others carve
    near = se3_from_xyzrpy(np.array([0.3, 0.1, 0.0, 0.0, 0.002, 0.01]))
    for frame, kept in ((near, 0.95), (M, 0.3)):
        free = [(np.cumsum(fs.carve([s], frame, None, _az(), BAND, BAND, MARGIN, R0)[0][:-1], axis=0) > 0)
                for s in (every, one)]
        assert not (free[1] & ~free[0]).any() and free[1].sum() > kept * free[0].sum()


def test_compose_and_runs_kernels_equal_the_reference():
    rng = np.random.default_rng(5)
    label = rng.integers(0, 7, (400, N_BINS)).astype(np.uint8)
    count = (rng.random((400, N_BINS)) < 0.05).astype(np.uint16) * rng.integers(1, 9, (400, N_BINS)).astype(np.uint16)
    diff, blocked = fs.new_grids(400)
    np.add.at(diff, (rng.integers(0, 1800, 3000), rng.integers(0, 400, 3000)), 1)
    np.add.at(diff, (rng.integers(1800, N_BINS + 1, 3000), rng.integers(0, 400, 3000)), -1)
    blocked[rng.random(blocked.shape) < 0.01] = 1
    got = fs.compose(label, count, diff, blocked, kernel=True)
    assert np.array_equal(got, fs.compose(label, count, diff, blocked, kernel=False))
    assert {EMPTY, IGNORE} <= set(np.unique(got[count == 0]))
    for flat_c in (count.ravel(), np.zeros(count.size, np.uint16), np.ones(count.size, np.uint16)):
        fast = polar_labels.sparse_layout(got.ravel(), flat_c, kernel=True)
        ref = polar_labels.sparse_layout(got.ravel(), flat_c, kernel=False)
        assert all(np.array_equal(f, r) for f, r in zip(fast, ref))


@pytest.mark.parametrize("bins,azimuths", [(0, 0), (5, 0), (23, 1), (40, 3)])
def test_shadow_kernel_equals_the_reference(bins: int, azimuths: int):
    rng = np.random.default_rng(bins * 7 + azimuths)
    label = rng.integers(0, 8, (400, N_BINS)).astype(np.uint8)
    label[label == 7] = IGNORE
    count = (rng.random((400, N_BINS)) < 0.003).astype(np.uint16)
    diff, blocked = fs.new_grids(400)
    diff[rng.integers(0, 50, 400), np.arange(400)] = 1            # every azimuth carved almost to the end
    blocked[rng.random(blocked.shape) < 0.001] = 1
    got = fs.compose(label, count, diff, blocked, bins, azimuths, kernel=True)
    assert np.array_equal(got, fs.compose(label, count, diff, blocked, bins, azimuths, kernel=False))
    plain = fs.compose(label, count, diff, blocked, kernel=False)
    assert (got[plain != EMPTY] == plain[plain != EMPTY]).all()     # the shadow only turns Empty to ignore
    assert ((plain == EMPTY) & (got == IGNORE)).any() == (bins > 0)


def test_shadow_keeps_the_depth_behind_a_wall_out_of_empty():
    """Free cells just behind a labelled wall cell (the radar's echo of the wall's depth) stay
    ignore; beyond the shadow, and in front of the wall, the carved cells stay Empty."""
    label = np.full((400, N_BINS), IGNORE, np.uint8)
    count = np.zeros((400, N_BINS), np.uint16)
    a, wall = 100, 500
    label[a, wall], count[a, wall] = CONSTRUCTION, 3
    diff, blocked = fs.new_grids(400)
    diff[10, a - 3:a + 4] = 1                       # rays from elsewhere carved these azimuths
    out = fs.compose(label, count, diff, blocked, 23, 1)
    assert out[a, wall] == CONSTRUCTION
    assert (out[a, 10:wall] == EMPTY).all()                       # in front: free
    assert (out[a - 1:a + 2, wall + 1:wall + 24] == IGNORE).all()  # 1 m behind, and a neighbour azimuth
    assert (out[a, wall + 24:] == EMPTY).all() and (out[a - 2, wall + 1:] == EMPTY).all()


@pytest.mark.parametrize("rule", ["random", "vote"])
@pytest.mark.parametrize("unlabelled", ["empty", "ignore"])
def test_resolve_kernel_equals_the_numpy_reference(rule, unlabelled):
    rng = np.random.default_rng(2)
    cell = rng.integers(0, 200000, 300000)
    cls = rng.integers(0, 7, cell.size).astype(np.uint8)
    got = binning.resolve_cells_fast(cell, cls, 200010, rule, np.random.default_rng(9), unlabelled)
    want = binning.resolve_cells(cell, cls, 200010, rule, np.random.default_rng(9), unlabelled)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


@pytest.mark.parametrize("unlabelled", ["empty", "ignore"])
def test_unlabelled_empty_and_ignore_give_the_reference_grids(unlabelled):
    """The ablations keep today's behaviour exactly: accumulate_points with the kernels gives
    the numpy path's grids (the code before the kernels, unchanged) on random pitched motion,
    plain parts and height-sorted PointGroups, both resolve rules."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        n = 60000
        xyz, cls, C = random_scene(rng, n, 170, 6)
        plain = [(xyz[:, :n // 2].astype(np.float32), cls[:n // 2]), (xyz[:, n // 2:].astype(np.float32), cls[n // 2:])]
        groups = [point_groups.PointGroup.of_points(xyz[:, :n // 2].T, cls[:n // 2], C[100]),
                  point_groups.PointGroup.of_points(xyz[:, n // 2:].T, cls[n // 2:], C[300])]
        for parts in (plain, groups):
            for poses in (C, None):
                for rule in ("random", "vote"):
                    got, want = (label_grid.accumulate_points(parts, _az(), C[200], poses, BAND,
                                                              np.random.default_rng(1), rule, unlabelled,
                                                              kernel=kernel) for kernel in (True, False))
                    assert got[1].sum() > 1000
                    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_polar_labels_round_trip_with_free_space_runs_and_the_old_layout(tmp_path):
    from pipeline.stages._io import write_npz
    rng = np.random.default_rng(4)
    label = np.full((400, N_BINS), IGNORE, np.uint8)
    reach = rng.integers(0, N_BINS, 400)
    label[np.arange(N_BINS)[None, :] < reach[:, None]] = EMPTY        # free up to a reach
    count = np.zeros((400, N_BINS), np.uint16)
    hit = rng.choice(label.size, 30000, replace=False)
    label.ravel()[hit] = rng.integers(0, 7, hit.size)
    count.ravel()[hit] = rng.integers(1, 65535, hit.size)
    polar_labels.write_polar_labels(tmp_path / "a.npz", label, count)
    got_l, got_c = polar_labels.read_polar_labels(tmp_path / "a.npz")
    assert np.array_equal(got_l, label) and np.array_equal(got_c, count)
    assert (tmp_path / "a.npz").stat().st_size < 30000 * 7 + 800 * 5 + 2000
    flat = np.flatnonzero(count.ravel())
    write_npz(tmp_path / "old.npz", shape=np.array([400, N_BINS]), fill=np.uint8(EMPTY),
              cells=flat.astype(np.int32), cell_label=label.ravel()[flat], cell_count=count.ravel()[flat])
    old_l, old_c = polar_labels.read_polar_labels(tmp_path / "old.npz")
    assert np.array_equal(old_c, count) and (old_l[count == 0] == EMPTY).all()


def test_params_are_validated():
    from pipeline.errors import ConfigError
    for bad in ({"unlabelled": "free"}, {"free_window_s": -1.0}, {"free_band_m": (1.0, 0.0)},
                {"free_rays": "some"}, {"free_margin_m": -0.1}):
        with pytest.raises(ConfigError):
            acc._validate(acc.Params(**bad))
    acc._validate(acc.Params())
    assert acc.Params().unlabelled == "free_space"


@pytest.mark.parametrize("png_filter", ["NONE", "SUB", "UP", "AVG", "PAETH", None])
def test_radar_header_reader_matches_load_radar(tmp_path, png_filter):
    """accumulate reads only the azimuth rows' header bytes; with every PNG row filter (the
    header bytes of a row depend on the row above for UP, AVG, PAETH) it gives load_radar's
    timestamps and angles, and anything else falls back to load_radar."""
    import cv2

    from pipeline.errors import FormatError
    from pipeline.robotcar import RadarScan, load_radar
    from pipeline.robotcar.radar import encode_radar
    rng = np.random.default_rng(1)
    ts = 1_547_131_046_353_776 + np.cumsum(rng.integers(500, 900, 400))
    scan = RadarScan(timestamps=ts.astype(np.int64), encoder=(np.arange(400) * 14 + 13).astype(np.uint16),
                     valid=rng.random(400) < 0.9, power=rng.integers(0, 140, (400, N_BINS)).astype(np.uint8))
    opts = [] if png_filter is None else [cv2.IMWRITE_PNG_FILTER, getattr(cv2, f"IMWRITE_PNG_FILTER_{png_filter}")]
    ok, buf = cv2.imencode(".png", encode_radar(scan), opts)              # None: libpng's adaptive choice
    path = tmp_path / "radar.png"
    path.write_bytes(buf.tobytes())
    head, full = radar_header.read_radar_header(path), load_radar(path)
    assert np.array_equal(head.timestamps, full.timestamps) and np.array_equal(head.azimuths, full.azimuths)
    assert radar_header._png_row_heads(path, radar_header.RADAR_PNG_SHAPE, 11) is not None  # the fast path ran
    small = tmp_path / "small.png"                                              # not a radar PNG
    cv2.imwrite(str(small), np.zeros((10, 20), np.uint8))
    with pytest.raises(FormatError, match="small.png"):
        radar_header.read_radar_header(small)
    truncated = tmp_path / "cut.png"
    truncated.write_bytes(buf.tobytes()[:len(buf) // 2])
    with pytest.raises(FormatError, match="cut.png"):
        radar_header.read_radar_header(truncated)


def test_a_ray_carves_only_below_the_beam_with_a_slope():
    """With slope k a level ray 1 m below the radar carves out to where it is atan(k) below the
    beam (1 / k metres), not beyond: a ray there may fly over an object the radar sees."""
    o = (np.array([0.0]), np.array([0.0]), np.array([1.0]))          # z down: 1 m below
    e = (np.array([40.0]), np.array([0.0]), np.array([1.0]))
    keep, p0x, _, p1x, _ = fs.clip_to_band(o, e, -3.0, 0.0, 0.2, 0.0)
    assert keep[0] and p0x[0] == 0.0 and abs(p1x[0] - 39.8) < 1e-9      # no slope: to the margin
    keep, p0x, _, p1x, _ = fs.clip_to_band(o, e, -3.0, 0.0, 0.2, 0.1)
    assert keep[0] and p0x[0] == 0.0 and abs(p1x[0] - 10.0) < 1e-9      # -1 + 0.1 r <= 0
    t = kernels._in_band(0.0, 0.0, -1.0, 40.0, 0.0, -1.0, -3.0, 0.0, 0.1)
    assert abs(t[0]) < 1e-12 and abs(t[1] - 0.25) < 1e-12             # the kernel twin agrees
    keep, *_ = fs.clip_to_band(o, e, -0.5, 0.0, 0.2, 0.1)
    assert not keep[0]                                                 # below the band: nothing
