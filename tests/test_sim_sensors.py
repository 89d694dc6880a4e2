"""Sensor models of pipeline.sim on hand-made worlds whose answers follow from geometry alone:
a box in front of a camera / LiDAR / radar lands where pinhole projection, range and the
polar grid say it must."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.classes import CONSTRUCTION, EMPTY, TRAIN_ID, VEHICLE
from pipeline.geometry import se3_from_xyzrpy
from pipeline.seeding import rng_for
from pipeline.sim import calib, lidar, radar
from pipeline.sim.camera import Pinhole, render
from pipeline.sim.raycast import cast
from pipeline.sim.route import CAMERA_HEIGHT_M, Route
from pipeline.sim.world import _Builder, _ngon, _rect


def _standing_route(heading: float = 0.0, speed: float = 0.0) -> Route:
    """Straight-line route along `heading` at constant `speed` from the origin (t in µs from 0)."""
    s = np.linspace(0.0, 1000.0, 20001)
    xy = np.stack([s * np.cos(heading), s * np.sin(heading)], 1)
    if speed == 0:
        t_table, s_table = np.array([0.0, 1e6]), np.array([0.0, 0.0])
    else:
        t_table, s_table = np.array([0.0, 1000.0 / speed]), np.array([0.0, 1000.0])
    return Route(t0_us=0, s_path=s, xy_path=xy, yaw_path=np.full(len(s), heading),
                 t_table=t_table, s_table=s_table, duration_s=100.0)


def _convex_hull(p: np.ndarray) -> np.ndarray:
    """Indices of the convex hull (counter-clockwise in image coordinates), monotone chain."""
    idx = sorted(range(len(p)), key=lambda i: (p[i, 0], p[i, 1]))
    cross = lambda o, a, b: (p[a, 0] - p[o, 0]) * (p[b, 1] - p[o, 1]) - (p[a, 1] - p[o, 1]) * (p[b, 0] - p[o, 0])  # noqa: E731
    lower, upper = [], []
    for i in idx:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], i) <= 0:
            lower.pop()
        lower.append(i)
    for i in reversed(idx):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], i) <= 0:
            upper.pop()
        upper.append(i)
    return np.array(lower[:-1] + upper[:-1])


def _signed_distance(hull: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Max over hull edges of the signed distance (negative inside)."""
    E = np.roll(hull, -1, axis=0) - hull
    N = np.stack([E[:, 1], -E[:, 0]], 1) / np.linalg.norm(E, axis=1, keepdims=True)
    return ((pts[:, None, :] - hull[None]) * N[None]).sum(-1).max(axis=1)


def test_camera_projects_a_box_where_the_pinhole_says():
    rng = np.random.default_rng(5)
    for _ in range(4):
        x, y, half, h = rng.uniform(6, 15), rng.uniform(-1.5, 1.5), rng.uniform(0.6, 1.5), rng.uniform(1.0, 2.5)
        b = _Builder()
        b.add(_rect(np.array([x + half, y]), np.array([1.0, 0.0]), half, half), h, "car")
        world = b.build(0)
        cam = Pinhole(500.0, 480.0, 319.3, 241.7, 640, 480)
        lab, rgb = render(world, se3_from_xyzrpy(np.array([0, 0, -CAMERA_HEIGHT_M, 0, 0, 0.0])), 0, cam)
        assert rgb.shape == (480, 640, 3)
        # silhouette = convex hull of the 8 projected corners (all in front of the camera)
        cx_, cy_ = np.meshgrid([x, x + 2 * half], [y - half, y + half])
        corners = np.array([[X, Y, Z] for X, Y in zip(cx_.ravel(), cy_.ravel()) for Z in (-h, 0.0)])
        corners[:, 2] += CAMERA_HEIGHT_M
        uv = np.stack([500 * corners[:, 1] / corners[:, 0] + 319.3, 480 * corners[:, 2] / corners[:, 0] + 241.7], 1)
        hull = uv[_convex_hull(uv)]
        vv, uu = np.mgrid[0:480, 0:640]
        sd = _signed_distance(hull, np.stack([uu.ravel(), vv.ravel()], 1)).reshape(480, 640)
        car = lab == TRAIN_ID["car"]
        assert car[sd < -1.0].all() and not car[sd > 1.0].any()
        assert car.sum() > 0.9 * (sd < 0).sum()
        assert lab[0, 0] == TRAIN_ID["sky"] and lab[-1, 0] == TRAIN_ID["road"]


