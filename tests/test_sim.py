"""The synthetic drive (pipeline.sim): every file passes the loaders, the sensors' ground truth
agrees across radar / LiDAR / cameras, per-azimuth timing and poses follow the trajectory,
radar odometry chains back to the INS, and runs are deterministic and atomic."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.classes import TRAIN_ID, VEHICLE, CONSTRUCTION
from pipeline.errors import PipelineError
from pipeline.geometry import se3_inverse
from pipeline.robotcar import (CAMERAS, Sequence, load_camera_model, load_extrinsics, load_image,
                               load_radar, load_velodyne_bin, load_velodyne_raw, read_ins,
                               read_radar_odometry, read_timestamps, read_vo, velodyne_raw_to_points)

NATIVE = {"stereo/centre": (1280, 960), "mono_left": (1024, 1024), "mono_right": (1024, 1024),
          "mono_rear": (1024, 1024)}                         # FORMATS.md


# ------------------------------------------------------------------ helpers
def _world(seq: Path) -> dict:
    return json.loads((seq / "sim" / "world.json").read_text())


def _info(seq: Path) -> dict:
    return json.loads((seq / "sim" / "info.json").read_text())


def _inside(polys: list[np.ndarray], pts: np.ndarray, tol: float) -> np.ndarray:
    """(N,) True where a point lies within tol of the inside of any convex CCW polygon."""
    out = np.zeros(len(pts), bool)
    for P in polys:
        E = np.roll(P, -1, axis=0) - P
        N = np.stack([E[:, 1], -E[:, 0]], 1) / np.linalg.norm(E, axis=1, keepdims=True)
        d = ((pts[:, None, :] - P[None]) * N[None]).sum(-1)      # signed distance per edge
        out |= (d <= tol).all(axis=1)
    return out


def _static_polys(world: dict, train_ids: set[int]) -> list[np.ndarray]:
    return [np.array(o["polygon"]) for o in world["objects"]
            if o["train_id"] in train_ids and not any(o["velocity"])]


def _ins_to_world(seq: Sequence, info: dict) -> np.ndarray:
    """T_local_utm: moves INS-chain poses into the world.json frame."""
    T = np.eye(4)
    T[0, 3], T[1, 3] = -info["utm_origin"][0], -info["utm_origin"][1]
    return T


def _point_times(seq_root: Path, sensor: str, ts: int, pts: np.ndarray, info: dict) -> np.ndarray:
    """Firing time of each .bin point from its azimuth (the sim's documented schedule)."""
    n = info["velodyne"]["firings_per_revolution"]
    period = info["velodyne"]["period_us"]
    az = np.mod(np.arctan2(pts[:, 0], -pts[:, 1]), 2 * np.pi)
    az0 = info["velodyne"]["first_azimuth_rad"]
    col = np.round(np.mod(az - az0, 2 * np.pi) / (2 * np.pi / n)).astype(np.int64) % n
    t_first = ts - int(round((n // 2) * period / n))
    return t_first + np.round(col * (period / n)).astype(np.int64)


# ------------------------------------------------------------------ files and loaders
def test_every_file_passes_the_loaders(small_drive: Path):
    seq = Sequence(small_drive)
    info = _info(small_drive)
    assert set(seq.sensors) >= {"radar", "velodyne_left", "velodyne_right", *CAMERAS}
    assert not small_drive.with_name(small_drive.name + ".partial").exists()
    radar_ts = seq.timestamps("radar")
    assert len(radar_ts) >= 8
    for t in radar_ts:
        scan = load_radar(seq.path("radar", t))
        assert scan.timestamp == t and scan.power.shape == (400, 3768)
        np.testing.assert_array_equal(scan.encoder, 14 * np.arange(400) + 13)
        assert scan.valid.all()
        d = np.diff(scan.timestamps)
        assert (d > 0).all() and 240_000 < scan.timestamps[-1] - scan.timestamps[0] < 260_000
        truth = cv2.imread(str(small_drive / "sim" / "radar" / f"{t}.png"), cv2.IMREAD_UNCHANGED)
        assert truth.shape == (400, 3768) and truth.dtype == np.uint8 and truth.max() <= 6
    assert np.all(np.diff(radar_ts) > 245_000)
    for lidar in ("velodyne_left", "velodyne_right"):
        ts = seq.timestamps(lidar)
        assert 19 < len(ts) / (info["seconds"]) < 21
        for t in ts[::7]:
            pts, inten = load_velodyne_bin(seq.path(lidar, t))
            lab = np.fromfile(small_drive / "sim" / lidar / f"{t}.bin", dtype=np.uint8)
            assert len(lab) == len(pts) > 10_000
            assert (lab != 255).all() and np.isin(lab, np.arange(19)).all()
            assert np.all(np.linalg.norm(pts, axis=1) > 1.0) and inten.max() <= 101
            np.testing.assert_array_equal(inten, np.round(inten))
    for cam, (_, pattern, _) in CAMERAS.items():
        w, h = info["camera_sizes"][cam]
        model = seq.camera_model(cam, w, h)
        assert model.lut is not None and model.lut_is_identity
        for t in seq.timestamps(cam)[::9]:
            rgb = load_image(seq.path(cam, t), pattern)
            lab = cv2.imread(str(small_drive / "sim" / cam / f"{t}.png"), cv2.IMREAD_UNCHANGED)
            assert rgb.shape == (h, w, 3) and lab.shape == (h, w)
            assert lab.max() <= 18 and (lab == TRAIN_ID["sky"]).any() and (lab == TRAIN_ID["road"]).any()
    ins = read_ins(small_drive / "gps" / "ins.csv")
    assert 49 < 1e6 / np.median(np.diff(ins["timestamp"])) < 51
    assert ins["timestamp"][0] <= seq.timestamps("velodyne_left")[0] - 100_000
    assert np.all((ins["latitude"] > 51) & (ins["latitude"] < 52.5) & (ins["longitude"] > -2) & (ins["longitude"] < -0.5))
    vo = read_vo(small_drive / "vo" / "vo.csv")
    np.testing.assert_array_equal(vo["source_timestamp"], seq.timestamps("stereo/centre")[1:])
    ro = read_radar_odometry(small_drive / "gt" / "radar_odometry.csv")
    np.testing.assert_array_equal(ro["source_radar_timestamp"], radar_ts[1:])
    np.testing.assert_array_equal(ro["destination_radar_timestamp"], radar_ts[:-1])
    for sensor in ("radar", "velodyne_left", "stereo", "mono_rear"):
        assert (read_timestamps(small_drive / f"{sensor}.timestamps") > 0).all()


def test_calibration_beside_the_drive(small_drive: Path, robotcar_sample: Path):
    """Extrinsics are the real numbers; models the real intrinsics scaled to the small images."""
    info = _info(small_drive)
    seq = Sequence(small_drive)
    for sensor in ("radar", "velodyne_left", "velodyne_right", "ins", "stereo", "mono_left", "mono_right", "mono_rear"):
        np.testing.assert_allclose(seq.extrinsics(sensor), load_extrinsics(robotcar_sample / "extrinsics", sensor),
                                   atol=1e-12)
    for cam, (name, _, _) in CAMERAS.items():
        w, h = info["camera_sizes"][cam]
        ours = seq.camera_model(cam)                               # size from the images on disk
        ref = load_camera_model(robotcar_sample / "models", name).scaled(w / NATIVE[cam][0])
        assert (ours.width, ours.height) == (ref.width, ref.height) == (w, h)
        np.testing.assert_allclose([ours.fx, ours.fy, ours.cx, ours.cy], [ref.fx, ref.fy, ref.cx, ref.cy], rtol=1e-9)
        np.testing.assert_array_equal(ours.G_camera_image, ref.G_camera_image)


# ------------------------------------------------------------------ poses
def test_radar_odometry_chains_back_to_ins(small_drive: Path):
    seq = Sequence(small_drive)
    ts = seq.timestamps("radar")
    ins, ro = seq.pose_chain("ins").at(ts), seq.pose_chain("radar_odometry").at(ts)
    aligned = ins[0] @ se3_inverse(ro[0]) @ ro
    err = np.linalg.norm(aligned[:, :3, 3] - ins[:, :3, 3], axis=1)
    assert err.max() < 0.01
    travelled = np.linalg.norm(ins[-1, :3, 3] - ins[0, :3, 3])
    assert travelled > 10.0                                     # it does move
    rot = np.einsum("nij,nij->n", aligned[:, :3, :3], ins[:, :3, :3])
    assert np.all(rot > 3 - 1e-6)


def test_ins_is_the_trajectory_through_the_ins_extrinsic(small_drive: Path):
    seq = Sequence(small_drive)
    info = _info(small_drive)
    traj = np.loadtxt(small_drive / "sim" / "trajectory.csv", delimiter=",", skiprows=1)
    assert 99 < 1e6 / np.median(np.diff(traj[:, 0])) < 101
    ts = traj[::37, 0].astype(np.int64)
    ts = ts[(ts >= seq.pose_chain("ins").start) & (ts <= seq.pose_chain("ins").end)]
    T = _ins_to_world(seq, info) @ seq.pose_chain("ins").at(ts)
    rows = traj[np.searchsorted(traj[:, 0], ts)]
    np.testing.assert_allclose(T[:, 0, 3], rows[:, 1], atol=2e-3)
    np.testing.assert_allclose(T[:, 1, 3], rows[:, 2], atol=2e-3)
    np.testing.assert_allclose(T[:, 2, 3], rows[:, 3], atol=2e-3)
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - rows[:, 6]))), 0, atol=1e-4)


