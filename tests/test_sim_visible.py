"""The simulator's visible radar truth (sim/radar_visible): Empty up to the first surface the
beam meets, that object's class for VISIBLE_DEPTH_M, hidden (255) beyond; objects out of the
elevation beam neither label nor block. First on hand-made intervals (the pure rule), then on
hand-made worlds through simulate_scan, then on the small simulated drive."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from pipeline.classes import BIKE, CONSTRUCTION, EMPTY, IGNORE, PEDESTRIAN, POLE, VEGETATION, VEHICLE
from pipeline.robotcar import read_timestamps
from pipeline.seeding import rng_for
from pipeline.geometry.polar import N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M
from pipeline.sim import calib, radar
from pipeline.sim.route import Route
from pipeline.sim.world import _Builder, _rect

CENTRES = (np.arange(N_BINS) + 0.5) * RADAR_RESOLUTION_M


def _standing_route() -> Route:
    """The ego car standing at the origin, facing +x (t in µs from 0)."""
    s = np.linspace(0.0, 1000.0, 20001)
    return Route(t0_us=0, s_path=s, xy_path=np.stack([s, np.zeros_like(s)], 1), yaw_path=np.zeros(len(s)),
                 t_table=np.array([0.0, 1e6]), s_table=np.array([0.0, 0.0]), duration_s=100.0)


def _vis(*objs: tuple[int, int, float, float]) -> np.ndarray:
    """visible_truth on hand-made intervals (azimuth, class, s_in, elevation gain)."""
    a = np.array([o[0] for o in objs], np.int64)
    c = np.array([o[1] for o in objs], np.uint8)
    s = np.array([o[2] for o in objs], float)
    g = np.array([o[3] for o in objs], float)
    return radar.visible_truth(a, c, s, g)


def _expected_row(s_in: float, cls: int) -> np.ndarray:
    """Empty before s_in, cls on [s_in, s_in + depth], hidden beyond (by cell centre)."""
    return np.where(CENTRES < s_in, EMPTY, np.where(CENTRES <= s_in + radar.VISIBLE_DEPTH_M, cls, IGNORE))


def _rows(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row: index of the first non-Empty cell (N_BINS if none) and its value."""
    nz = v != EMPTY
    k = np.where(nz.any(axis=1), np.argmax(nz, axis=1), N_BINS)
    return k, v[np.arange(len(v)), np.minimum(k, N_BINS - 1)]


# ------------------------------------------------------------------ the rule on hand-made intervals
def test_one_wall_empty_before_class_for_one_metre_hidden_after():
    v = _vis((7, CONSTRUCTION, 20.0, 1.0))
    assert v.shape == (N_AZIMUTHS, N_BINS) and v.dtype == np.uint8
    np.testing.assert_array_equal(v[7], _expected_row(20.0, CONSTRUCTION))
    k = int(np.ceil(20.0 / RADAR_RESOLUTION_M - 0.5))
    assert v[7, k - 1] == EMPTY and v[7, k] == CONSTRUCTION
    assert (v[7] == CONSTRUCTION).sum() in (23, 24)              # 1.0 m / 0.0432 m
    assert (v[np.arange(N_AZIMUTHS) != 7] == EMPTY).all()        # the other rays see nothing


def test_object_out_of_the_beam_neither_labels_nor_blocks():
    g_low = radar.VISIBLE_MIN_GAIN * 0.9
    v = _vis((3, BIKE, 8.0, g_low), (3, VEHICLE, 20.0, 0.6))
    np.testing.assert_array_equal(v[3], _expected_row(20.0, VEHICLE))
    v = _vis((3, BIKE, 8.0, radar.VISIBLE_MIN_GAIN), (3, VEHICLE, 20.0, 0.6))   # at the threshold: seen
    np.testing.assert_array_equal(v[3], _expected_row(8.0, BIKE))


def test_only_the_first_seen_object_whatever_the_order_and_transmission():
    # a tree (transmissive) at 15 m in front of a car at 18 m, listed after it: the tree ends visibility
    v = _vis((0, VEHICLE, 18.0, 1.0), (0, VEGETATION, 15.0, 1.0), (5, CONSTRUCTION, 30.0, 1.0),
             (5, PEDESTRIAN, 12.0, 0.5))
    np.testing.assert_array_equal(v[0], _expected_row(15.0, VEGETATION))
    np.testing.assert_array_equal(v[5], _expected_row(12.0, PEDESTRIAN))
    assert not (v == VEHICLE).any() and not (v == CONSTRUCTION).any()