def test_camera_z_buffer_near_object_hides_far_one():
    b = _Builder()
    b.add(_rect(np.array([30.0, 0.0]), np.array([1.0, 0.0]), 2, 6), 8, "building")   # far, tall
    b.add(_ngon(np.array([8.0, 0.0]), 0.5, 8), 1.8, "person")                      # near, in front
    world = b.build(0)
    cam = Pinhole(400.0, 400.0, 320.0, 240.0, 640, 480)
    lab, _ = render(world, se3_from_xyzrpy(np.array([0, 0, -CAMERA_HEIGHT_M, 0, 0, 0.0])), 0, cam)
    assert lab[240, 320] == TRAIN_ID["person"]
    assert lab[240 - 60, 320] == TRAIN_ID["building"]          # above the person's head
    assert lab[240, 320 + 60] == TRAIN_ID["building"]


def test_lidar_ranges_to_a_wall_and_the_ground():
    """A wall across the road 12 m ahead: points on it have x ~ 12 m in the world, the rest lie
    on the ground (z ~ 0) or are absent (sky); labels say which."""
    b = _Builder()
    b.add(_rect(np.array([12.15, 0.0]), np.array([1.0, 0.0]), 0.15, 30), 6, "wall")
    world = b.build(0)
    route = _standing_route()
    T_vs = calib.T_vehicle_sensor("velodyne_left")
    scan = lidar.simulate_scan(world, route, T_vs, 0, np.pi, rng_for(0, "t"))
    pts, inten, lab = lidar.points_from_raw(scan.ranges, scan.azimuth, scan.intensity, scan.label)
    T_ws = route.poses(np.array([0]))[0] @ T_vs
    pw = pts.astype(np.float64) @ T_ws[:3, :3].T + T_ws[:3, 3]
    wall = lab == TRAIN_ID["wall"]
    assert wall.sum() > 500 and (lab == TRAIN_ID["road"]).sum() > 500
    assert np.abs(pw[wall, 0] - 12.0).max() < 0.12            # 2 cm noise, 2 mm steps, ray approx
    assert np.abs(pw[wall, 0] - 12.0).mean() < 0.03
    assert (pw[wall, 2] > -6.05).all() and (pw[wall, 2] < 0.05).all()
    ground = np.isin(lab, [TRAIN_ID["road"], TRAIN_ID["sidewalk"], TRAIN_ID["terrain"]])
    assert np.abs(pw[ground, 2]).max() < 0.1
    assert (pw[ground & (np.abs(pw[:, 1]) < 25), 0] < 12.1).all()       # nothing seen through the wall (2 cm noise)
    assert len(scan.timestamps) == lidar.FIRINGS and np.all(np.diff(scan.timestamps) >= 45)


def test_lidar_sees_moving_object_where_it_is_at_each_firing():
    """A car driving across at 10 m/s: its points lie on its polygon at each firing's own time."""
    b = _Builder()
    b.add(_rect(np.array([15.0, -3.0]), np.array([0.0, 1.0]), 2.2, 0.9), 1.5, "car", vel=(0.0, 10.0))
    world = b.build(0)
    route = _standing_route()
    T_vs = calib.T_vehicle_sensor("velodyne_right")
    scan = lidar.simulate_scan(world, route, T_vs, 250_000, 0.0, rng_for(0, "m"))
    r = scan.ranges.astype(float) * 0.002
    hit = (scan.label == TRAIN_ID["car"]) & (r > 1)
    assert hit.sum() > 100
    lz, col = np.nonzero(hit)
    t = scan.timestamps[col]
    az = np.radians(scan.azimuth[col] / 100.0)
    el = calib.HDL32E_ELEVATIONS[lz]
    rr = r[lz, col]
    p = np.stack([np.cos(el) * np.sin(az) * rr, -np.cos(el) * np.cos(az) * rr, np.sin(el) * rr - calib.VELODYNE_Z_OFFSET], 1)
    T_ws = route.poses(t) @ T_vs
    pw = np.einsum("nij,nj->ni", T_ws, np.c_[p, np.ones(len(p))])[:, :3]
    y_centre = -3.0 + 10.0 * t / 1e6
    assert np.abs(pw[:, 0] - 15.0).max() < 1.0 + 0.1           # within the car's length/2 + noise
    assert np.abs(pw[:, 1] - y_centre).max() < 2.2 + 0.15
    assert np.abs(pw[:, 1] - (y_centre + 2.2)).min() < 0.1 or np.abs(pw[:, 1] - (y_centre - 2.2)).min() < 0.1 \
        or np.abs(pw[:, 0] - 14.1).min() < 0.1


