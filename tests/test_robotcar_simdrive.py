"""The formats layer reads a simulated drive (written by pipeline.sim through the writers here)
and its pose chains reproduce the simulator's true trajectory: a cross-check that the writers
and readers agree on every convention (directions of relative poses, the radar extrinsic,
the INS lever arm)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry import PoseChain, se3_from_xyzrpy
from pipeline.robotcar import (CAMERAS, Sequence, load_image, load_radar, load_velodyne,
                               load_velodyne_bin, load_velodyne_raw, velodyne_raw_to_points)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def truth(small_drive):
    data = np.genfromtxt(small_drive / "sim" / "trajectory.csv", delimiter=",", names=True)
    ts = data["timestamp"].astype(np.int64)
    T = se3_from_xyzrpy(np.stack([data[c] for c in ("x", "y", "z", "roll", "pitch", "yaw")], 1))
    return PoseChain(ts, T)


@pytest.mark.parametrize("source,tol_m,tol_rot", [("ins", 1e-3, 1e-6), ("vo", 0.1, 0.01),
                                                  ("radar_odometry", 0.1, 0.01)])
def test_pose_chains_follow_the_true_trajectory(small_drive, truth, source, tol_m, tol_rot):
    chain = Sequence(small_drive).pose_chain(source)
    assert truth.start <= chain.start and chain.end <= truth.end
    q = np.linspace(chain.start, chain.end, 500).astype(np.int64)
    # motion relative to the chain's first pose: independent of each source's world frame
    got = chain.relative(np.full(q.shape, chain.start), q)
    want = truth.relative(np.full(q.shape, chain.start), q)
    assert np.abs(got[:, :3, 3] - want[:, :3, 3]).max() < tol_m
    assert np.abs(got[:, :3, :3] - want[:, :3, :3]).max() < tol_rot
    travelled = np.linalg.norm(want[-1, :3, 3])
    assert travelled > 10 * tol_m                          # the drive moves: the check has teeth


def test_every_sensor_file_reads(small_drive):
    s = Sequence(small_drive)
    assert {"radar", "velodyne_left", "velodyne_right", "stereo/centre", "mono_left"} <= set(s.sensors)
    t = s.timestamps("radar", existing=True)[0]
    scan = load_radar(s.path("radar", t))
    assert scan.timestamp == t and scan.power.shape == (400, 3768)
    for lidar in ("velodyne_left", "velodyne_right"):
        t = s.timestamps(lidar, existing=True)[0]
        pts, inten = load_velodyne(s.path(lidar, t))
        assert pts.shape[0] == inten.shape[0] > 100
        png = s.root / lidar / f"{t}.png"
        if png.exists():                                   # raw and .bin describe the same scan
            p2, i2, ts2 = velodyne_raw_to_points(load_velodyne_raw(png))
            p1, _ = load_velodyne_bin(s.root / lidar / f"{t}.bin")
            assert p2.shape == p1.shape and np.abs(p2 - p1).max() < 0.01   # 2 mm range steps
    for cam in CAMERAS:
        if cam in s.sensors:
            t = s.timestamps(cam, existing=True)[0]
            img = load_image(s.path(cam, t), CAMERAS[cam][1])
            m = s.camera_model(cam)
            assert img.shape == (m.height, m.width, 3)