def test_classless_objects_and_empty_rays():
    assert (_vis() == EMPTY).all()                                  # no interval at all
    v = _vis((9, EMPTY, 5.0, 1.0), (9, IGNORE, 6.0, 1.0), (9, VEHICLE, 200.0, 1.0))  # beyond the last bin
    assert (v == EMPTY).all()
    v = _vis((9, VEHICLE, 162.5, 1.0))                              # the class band runs off the end
    assert v[9, -1] == VEHICLE and not (v == IGNORE).any()


def test_equal_entry_resolves_like_the_occupancy_truth():
    v = _vis((2, CONSTRUCTION, 10.0, 1.0), (2, BIKE, 10.0, 1.0))    # a bicycle against a wall
    np.testing.assert_array_equal(v[2], _expected_row(10.0, BIKE))


# ------------------------------------------------------------------ through simulate_scan
def test_low_object_does_not_block_a_wall_behind_it():
    """A bicycle (1.05 m) 8 m ahead is far below the beam (radar 1.85 m up, tilted up): the
    occupancy truth shows it, the visible truth looks past it to the wall at 20 m."""
    b = _Builder()
    b.add(_rect(np.array([8.2, 0.0]), np.array([1.0, 0.0]), 0.2, 0.85), 1.05, "bicycle")
    b.add(_rect(np.array([20.1, 0.0]), np.array([1.0, 0.0]), 0.1, 30.0), 5.0, "wall")
    T_vr = calib.T_vehicle_sensor("radar")
    ts, enc, power, truth, vis, _ = radar.simulate_scan(b.build(0), _standing_route(), T_vr, 0, rng_for(0, "v"))
    ox = T_vr[0, 3]
    k_bike = int((8.0 - ox) / RADAR_RESOLUTION_M)
    assert (truth[0, k_bike + 1:k_bike + 6] == BIKE).all()
    k, c = _rows(vis)
    assert c[0] == CONSTRUCTION and abs(k[0] - (20.0 - ox) / RADAR_RESOLUTION_M) < 2
    assert (vis[0, :k[0]] == EMPTY).all() and (vis[0, k[0] + 25:] == IGNORE).all()
    assert vis.shape == truth.shape == (N_AZIMUTHS, N_BINS) and vis.dtype == np.uint8


def test_vegetation_hides_the_building_behind_it():
    b = _Builder()
    b.add(_rect(np.array([0.0, 15.0]), np.array([1.0, 0.0]), 3.0, 1.0), 4, "vegetation", bottom=0.5)  # a hedge
    b.add(_rect(np.array([0.0, 40.0]), np.array([1.0, 0.0]), 10.0, 2.0), 12, "building")
    _, _, _, truth, vis, _ = radar.simulate_scan(b.build(0), _standing_route(), calib.T_vehicle_sensor("radar"),
                                              0, rng_for(0, "t"))
    k_bld = int((38.0 - 0.12) / RADAR_RESOLUTION_M)
    assert (truth[100, k_bld + 3:k_bld + 20] == CONSTRUCTION).all()
    k, c = _rows(vis)
    assert c[100] == VEGETATION and abs(k[100] - (14.0 - 0.12) / RADAR_RESOLUTION_M) < 2
    assert (vis[100, k_bld:] == IGNORE).all()
    assert (vis[300] == EMPTY).all()                                 # nothing on the left


# ------------------------------------------------------------------ the small drive
def test_small_drive_writes_visible_truth_that_agrees_with_occupancy(small_drive: Path):
    ts = read_timestamps(small_drive / "radar.timestamps")
    names = sorted(p.name for p in (small_drive / "sim" / "radar_visible").iterdir())
    assert names == sorted(f"{t}.png" for t in ts) == sorted(p.name for p in (small_drive / "sim" / "radar").iterdir())
    info = json.loads((small_drive / "sim" / "info.json").read_text())["radar_visible_truth"]
    assert info["visible_depth_m"] == radar.VISIBLE_DEPTH_M and info["min_elevation_gain"] == radar.VISIBLE_MIN_GAIN
    agree = seen = passed = empty = 0
    for t in ts:
        vis = cv2.imread(str(small_drive / "sim" / "radar_visible" / f"{t}.png"), cv2.IMREAD_UNCHANGED)
        truth = cv2.imread(str(small_drive / "sim" / "radar" / f"{t}.png"), cv2.IMREAD_UNCHANGED)
        assert vis.shape == (N_AZIMUTHS, N_BINS) and vis.dtype == np.uint8
        assert set(np.unique(vis)) <= {*range(7), IGNORE}
        k, c = _rows(vis)
        hit = k < N_BINS
        assert (c[hit] != IGNORE).all()                              # a class band before hidden cells
        # each row: Empty run, one class band of ~1 m (or cut by the last bin), then only 255
        for a in np.nonzero(hit)[0]:
            band = vis[a, k[a]:k[a] + 23]
            assert (band == c[a]).all() and set(np.unique(vis[a, k[a] + 25:])) <= {IGNORE}
        # the first visible cell of a ray lies in an occupied truth cell of the same class
        for a in np.nonzero(hit)[0]:
            agree += bool((truth[a, max(k[a] - 3, 0):k[a] + 4] == c[a]).any())
        seen += int(hit.sum())
        # out-of-beam objects (bicycles, low cars, tree trunks) are passed: occupied but visible-Empty
        passed += int(((vis == EMPTY) & (truth != EMPTY)).sum())
        empty += int((vis == EMPTY).sum())
    assert seen > 0.5 * len(ts) * N_AZIMUTHS                       # a town: most rays meet something
    assert agree > 0.95 * seen
    assert 0.002 * empty < passed < 0.08 * empty