def test_radar_truth_uses_per_azimuth_poses(small_drive: Path):
    """Construction cells of the true polar grid, placed with each azimuth's own pose from the
    INS chain, fall inside the world's static buildings / walls / fences; placing them with the
    scan's row-0 pose instead misses many (the drive moves ~2-4 m during a rotation)."""
    seq = Sequence(small_drive)
    info = _info(small_drive)
    world = _world(small_drive)
    polys = _static_polys(world, {TRAIN_ID["building"], TRAIN_ID["wall"], TRAIN_ID["fence"]})
    chain = seq.pose_chain("ins")
    T_vr = seq.extrinsics("radar")
    rng = np.random.default_rng(0)
    good = bad = 0
    for t in seq.timestamps("radar")[2::4]:
        scan = load_radar(seq.path("radar", t))
        truth = cv2.imread(str(small_drive / "sim" / "radar" / f"{t}.png"), cv2.IMREAD_UNCHANGED)
        a, k = np.nonzero(truth == CONSTRUCTION)
        pick = rng.choice(len(a), size=min(400, len(a)), replace=False)
        a, k = a[pick], k[pick]
        r = (k + 0.5) * 0.0432
        p_r = np.stack([r * np.cos(scan.azimuths[a]), r * np.sin(scan.azimuths[a]), np.zeros_like(r), np.ones_like(r)], 1)
        T_per = _ins_to_world(seq, info) @ chain.at(scan.timestamps[a]) @ T_vr
        T_one = _ins_to_world(seq, info) @ chain.at(np.full(len(a), scan.timestamps[0])) @ T_vr
        w_per = np.einsum("nij,nj->ni", T_per, p_r)[:, :2]
        w_one = np.einsum("nij,nj->ni", T_one, p_r)[:, :2]
        good += _inside(polys, w_per, 0.05).mean()
        bad += _inside(polys, w_one, 0.05).mean()
    n = len(seq.timestamps("radar")[2::4])
    assert good / n > 0.97
    assert bad / n < good / n - 0.05