def test_raycast_intervals_match_geometry():
    b = _Builder()
    b.add(_ngon(np.array([0.0, 0.0]), 2.0, 8), 3, "vegetation")
    world = b.build(0)
    rng = np.random.default_rng(1)
    o = rng.uniform(-30, 30, size=(500, 2))
    o = o[np.linalg.norm(o, axis=1) > 2.5]
    aim = rng.uniform(-1.0, 1.0, size=(len(o), 2))
    d = aim - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    iv = cast(world, np.array([0]), o, d, np.zeros(len(o), np.int64), groups=4)
    assert len(iv.ray) > 0.9 * len(o)                                   # nearly every ray aims inside
    mid = (iv.s_in + iv.s_out) / 2
    p_in = o[iv.ray] + d[iv.ray] * iv.s_in[:, None]
    p_mid = o[iv.ray] + d[iv.ray] * mid[:, None]
    r_in = np.linalg.norm(p_in, axis=1)
    assert np.all((r_in > 2.0 * np.cos(np.pi / 8) - 1e-6) & (r_in < 2.0 + 1e-6))  # on the octagon
    assert np.all(np.linalg.norm(p_mid, axis=1) < 2.0)


def test_radar_truth_and_returns_for_a_box_ahead():
    b = _Builder()
    b.add(_rect(np.array([20.0, 0.0]), np.array([1.0, 0.0]), 2.0, 1.0), 1.6, "car")     # 18..22 m ahead
    b.add(_rect(np.array([0.0, 60.0]), np.array([1.0, 0.0]), 10.0, 5.0), 15, "building")  # 55..65 m right
    world = b.build(0)
    route = _standing_route()
    T_vr = calib.T_vehicle_sensor("radar")
    ts, enc, power, truth, _, _ = radar.simulate_scan(world, route, T_vr, 0, rng_for(0, "radar"))
    np.testing.assert_array_equal(enc, 14 * np.arange(400) + 13)
    assert ts[-1] - ts[0] == 399 * radar.AZ_STEP_US
    ox = T_vr[0, 3]                                            # radar sits behind the camera
    k_car = slice(int((18.0 - ox) / 0.0432) + 2, int((22.0 - ox) / 0.0432) - 2)
    assert (truth[0, k_car] == VEHICLE).all() and (truth[0, :int((18.0 - ox) / 0.0432) - 2] == EMPTY).all()
    assert (truth[100, int((55.0 - 0.12) / 0.0432) + 3:int((65.0 - 0.12) / 0.0432) - 3] == CONSTRUCTION).all()
    assert (truth[200] == EMPTY).all() and (truth[300] == EMPTY).all()
    front = int((18.0 - ox) / 0.0432)
    assert power[0, front - 3:front + 8].max() > 60            # a strong return at the car's face
    assert power[200, 200:2000].mean() < 15                    # nothing behind: noise floor
    bld = int((55.0 - 0.12) / 0.0432)
    assert power[100, bld - 3:bld + 8].max() > 50


def test_radar_sees_behind_trees_faintly_and_not_behind_walls():
    def mean_return(kind: str) -> float:
        b = _Builder()
        if kind == "tree":
            b.add(_ngon(np.array([0.0, 15.0]), 2.5, 8), 4, "vegetation", bottom=0.5)
        elif kind == "wall":
            b.add(_rect(np.array([0.0, 15.0]), np.array([1.0, 0.0]), 6.0, 0.15), 4, "wall")
        b.add(_rect(np.array([0.0, 40.0]), np.array([1.0, 0.0]), 10.0, 2.0), 12, "building")
        ts, enc, power, truth, _, _ = radar.simulate_scan(b.build(0), _standing_route(), calib.T_vehicle_sensor("radar"),
                                                       0, rng_for(0, "tree"))
        k = int((38.0 - 0.12) / 0.0432)
        return float(power[97:104, k - 5:k + 10].max(axis=1).mean())
    clear, tree, wall = mean_return("none"), mean_return("tree"), mean_return("wall")
    assert clear > tree + 5 and tree > wall + 5


@pytest.mark.parametrize("speed", [0.0, 12.0])
def test_radar_azimuth_rays_start_from_their_own_pose(speed: float):
    """Driving at 12 m/s the car moves ~3 m during a rotation: a wall across the road at 30 m is
    met at range 30 - x(t_a) - radar offset by the azimuth that looks at it."""
    b = _Builder()
    b.add(_rect(np.array([30.15, 0.0]), np.array([1.0, 0.0]), 0.15, 40), 5, "wall")
    route = _standing_route(speed=speed)
    T_vr = calib.T_vehicle_sensor("radar")
    t0 = 100_000
    ts, _, _, truth, _, _ = radar.simulate_scan(b.build(0), route, T_vr, t0, rng_for(0, "w"))
    for a in (0, 399):
        first = np.argmax(truth[a] == CONSTRUCTION)
        x_radar = route.poses(np.array([ts[a]]))[0][0, 3] + T_vr[0, 3]
        expected = (30.0 - x_radar) / np.cos(2 * np.pi * (14 * a + 13) / 5600)
        assert abs((first + 0.5) * 0.0432 - expected) < 0.05