# ------------------------------------------------------------------ the visible truth over the beam
S = len(radar.SUB_RAYS)


def _beam(*objs: tuple[int, int, int, float, float]) -> np.ndarray:
    """visible_beam_truth on hand-made intervals (azimuth, sub-ray, class, s_in, elevation gain)."""
    r = np.array([o[0] * S + o[1] for o in objs], np.int64)
    c = np.array([o[2] for o in objs], np.uint8)
    s = np.array([o[3] for o in objs], float)
    g = np.array([o[4] for o in objs], float)
    got = radar.visible_beam_truth(r, c, s, g)
    np.testing.assert_array_equal(got, radar.visible_beam_truth(r, c, s, g, kernel=False))
    return got


def _k(s: float) -> int:
    """The first cell whose centre lies at or beyond s."""
    return int(np.ceil(s / RADAR_RESOLUTION_M - 0.5))


def test_beam_surface_only_the_centre_ray_meets_is_empty_behind():
    """A pole only the beam centre meets: its class for 1 m, and where the centre ray is hidden
    the side sub-rays, which see nothing, make the cells Empty (no 255 on the row)."""
    v = _beam((7, S // 2, POLE, 20.0, 1.0))
    row = np.where((CENTRES >= 20.0) & (CENTRES <= 20.0 + radar.VISIBLE_DEPTH_M), POLE, EMPTY)
    np.testing.assert_array_equal(v[7], row)
    assert (v[np.arange(N_AZIMUTHS) != 7] == EMPTY).all()
    np.testing.assert_array_equal(_vis((7, POLE, 20.0, 1.0))[7], _expected_row(20.0, POLE))


def test_beam_precedence_weight_then_priority_then_empty_then_hidden():
    # sub-ray weights: centre 1 > 1, 3 (0.84) > 0, 4 (0.5)
    assert radar.SUB_WEIGHTS[S // 2] > radar.SUB_WEIGHTS[1] == radar.SUB_WEIGHTS[3] > radar.SUB_WEIGHTS[0]
    v = _beam((4, 0, VEHICLE, 10.0, 1.0), (4, 1, VEGETATION, 10.3, 1.0), (4, 2, CONSTRUCTION, 10.5, 1.0),
              (4, 3, VEGETATION, 10.3, 1.0), (4, 4, PEDESTRIAN, 10.0, 1.0))
    row = v[4]
    assert (row[:_k(10.0)] == EMPTY).all()                        # every sub-ray Empty
    assert (row[_k(10.0):_k(10.3)] == PEDESTRIAN).all()           # equal weights (0, 4): TRUTH_PRIORITY
    assert (row[_k(10.3):_k(10.5)] == VEGETATION).all()           # weight 0.84 beats 0.5 whatever the class
    assert (row[_k(10.5):_k(11.5 + 1e-9)] == CONSTRUCTION).all()  # the beam centre beats everything
    assert (row[_k(11.5) + 1:] == IGNORE).all()                   # all five hidden
    # equal weights, equal entry: the higher TRUTH_PRIORITY; Empty of one sub-ray beats 255 of the others
    v = _beam((5, 1, VEHICLE, 30.0, 1.0), (5, 3, PEDESTRIAN, 30.0, 1.0), (5, 0, BIKE, 5.0, 1.0),
              (5, 2, CONSTRUCTION, 5.0, 1.0), (5, 4, CONSTRUCTION, 6.0, 0.5 * radar.VISIBLE_MIN_GAIN))
    assert (v[5, _k(30.0):_k(31.0)] == PEDESTRIAN).all()
    assert (v[5, _k(6.0) + 1:_k(30.0)] == EMPTY).all()            # sub-ray 4 sees nothing: Empty to the end
    assert (v[5, _k(31.0) + 1:] == EMPTY).all()


def test_grazing_wall_beam_truth_labels_the_cells_in_front_of_the_centre_crossing():
    """A wall along the street 3 m to the side: at a small azimuth the beam's outer sub-ray meets it
    metres before the beam centre does, so those cells (Empty in the beam-centre truth) are
    Construction in the beam truth; where the centre truth is Construction the beam truth agrees."""
    b = _Builder()
    b.add(_rect(np.array([60.0, 3.0]), np.array([1.0, 0.0]), 55.0, 0.1), 5.0, "wall")
    T_vr = calib.T_vehicle_sensor("radar")
    _, _, _, truth, vis, beam = radar.simulate_scan(b.build(0), _standing_route(), T_vr, 0, rng_for(0, "g"))
    assert beam.shape == (N_AZIMUTHS, N_BINS) and beam.dtype == np.uint8
    obj = (vis >= 1) & (vis <= 6)
    np.testing.assert_array_equal(beam[obj], vis[obj])           # the centre sub-ray wins its own cells
    assert not (beam[vis == EMPTY] == IGNORE).any()               # the centre's Empty stays seen
    a = 5
    enc = radar.encoder_values()[a] / 5600.0 * 2 * np.pi
    k_c, c_c = _rows(vis)
    k_b, c_b = _rows(beam)
    assert c_c[a] == c_b[a] == CONSTRUCTION
    # the wall face at y = 2.9, the radar 0.12 m to the side: the outer sub-ray's crossing
    s_side = (2.9 - T_vr[1, 3]) / np.sin(enc + radar.SUB_RAYS[-1])
    s_centre = (2.9 - T_vr[1, 3]) / np.sin(enc)
    assert abs(k_b[a] - s_side / RADAR_RESOLUTION_M) < 3 and abs(k_c[a] - s_centre / RADAR_RESOLUTION_M) < 3
    front = np.arange(N_BINS) < k_c[a]
    grazing = front & (beam[a] == CONSTRUCTION)
    assert grazing.sum() >= 23 and (vis[a, grazing] == EMPTY).all()   # >= 1 m of wall the centre calls Empty
    assert (truth[a, grazing] == EMPTY).all()                     # and that the occupancy truth does not hold
    # over the scan: many more Construction cells than the beam-centre truth has
    assert (beam == CONSTRUCTION).sum() > 1.5 * (vis == CONSTRUCTION).sum()


def test_small_drive_writes_the_beam_truth_beside_the_visible_one(small_drive: Path):
    ts = read_timestamps(small_drive / "radar.timestamps")
    d = small_drive / "sim" / "radar_visible_beam"
    assert sorted(p.name for p in d.iterdir()) == sorted(f"{t}.png" for t in ts)
    info = json.loads((small_drive / "sim" / "info.json").read_text())["radar_visible_beam_truth"]
    assert info["file"].startswith("sim/radar_visible_beam/") and info["visible_depth_m"] == radar.VISIBLE_DEPTH_M
    more = 0
    for t in ts:
        vis = cv2.imread(str(small_drive / "sim" / "radar_visible" / f"{t}.png"), cv2.IMREAD_UNCHANGED)
        beam = cv2.imread(str(d / f"{t}.png"), cv2.IMREAD_UNCHANGED)
        assert beam.shape == vis.shape and beam.dtype == np.uint8 and set(np.unique(beam)) <= {*range(7), IGNORE}
        obj = (vis >= 1) & (vis <= 6)
        assert (beam[obj] == vis[obj]).all() and not (beam[vis == EMPTY] == IGNORE).any()
        more += int(((beam >= 1) & (beam <= 6) & (vis == EMPTY)).sum())
    assert more > 0


def test_visible_truths_kernel_equals_reference():
    """The run-combining kernel gives the sub-ray grids' beam-centre row and combination,
    on random intervals (several per ray, every class, gains either side of the threshold)."""
    S = len(radar.SUB_WEIGHTS)
    rng = np.random.default_rng(11)
    for n in (0, 1, 50, 4000):
        r = rng.integers(0, radar.N_AZIMUTHS * S, n)
        c = rng.integers(0, 8, n).astype(np.uint8)
        s = rng.uniform(-2.0, radar.MAX_RANGE_M + 3.0, n)
        g = rng.choice([0.0, 0.005, 0.01, 0.5, 1.0], n)
        got = radar.visible_truths(r, c, s, g, kernel=True)
        ref = radar.visible_truths(r, c, s, g, kernel=False)
        per_sub = radar.sub_ray_truths(r, c, s, g)
        np.testing.assert_array_equal(got[0], per_sub[:, S // 2])
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])
