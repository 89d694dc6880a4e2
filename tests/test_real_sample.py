"""The real Oxford Radar RobotCar files (../shared/robotcar-sample): the loaders read them as the
dataset describes, write them back byte for byte, and the extrinsic conventions line the real
LiDAR up with the real radar."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.geometry import se3_from_xyzrpy, se3_inverse, transform_points
from pipeline.geometry.polar import cartesian_grid
from pipeline.robotcar import (HDL32E_ELEVATIONS, Sequence, load_radar, load_velodyne_bin,
                               radar_to_cartesian, save_radar, save_velodyne_bin)

pytestmark = pytest.mark.sample


@pytest.fixture(scope="module")
def seq(sample_sequence):
    return Sequence(sample_sequence)


def test_radar_scans_decode_as_documented(seq):
    files = seq.timestamps("radar", existing=True)
    assert files.size == 3
    for ts in files:
        scan = load_radar(seq.path("radar", ts))
        assert scan.power.shape == (400, 3768)
        assert scan.timestamp == ts                          # file name == row-0 timestamp
        np.testing.assert_array_equal(scan.encoder, 13 + 14 * np.arange(400))
        span_ms = (scan.timestamps[-1] - scan.timestamps[0]) / 1000
        assert 245 < span_ms < 256                           # ~252 ms per scan
        assert np.all(np.diff(scan.timestamps) > 0)
        assert scan.valid.all()
        assert 120 < scan.power.max() < 160 and 5 < scan.power.mean() < 20
        assert ts in seq.timestamps("radar")                 # listed in radar.timestamps


def test_radar_round_trip_is_byte_exact(seq, tmp_path):
    for ts in seq.timestamps("radar", existing=True):
        src = seq.path("radar", ts)
        out = save_radar(tmp_path / f"{ts}.png", load_radar(src))
        a = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()


def test_velodyne_bins_are_planar_hdl32e_scans(seq, tmp_path):
    ts = seq.timestamps("velodyne_left", existing=True)
    assert ts.size == 50
    assert 45_000 < np.median(np.diff(ts)) < 55_000          # 20 Hz
    for t in ts[[0, 25, 49]]:
        path = seq.path("velodyne_left", t)
        pts, inten = load_velodyne_bin(path)
        assert 15_000 < len(pts) < 30_000
        r = np.linalg.norm(pts.astype(np.float64), axis=1)
        assert r.min() > 0.9                                  # invalid (< 1 m) returns removed
        assert np.all(inten == np.round(inten)) and inten.min() >= 0 and inten.max() <= 255
        # the elevation of each point, seen from the firing height, is one of the 32 lasers
        p = pts.astype(np.float64)
        elev = np.arctan2(p[:, 2] + 0.090805, np.hypot(p[:, 0], p[:, 1]))
        dist = np.abs(elev[:, None] - HDL32E_ELEVATIONS[None]).min(axis=1)
        assert np.percentile(dist, 99.9) < 1e-4
        hit = np.unique(np.abs(elev[:, None] - HDL32E_ELEVATIONS[None]).argmin(axis=1))
        assert hit.size >= 30                                 # spans the table
        # the (N, 4) misreading of the same bytes would not look like this
        wrong = np.fromfile(path, "<f4").reshape(-1, 4)
        assert not np.all(wrong[:, 3] == np.round(wrong[:, 3]))
        out = save_velodyne_bin(tmp_path / f"{t}.bin", pts, inten)
        assert out.read_bytes() == path.read_bytes()


def test_real_extrinsics_are_sane(robotcar_sample, seq):
    # cameras: the optical axis is the camera frame's x (G_camera_image maps image z to x)
    axis = {c: seq.extrinsics(c)[:3, 0] for c in ("stereo/centre", "mono_left", "mono_right", "mono_rear")}
    assert axis["stereo/centre"] == pytest.approx([1, 0, 0])
    assert axis["mono_left"][1] < -0.85                       # looks left (-y)
    assert axis["mono_right"][1] > 0.85                       # looks right (+y)
    assert axis["mono_rear"][0] < -0.9                        # looks backwards
    for c in ("stereo", "mono_left", "mono_right", "mono_rear", "radar", "velodyne_left",
              "velodyne_right", "ins"):
        assert np.linalg.norm(seq.extrinsics(c)[:3, 3]) < 2.5, c
    # the file values are stored as given for non-cameras
    np.testing.assert_allclose(seq.extrinsics("radar"),
                               se3_from_xyzrpy(np.array([-0.71813, 0.12, -0.54479, 0, 0.05, 0])))
    # the LiDARs are mounted facing backwards (yaw ~ pi)
    assert seq.extrinsics("velodyne_left")[0, 0] < -0.99


def occupancy(points_radar, res, width, band=(-1.5, 1.5)):
    """Count of points per Cartesian pixel (the radar grid), in a height band around the radar plane."""
    sel = (points_radar[:, 2] > band[0]) & (points_radar[:, 2] < band[1])
    p = points_radar[sel]
    X, _ = cartesian_grid(res, width)
    R = X[0, 0]
    row = np.rint((R - p[:, 0]) / res).astype(int)
    col = np.rint((p[:, 1] + R) / res).astype(int)
    ok = (row >= 0) & (row < width) & (col >= 0) & (col < width)
    img = np.zeros((width, width))
    np.add.at(img, (row[ok], col[ok]), 1)
    return img > 0


def correlation(a, b):
    a = a.astype(np.float64) - a.mean()
    b = b.astype(np.float64) - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


@pytest.mark.parametrize("radar_ts", [1547131046606586, 1547131048845472])
def test_lidar_lines_up_with_radar_only_with_the_right_conventions(seq, radar_ts):
    res, width = 0.5, 160                                     # 80 m across
    scan = load_radar(seq.path("radar", radar_ts))
    cart = radar_to_cartesian(scan, None, res, width)
    lidar_ts = seq.nearest("velodyne_left", int(scan.timestamps[200]), existing=True)
    assert abs(lidar_ts - scan.timestamps[200]) < 50_000
    pts, _ = load_velodyne_bin(seq.path("velodyne_left", lidar_ts))
    T_radar_vehicle = se3_inverse(seq.extrinsics("radar"))
    T_vehicle_lidar = seq.extrinsics("velodyne_left")
    mirror_y = np.diag([1.0, -1.0, 1.0, 1.0])
    yaw90 = se3_from_xyzrpy(np.array([0, 0, 0, 0, 0, np.pi / 2]))
    candidates = {
        "correct": T_radar_vehicle @ T_vehicle_lidar,
        "mirrored in y": mirror_y @ T_radar_vehicle @ T_vehicle_lidar,
        "lidar extrinsic left out": T_radar_vehicle,
        "90 degree yaw error": yaw90 @ T_radar_vehicle @ T_vehicle_lidar,
    }
    corr = {k: correlation(occupancy(transform_points(T, pts), res, width), cart)
            for k, T in candidates.items()}
    assert corr["correct"] > 0.2, corr
    for k, c in corr.items():
        if k != "correct":
            assert corr["correct"] > 3 * c, (k, corr)


def sdk_style_cartesian(power, encoder, res, width):
    """The SDK's published polar -> Cartesian recipe (FORMATS.md), in float32 as the SDK runs
    it, written out independently as the reference."""
    az = (encoder / 5600.0 * 2 * np.pi).astype(np.float32)
    half = (width / 2 - 0.5) * res if width % 2 == 0 else (width // 2) * res
    c = np.linspace(-half, half, width, dtype=np.float32)
    Y, X = np.meshgrid(c, -c)
    rng = np.sqrt(X * X + Y * Y)
    ang = np.arctan2(Y, X)
    ang = ang + (ang < 0).astype(np.float32) * np.float32(2 * np.pi)
    u = (rng - 0.0432 / 2) / 0.0432
    v = (ang - az[0]) / (az[1] - az[0]) + 1
    u[u < 0] = 0
    data = power.astype(np.float32)
    data = np.concatenate([data[-1:], data, data[:1]], 0)
    return cv2.remap(data, np.stack([u, v], -1).astype(np.float32), None, cv2.INTER_LINEAR)


@pytest.mark.parametrize("res,width", [(0.25, 501), (0.5, 320)])
def test_cartesian_matches_the_sdk_recipe_on_real_scans(seq, res, width):
    for ts in seq.timestamps("radar", existing=True):
        scan = load_radar(seq.path("radar", ts))
        ours = radar_to_cartesian(scan, None, res, width)
        ref = sdk_style_cartesian(scan.power, scan.encoder, res, width)
        diff = np.abs(ours - ref)
        # float32 vs float64 sample coordinates: differences of ~1e-3 power units at most
        assert diff.max() < 0.05, (diff.mean(), diff.max())
