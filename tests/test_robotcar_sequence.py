"""Sequence index and pose chains from ins.csv / vo.csv / radar_odometry.csv, checked against
a known trajectory written in the dataset's conventions."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import FormatError, PoseCoverageError
from pipeline.geometry import se3_from_xyzrpy, se3_inverse, se3_to_xyzrpy
from pipeline.robotcar import (INS_COLUMNS, RADAR_ODOMETRY_COLUMNS, VO_COLUMNS, Sequence,
                               write_ins, write_radar_odometry, write_timestamps, write_vo)

EXTRINSICS = {   # the real rig (FORMATS.md)
    "radar": "-0.71813 0.12 -0.54479 0 0.05 0",
    "velodyne_left": "-0.60072 -0.34077 -0.26837 -0.0053948 -0.041998 -3.1337",
    "ins": "-1.7132 0.1181 1.1948 -0.0125 0.0400 0.0050",
    "stereo": "0 0 0 0 0 0",
}
T0 = 1_547_131_046_000_000


def trajectory(ts):
    """A smooth 3-D T_world_vehicle(t): a turning, slightly pitching drive."""
    s = (ts - T0) / 1e6
    v = np.stack([5.7e6 + 10 * s + 3 * np.sin(s), 6.2e5 + 4 * s ** 1.5, 0.2 * np.sin(0.3 * s),
                  0.02 * np.sin(2 * s), 0.03 * np.cos(s), 0.4 * s - 1.0], axis=1)
    return se3_from_xyzrpy(v)


@pytest.fixture
def seq_dir(tmp_path):
    root = tmp_path / "2019-01-10-14-36-48-radar-oxford-10k"
    (root / "radar").mkdir(parents=True)
    (root / "velodyne_left").mkdir()
    (root / "stereo" / "centre").mkdir(parents=True)
    ext = tmp_path / "extrinsics"
    ext.mkdir()
    for k, v in EXTRINSICS.items():
        (ext / f"{k}.txt").write_text(v + "\n")
    radar_ts = T0 + np.arange(0, 10_000_000, 250_000, dtype=np.int64)
    write_timestamps(root / "radar.timestamps", radar_ts[::-1])     # unsorted in the file
    for t in radar_ts[:3]:
        (root / "radar" / f"{t}.png").write_bytes(b"")
    lidar = T0 + np.arange(0, 10_000_000, 50_000, dtype=np.int64)
    for t in lidar[:4]:
        (root / "velodyne_left" / f"{t}.bin").write_bytes(b"")
    (root / "velodyne_left" / f"{lidar[4]}.png").write_bytes(b"")   # raw, no .bin: listed from disk

    ins_ts = T0 + np.arange(0, 10_000_001, 20_000, dtype=np.int64)
    T_world_ins = trajectory(ins_ts) @ se3_from_xyzrpy(np.array([float(x) for x in EXTRINSICS["ins"].split()]))
    v = se3_to_xyzrpy(T_world_ins)
    n = ins_ts.size
    cols = {c: np.zeros(n) for c in INS_COLUMNS}
    cols.update(timestamp=ins_ts, ins_status=np.array(["INS_SOLUTION_GOOD"] * n),
                utm_zone=np.array(["30U"] * n), northing=v[:, 0], easting=v[:, 1], down=v[:, 2],
                roll=v[:, 3], pitch=v[:, 4], yaw=v[:, 5])
    (root / "gps").mkdir()
    write_ins(root / "gps" / "ins.csv", cols)

    vo_ts = T0 + 100_000 + np.arange(0, 9_000_000, 62_500, dtype=np.int64)
    Tw = trajectory(vo_ts)
    rel = se3_inverse(Tw[:-1]) @ Tw[1:]                  # T_dst_src, source = later frame
    r = se3_to_xyzrpy(rel)
    (root / "vo").mkdir()
    write_vo(root / "vo" / "vo.csv", dict(source_timestamp=vo_ts[1:], destination_timestamp=vo_ts[:-1],
                                          **{k: r[:, i] for i, k in enumerate(VO_COLUMNS[2:])}))

    T_v_r = se3_from_xyzrpy(np.array([float(x) for x in EXTRINSICS["radar"].split()]))
    Twr = trajectory(radar_ts) @ T_v_r
    rr = se3_to_xyzrpy(se3_inverse(Twr[:-1]) @ Twr[1:])
    (root / "gt").mkdir()
    write_radar_odometry(root / "gt" / "radar_odometry.csv", dict(
        source_timestamp=radar_ts[1:], destination_timestamp=radar_ts[:-1],
        **{k: rr[:, i] for i, k in enumerate(RADAR_ODOMETRY_COLUMNS[2:8])},
        source_radar_timestamp=radar_ts[1:], destination_radar_timestamp=radar_ts[:-1]))
    return root


def test_index(seq_dir):
    s = Sequence(seq_dir)
    assert s.name == seq_dir.name and s.calibration == seq_dir.parent
    assert s.sensors == ["radar", "velodyne_left", "stereo/centre"]
    ts = s.timestamps("radar")
    assert ts.dtype == np.int64 and np.all(np.diff(ts) > 0) and ts.size == 40
    np.testing.assert_array_equal(s.timestamps("radar", existing=True), ts[:3])
    lid = s.timestamps("velodyne_left")                 # no timestamps file: from the files
    assert lid.size == 5
    assert s.path("velodyne_left", lid[0]).suffix == ".bin"
    assert s.path("velodyne_left", lid[4]).suffix == ".png"
    assert s.path("radar", ts[2]) == seq_dir / "radar" / f"{ts[2]}.png"
    assert s.nearest("radar", ts[5] + 124_000) == ts[5]
    assert s.nearest("radar", ts[5] + 126_000) == ts[6]
    assert s.nearest("radar", ts[0] - 10**9) == ts[0] and s.nearest("radar", ts[-1] + 10**9) == ts[-1]
    np.testing.assert_array_equal(s.nearest("radar", np.array([ts[1], ts[3] + 1])), ts[[1, 3]])
    np.testing.assert_array_equal(s.window("radar", ts[2], ts[5]), ts[2:6])
    np.testing.assert_array_equal(s.window("radar", ts[2] + 1, ts[5] - 1), ts[3:5])
    with pytest.raises(FormatError, match="unknown sensor"):
        s.timestamps("sonar")
    with pytest.raises(FormatError, match="unknown camera"):
        s.camera_model("fisheye")
    with pytest.raises(FormatError, match="does not exist"):
        Sequence(seq_dir / "nope")


def test_extrinsics_through_sequence(seq_dir):
    s = Sequence(seq_dir)
    np.testing.assert_allclose(s.extrinsics("stereo/centre"), np.eye(4), atol=1e-15)
    np.testing.assert_allclose(s.extrinsics("radar")[:3, 3], [-0.71813, 0.12, -0.54479])


@pytest.mark.parametrize("source", ["ins", "vo", "radar_odometry"])
def test_pose_chains_recover_the_trajectory(seq_dir, source):
    s = Sequence(seq_dir)
    chain = s.pose_chain(source)
    assert s.pose_chain(source) is chain                  # cached
    rng = np.random.default_rng(0)
    q = np.sort(rng.integers(chain.start, chain.end + 1, 300))
    q = np.concatenate([q, chain.timestamps])
    truth = trajectory(q)
    if source != "ins":                                   # world = the vehicle at the first row
        truth = se3_inverse(trajectory(np.array([chain.start])))[0] @ truth
    got = chain.at(q)
    knots = slice(300, None)
    np.testing.assert_allclose(got[knots], truth[knots], atol=1e-6)   # exact at the poses
    # between poses: interpolation error of a smooth drive, centimetres at most
    # (radar odometry has only 4 poses a second)
    bound = 0.1 if source == "radar_odometry" else 0.02
    assert np.abs(got[:, :3, 3] - truth[:, :3, 3]).max() < bound
    assert np.abs(got[:, :3, :3] - truth[:, :3, :3]).max() < 2e-3
    with pytest.raises(PoseCoverageError):
        chain.at(np.array([chain.end + 1]))


def test_pose_chain_errors(seq_dir):
    s = Sequence(seq_dir)
    with pytest.raises(ValueError, match="unknown pose source"):
        s.pose_chain("gps")
    lines = (seq_dir / "vo" / "vo.csv").read_text().splitlines()
    del lines[10]                                          # a gap breaks the chain
    (seq_dir / "vo" / "vo.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=r"vo.csv: line 11: destination .* is not the previous row's source"):
        Sequence(seq_dir).pose_chain("vo")
    (seq_dir / "gt" / "radar_odometry.csv").unlink()
    with pytest.raises(FormatError, match="radar_odometry.csv.*does not exist"):
        Sequence(seq_dir).pose_chain("radar_odometry")


def test_camera_model_takes_the_image_size(seq_dir, robotcar_sample):
    import shutil

    from pipeline.robotcar import save_bayer_image

    models = seq_dir.parent / "models"
    shutil.copytree(robotcar_sample / "models", models)   # a copy in tmp, not in the repo
    s = Sequence(seq_dir)
    m = s.camera_model("stereo/centre")
    assert (m.width, m.height) == (1280, 960)             # no images yet: native size
    t = T0 + 123
    write_timestamps(seq_dir / "stereo.timestamps", [t])
    save_bayer_image(seq_dir / "stereo" / "centre" / f"{t}.png", np.zeros((240, 320, 3), np.uint8), "gbrg")
    m = Sequence(seq_dir).camera_model("stereo/centre")
    assert (m.width, m.height, m.fx) == (320, 240, 964.828979)
    assert Sequence(seq_dir).camera_model("stereo/centre", 640, 480).width == 640