# ------------------------------------------------------------------ cross-sensor truth
def test_lidar_camera_radar_truth_agree(small_drive: Path):
    """LiDAR points labelled car (static cars) land on camera pixels labelled car and in radar
    polar cells labelled Vehicle, for most points."""
    seq = Sequence(small_drive)
    info = _info(small_drive)
    world = _world(small_drive)
    cars = _static_polys(world, {TRAIN_ID["car"]})
    chain = seq.pose_chain("ins")
    T_lw = _ins_to_world(seq, info)
    cam_hits = cam_total = rad_hits = rad_total = 0
    for lidar in ("velodyne_left", "velodyne_right"):
        T_vl = seq.extrinsics(lidar)
        for t in seq.timestamps(lidar)[5::10]:
            pts, _ = load_velodyne_bin(seq.path(lidar, t))
            lab = np.fromfile(small_drive / "sim" / lidar / f"{t}.bin", dtype=np.uint8)
            sel = lab == TRAIN_ID["car"]
            if sel.sum() < 20:
                continue
            p = pts[sel].astype(np.float64)
            tp = _point_times(small_drive, lidar, t, p, info)
            pw = np.einsum("nij,nj->ni", chain.at(tp) @ T_vl, np.c_[p, np.ones(len(p))])
            on_static = _inside(cars, (T_lw @ pw.T).T[:, :2], 0.05)
            pw = pw[on_static]
            # camera: the stereo frame nearest in time
            w, h = info["camera_sizes"]["stereo/centre"]
            model = seq.camera_model("stereo/centre", w, h)
            tc = seq.nearest("stereo/centre", t)
            pc = (se3_inverse(chain.at(np.array([tc]))[0] @ seq.extrinsics("stereo/centre")) @ pw.T).T[:, :3]
            uv, _, valid = model.project(pc)
            if valid.sum():
                img = cv2.imread(str(small_drive / "sim" / "stereo/centre" / f"{tc}.png"), cv2.IMREAD_UNCHANGED)
                u = np.clip(np.round(uv[valid, 0]).astype(int), 0, w - 1)
                v = np.clip(np.round(uv[valid, 1]).astype(int), 0, h - 1)
                cam_hits += (img[v, u] == TRAIN_ID["car"]).sum()
                cam_total += valid.sum()
            # radar: the scan whose rotation covers t, the point's own azimuth time
            tr = seq.timestamps("radar")
            j = np.searchsorted(tr, t) - 1
            if j < 0:
                continue
            scan = load_radar(seq.path("radar", tr[j]))
            truth = cv2.imread(str(small_drive / "sim" / "radar" / f"{tr[j]}.png"), cv2.IMREAD_UNCHANGED)
            T_rv = se3_inverse(seq.extrinsics("radar"))
            pr = np.einsum("nij,nj->ni", T_rv @ se3_inverse(chain.at(np.full(len(pw), tr[j]))), pw)
            a = np.round(np.mod(np.arctan2(pr[:, 1], pr[:, 0]), 2 * np.pi) / (2 * np.pi) * 400 - 13 / 14).astype(int) % 400
            for _ in range(2):                                    # refine with the azimuth's own pose
                pr = np.einsum("nij,nj->ni", T_rv @ se3_inverse(chain.at(scan.timestamps[a])), pw)
                a = np.round(np.mod(np.arctan2(pr[:, 1], pr[:, 0]), 2 * np.pi) / (2 * np.pi) * 400 - 13 / 14).astype(int) % 400
            k = np.floor(np.hypot(pr[:, 0], pr[:, 1]) / 0.0432).astype(int)
            ok = k < 3768 - 3
            nb = np.zeros(ok.sum(), bool)
            for da in (-1, 0, 1):
                for dk in (-2, 0, 2):
                    nb |= truth[(a[ok] + da) % 400, k[ok] + dk] == VEHICLE
            rad_hits += nb.sum()
            rad_total += ok.sum()
    assert cam_total > 200 and rad_total > 200
    assert cam_hits / cam_total > 0.95, cam_hits / cam_total
    assert rad_hits / rad_total > 0.95, rad_hits / rad_total


