"""The simulator's visible radar truth (sim/radar_visible): Empty up to the first surface the
beam meets, that object's class for VISIBLE_DEPTH_M, hidden (255) beyond; objects out of the
elevation beam neither label nor block. First on hand-made intervals (the pure rule), then on
hand-made worlds through simulate_scan, then on the small simulated drive."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from pipeline.classes import BIKE, CONSTRUCTION, EMPTY, IGNORE, PEDESTRIAN, VEGETATION, VEHICLE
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
    ts, enc, power, truth, vis = radar.simulate_scan(b.build(0), _standing_route(), T_vr, 0, rng_for(0, "v"))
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
    _, _, _, truth, vis = radar.simulate_scan(b.build(0), _standing_route(), calib.T_vehicle_sensor("radar"),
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