def test_radar_power_statistics_like_the_real_scans(small_drive: Path, sample_sequence: Path):
    def stats(p):
        return np.array([p.mean(), (p == 0).mean(), p[:, :50].mean()])
    real = np.mean([stats(load_radar(f).power.astype(float)) for f in sorted((sample_sequence / "radar").glob("*.png"))], axis=0)
    seq = Sequence(small_drive)
    sim = np.mean([stats(load_radar(seq.path("radar", t)).power.astype(float)) for t in seq.timestamps("radar")], axis=0)
    assert abs(sim[0] - real[0]) < 0.4 * real[0]           # mean power
    assert abs(sim[1] - real[1]) < 0.1                     # fraction of zero bins
    assert abs(sim[2] - real[2]) < 0.3 * real[2]           # bright near field


# ------------------------------------------------------------------ determinism and atomicity
def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_and_raw_png_matches_bin(tmp_path: Path):
    from pipeline.sim.drive import simulate
    from pipeline.sim.cli import main

    assert main(["--out", str(tmp_path / "a" / "d"), "--preset", "tiny", "--seconds", "0.8",
                 "--seed", "3", "--lidar-png", "--quiet"]) == 0
    # a second run, in two worker processes: frames are seeded per (seed, sensor, ts)
    b = simulate(tmp_path / "b" / "d", preset="tiny", seconds=0.8, seed=3, lidar_png=True, progress=False,
                 workers=2)
    da, db = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert da == db and len(da) > 50
    seq = Sequence(b)
    for t in seq.timestamps("velodyne_left")[::5]:
        pts, inten = load_velodyne_bin(b / "velodyne_left" / f"{t}.bin")
        raw = load_velodyne_raw(b / "velodyne_left" / f"{t}.png")
        p2, i2, times = velodyne_raw_to_points(raw)
        np.testing.assert_array_equal(pts, p2)
        np.testing.assert_array_equal(inten, i2)
        assert times.min() < t < times.max() and raw.timestamps[len(raw.timestamps) // 2] == t
    c = simulate(tmp_path / "c" / "d", preset="tiny", seconds=0.8, seed=4, progress=False)
    assert (hashlib.sha256((c / "radar.timestamps").read_bytes()).digest()
            == hashlib.sha256((b / "radar.timestamps").read_bytes()).digest())
    t0 = seq.timestamps("radar")[0]
    assert (c / "radar" / f"{t0}.png").read_bytes() != (b / "radar" / f"{t0}.png").read_bytes()


def test_crash_leaves_no_drive(tmp_path: Path, monkeypatch):
    from pipeline.sim import drive

    calls = {"n": 0}
    real_run = drive._run

    def flaky(task):
        calls["n"] += 1
        if calls["n"] > 3:
            raise RuntimeError("simulated crash")
        return real_run(task)

    monkeypatch.setattr(drive, "_run", flaky)
    with pytest.raises(RuntimeError, match="simulated crash"):
        drive.simulate(tmp_path / "d", preset="tiny", seconds=0.8, progress=False)
    assert not (tmp_path / "d").exists() and not (tmp_path / "d" / "radar.timestamps").exists()


def test_refuses_to_overwrite_different_calibration(tmp_path: Path, monkeypatch):
    from pipeline.sim import drive

    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "mono_left.txt").write_text("1 2 3 4\n")
    orig = drive.schedule
    monkeypatch.setattr(drive, "schedule", lambda s: {k: v[:2] for k, v in orig(s).items()})
    with pytest.raises(PipelineError, match="different calibration"):
        drive.simulate(tmp_path / "d", preset="tiny", seconds=0.8, progress=False)
    assert not (tmp_path / "d").exists()
    assert (tmp_path / "models" / "mono_left.txt").read_text() == "1 2 3 4\n"


def test_bad_arguments():
    from pipeline.sim.drive import simulate
    with pytest.raises(ValueError, match="preset"):
        simulate("/nonexistent/x", preset="huge")
    with pytest.raises(ValueError, match="seconds"):
        simulate("/nonexistent/x", preset="tiny", seconds=-1)
    with pytest.raises(ValueError, match="radar scans"):
        simulate("/nonexistent/x", preset="tiny", seconds=0.3)


def test_cli_rejects_impossible_arguments(tmp_path: Path, capsys):
    from pipeline.sim.cli import main

    for argv in (["--seconds", "0.3"], ["--seconds", "-2"], ["--workers", "0"], ["--preset", "huge"]):
        with pytest.raises(SystemExit) as e:
            main(["--out", str(tmp_path / "d"), "--preset", "tiny", *argv])
        assert e.value.code == 2
    assert "radar scans" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
