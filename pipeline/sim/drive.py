"""Write a whole synthetic drive: schedules every sensor at its real rate, simulates the frames
(in worker processes for the default preset; every frame is seeded from (seed, sensor, ts) so
the result does not depend on the number of workers), writes them through pipeline.robotcar,
then the pose files, ground truth and calibration, and renames the finished drive into place."""

from __future__ import annotations

import json
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import PipelineError
from pipeline.robotcar import (CameraModel, RadarScan, VelodyneRaw, save_camera_model,
                               save_extrinsics, save_velodyne_bin, save_velodyne_raw,
                               write_ins, write_radar_odometry, write_timestamps, write_vo)
from pipeline.robotcar.radar import encode_radar
from pipeline.seeding import rng_for
from pipeline.sim import calib, camera, lidar, look, png, poses, radar, radar_power
from pipeline.sim.route import CAMERA_HEIGHT_M, Route, build_route
from pipeline.sim.world import World, build_world

T0_US = 1_547_121_600_000_000          # 2019-01-10 12:00:00 UTC: the INS starts here
SENSOR_DELAY_US = 250_000              # sensors start 0.25 s later (the INS covers them)
INS_PERIOD_US = 20_000                 # 50 Hz
TRAJECTORY_PERIOD_US = 10_000          # 100 Hz
VELODYNE_OFFSETS_US = {"velodyne_left": 10_000, "velodyne_right": 35_000}
VELODYNE_AZ0 = np.pi                   # first firing of each revolution (the real scans start near -pi)
CAMERA_OFFSETS_US = {"stereo/centre": 20_000, "mono_left": 5_000, "mono_right": 35_000, "mono_rear": 65_000}
RADAR_OFFSET_US = 50_000
ROUTE_LEAD_US = 1_000_000              # the route starts this long before T0_US


@dataclass(frozen=True)
class Preset:
    seconds: float
    camera_scale: float
    workers: int


PRESETS = {
    "default": Preset(seconds=40.0, camera_scale=1.0, workers=2),
    "small": Preset(seconds=3.5, camera_scale=0.25, workers=1),
    "tiny": Preset(seconds=1.2, camera_scale=0.125, workers=1),
}

_CTX: dict = {}


def _setup(seed: int, seconds: float, camera_scale: float, out: str, lidar_png: bool) -> None:
    """Build the (deterministic) route and world in this process."""
    route, world = build_scene(seed, seconds)
    _CTX.update(seed=seed, route=route, world=world,
                scale=camera_scale, out=Path(out), lidar_png=lidar_png)


def build_scene(seed: int, seconds: float) -> tuple[Route, World]:
    """The route (already moving at T0_US: it starts 1 s earlier) and the world around it."""
    route = build_route(seconds + 3.0, T0_US - ROUTE_LEAD_US, seed=seed)
    return route, build_world(route, seed, seconds + 3.0)


def schedule(seconds: float) -> dict[str, np.ndarray]:
    """Start times (µs) of every frame: radar row 0, velodyne first firing, camera exposure."""
    t_start = T0_US + SENSOR_DELAY_US
    t_end = t_start + int(round(seconds * 1e6))
    out = {}
    n = (t_end - (t_start + RADAR_OFFSET_US)) // radar.SCAN_PERIOD_US
    out["radar"] = t_start + RADAR_OFFSET_US + np.arange(n, dtype=np.int64) * radar.SCAN_PERIOD_US
    for s, off in VELODYNE_OFFSETS_US.items():
        n = (t_end - (t_start + off)) // lidar.PERIOD_US
        out[s] = t_start + off + np.arange(n, dtype=np.int64) * lidar.PERIOD_US
    for cam, off in CAMERA_OFFSETS_US.items():
        period = int(round(1e6 / calib.CAMERA_RIG[cam][5]))
        n = (t_end - (t_start + off)) // period + 1
        out[cam] = t_start + off + np.arange(n, dtype=np.int64) * period
    return out


# truth label maps are read back once per image by the oracle segmenter: without row filters
# they decode in 0.75 ms instead of 1.9 (files 16 kB instead of 12; same pixels). The Bayer
# camera PNGs use the same settings: the adaptive filter heuristic cost ~15 ms of the ~18 ms
# encode of a 1280x960 frame and gave no smaller files (18 kB vs 20; same decoded pixels)
_PNG_TRUTH = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
# the radar truth maps are a few long runs of one value per row: zlib's RLE strategy (matches at
# distance 1 only) finds the same runs without a hash search, so 12.7 kB / 3.5 kB files instead
# of 28.6 / 10.3 (occupancy / visible), as fast to write and read
_PNG_RADAR_TRUTH = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
                    cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
# the radar power image is speckle and noise along range: the SUB filter (a row's differences)
# with RLE gives 717 kB in ~23 ms where libpng's per-row adaptive filter choice and zlib's
# default match search took ~36 ms for 740 kB (the real scans are ~490 kB: noisier here)
_PNG_RADAR_POWER = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
                    cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


@dataclass(frozen=True)
class PngStyle:
    """How one kind of image is written: pipeline.sim.png's row filter and isal level, and the
    cv2.imencode settings of the reference path (RSS_ISAL=0); both give the same pixels."""

    filt: int
    level: int
    cv2_params: tuple[int, ...]


# Measured on the default drive's images (median ms / kB per image, cv2 with the reference
# settings -> isal): a 1280x960 Bayer frame 2.9 / 35 -> 0.3 / 35 (Sub rows: 30 kB but larger
# on the mono cameras' frames); a label map 2.1 / 17 -> 0.25 / 11 (rows unfiltered, so
# stages._inflate.read_plain_png reads them); a radar truth 3.9 / 12 -> 0.6 / 23 (ISA-L has no
# RLE strategy: larger, still ~3% of the scan's power PNG); the radar power image 19 / 718 ->
# 7 / 716 (Sub rows, which stack's reader unfilters; unfiltered: 5.6 ms but 782 kB). Level 0
# is no faster than 1 and larger, 2 no smaller, 3 5-8x slower.
PNG_BAYER = PngStyle(png.FILTER_NONE, 1, tuple(_PNG_TRUTH))
PNG_LABEL = PngStyle(png.FILTER_NONE, 1, tuple(_PNG_TRUTH))
PNG_RADAR_TRUTH = PngStyle(png.FILTER_NONE, 1, tuple(_PNG_RADAR_TRUTH))
PNG_RADAR_POWER = PngStyle(png.FILTER_SUB, 1, tuple(_PNG_RADAR_POWER))


def _write_png(path: Path, img: np.ndarray, style: PngStyle = PNG_LABEL, reference: bool | None = None,
               rows: bool = False) -> None:
    """img as a PNG at path (through a temporary name): pipeline.sim.png with the style's
    settings, or cv2.imencode with its cv2 settings (``reference``; None: RSS_ISAL=0). rows:
    img is already in png.encode_rows' layout (a style of filter None)."""
    if rows and not (png.REFERENCE if reference is None else reference) and style.filt == png.FILTER_NONE:
        data = png.encode_rows(img, 8, style.level)
    else:
        data = png.png_bytes(img[:, 1:] if rows else img, style.filt, style.level, list(style.cv2_params),
                             reference=reference)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def _camera_size(cam: str, scale: float) -> tuple[int, int]:
    _, _, _, w, h, _ = calib.CAMERA_RIG[cam]
    return int(round(w * scale)), int(round(h * scale))


def _run(task: tuple[str, list[int]]) -> tuple[str, list[int]]:
    """Simulate and write the frames of one sensor; returns the file timestamps."""
    sensor, starts = task
    world: World = _CTX["world"]
    route: Route = _CTX["route"]
    out: Path = _CTX["out"]
    seed = _CTX["seed"]
    names = []
    for t in starts:                  # radar and LiDAR draw from rng_for(seed, "sim", sensor, t); cameras from look's
        if sensor == "radar":
            ts, enc, power, truth, visible, visible_beam = radar.simulate_scan(
                world, route, calib.T_vehicle_sensor("radar"), t, rng_for(seed, "sim", sensor, str(t)))
            scan = RadarScan(timestamps=ts, encoder=enc, valid=np.ones(len(ts), bool), power=power)
            _write_png(out / "radar" / f"{t}.png", encode_radar(scan), PNG_RADAR_POWER)
            _write_png(out / "sim" / "radar" / f"{t}.png", truth, PNG_RADAR_TRUTH)
            _write_png(out / "sim" / "radar_visible" / f"{t}.png", visible, PNG_RADAR_TRUTH)
            _write_png(out / "sim" / "radar_visible_beam" / f"{t}.png", visible_beam, PNG_RADAR_TRUTH)
            names.append(int(ts[0]))
        elif sensor.startswith("velodyne"):
            scan = lidar.simulate_scan(world, route, calib.T_vehicle_sensor(sensor), t, VELODYNE_AZ0,
                                       rng_for(seed, "sim", sensor, str(t)))
            name = scan.name_ts
            pts, inten, lab = lidar.points_from_raw(scan.ranges, scan.azimuth, scan.intensity, scan.label)
            save_velodyne_bin(out / sensor / f"{name}.bin", pts, inten)
            if _CTX["lidar_png"]:
                save_velodyne_raw(out / sensor / f"{name}.png",
                                  VelodyneRaw(intensity=scan.intensity, ranges=scan.ranges,
                                              azimuth=scan.azimuth, timestamps=scan.timestamps))
            p = out / "sim" / sensor / f"{name}.bin"
            p.with_name(p.name + ".tmp").write_bytes(lab.astype(np.uint8).tobytes())
            p.with_name(p.name + ".tmp").replace(p)
            names.append(name)
        else:
            model, pattern, stem, *_ = calib.CAMERA_RIG[sensor]
            w, h = _camera_size(sensor, _CTX["scale"])
            fx, fy, cx, cy = calib.camera_intrinsics(model, _CTX["scale"])
            T_wc = route.poses(np.array([t]))[0] @ calib.T_vehicle_sensor(stem)
            frame = camera.render_code(world, T_wc, t, camera.Pinhole(fx, fy, cx, cy, w, h), obj_seed=seed)
            noise = look.sensor_noise(seed, sensor, t)
            bayer, label = camera.bayer_label_rows(frame, pattern, noise)
            _write_png(out / sensor / f"{t}.png", bayer, PNG_BAYER, rows=True)
            _write_png(out / "sim" / sensor / f"{t}.png", label, PNG_LABEL, rows=True)
            names.append(int(t))
    return sensor, names


def _write_calibration(dest: Path, scale: float) -> None:
    (dest / "extrinsics").mkdir(parents=True, exist_ok=True)
    for sensor in calib.EXTRINSICS_FILE:
        save_extrinsics(dest / "extrinsics", sensor, calib.T_vehicle_sensor(sensor))
    for cam, (model, _, _, _, _, _) in calib.CAMERA_RIG.items():
        w, h = _camera_size(cam, scale)
        fx, fy, cx, cy = calib.camera_intrinsics(model, scale)
        # with its <model>_distortion_lut.bin, as every real drive has (the SDK refuses a
        # camera without one); the identity table for the simulator's pinhole images
        save_camera_model(dest / "models", CameraModel(name=model, fx=fx, fy=fy, cx=cx, cy=cy,
                                                       G_camera_image=calib.G_CAMERA_IMAGE, width=w, height=h,
                                                       lut=calib.distortion_lut(model, w, h)))


def _install_calibration(tmp: Path, parent: Path) -> None:
    """Move calibration files beside the drive; refuse to overwrite different calibration
    (e.g. a `small` drive's scaled camera models next to a full-size drive)."""
    files = sorted(p.relative_to(tmp) for p in tmp.rglob("*") if p.is_file())
    for rel in files:
        dst = parent / rel
        if dst.exists() and dst.read_bytes() != (tmp / rel).read_bytes():
            raise PipelineError(f"{dst}: already holds different calibration (a drive of another "
                                f"preset beside it?); simulate into a separate directory")
    for rel in files:
        (parent / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp / rel, parent / rel)
    shutil.rmtree(tmp, ignore_errors=True)


def resolve_args(preset: str, seconds: float | None, workers: int | None) -> tuple[Preset, float, int]:
    """The preset, drive length and process count a call asks for; ValueError when impossible."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r} (one of {', '.join(PRESETS)})")
    p = PRESETS[preset]
    seconds = float(p.seconds if seconds is None else seconds)
    if not seconds > 0:
        raise ValueError(f"seconds must be > 0, got {seconds}")
    if len(schedule(seconds)["radar"]) < 2:
        raise ValueError(f"a {seconds} s drive holds fewer than 2 radar scans; ask for at least 0.6 s")
    workers = p.workers if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    return p, seconds, workers


def _make_folders(out: Path) -> tuple[Path, Path]:
    """The empty ``<out>.partial`` sequence folders and the calibration staging folder
    (whatever a failed run left in either is removed first)."""
    partial = out.with_name(out.name + ".partial")
    calib_tmp = out.with_name(f".{out.name}.calibration.partial")
    for d in (partial, calib_tmp):
        if d.exists():
            shutil.rmtree(d)
    for sub in ["radar", "velodyne_left", "velodyne_right", *calib.CAMERA_RIG, "gps", "vo", "gt"]:
        (partial / sub).mkdir(parents=True, exist_ok=True)
        if sub not in ("gps", "vo", "gt"):
            (partial / "sim" / sub).mkdir(parents=True, exist_ok=True)
    (partial / "sim" / "radar_visible").mkdir(parents=True, exist_ok=True)
    (partial / "sim" / "radar_visible_beam").mkdir(parents=True, exist_ok=True)
    return partial, calib_tmp


def _frame_tasks(sched: dict[str, np.ndarray], chunk: int = 12) -> list[tuple[str, list[int]]]:
    """The frames as (sensor, up to ``chunk`` start times) tasks, sensors interleaved over time."""
    tasks = []
    for sensor, starts in sched.items():
        for i in range(0, len(starts), chunk):
            tasks.append((sensor, [int(t) for t in starts[i:i + chunk]]))
    tasks.sort(key=lambda tk: tk[1][0])
    return tasks


def _write_frames(sched: dict[str, np.ndarray], args: tuple, workers: int, desc: str,
                  progress: bool) -> dict[str, list[int]]:
    """Simulate and write every frame (``args`` as _setup takes them), in ``workers``
    processes or, for one, in this one; returns each sensor's file timestamps."""
    names: dict[str, list[int]] = {s: [] for s in sched}
    from tqdm import tqdm
    bar = tqdm(total=sum(len(s) for s in sched.values()), desc=desc, unit="frame", disable=not progress)
    try:
        if workers > 1:
            with ProcessPoolExecutor(max_workers=workers, initializer=_setup, initargs=args) as pool:
                for sensor, got in pool.map(_run, _frame_tasks(sched)):
                    names[sensor] += got
                    bar.update(len(got))
        else:
            _setup(*args)
            for task in _frame_tasks(sched):
                sensor, got = _run(task)
                names[sensor] += got
                bar.update(len(got))
    finally:
        bar.close()
    return names


def _write_poses(partial: Path, route: Route, names: dict[str, list[int]], seconds: float, seed: int) -> None:
    """The timestamps files, INS, VO and radar odometry, and the exact trajectory (sim/)."""
    for sensor, ts in names.items():
        stem = "stereo" if sensor == "stereo/centre" else sensor
        write_timestamps(partial / f"{stem}.timestamps", np.sort(np.array(ts, dtype=np.int64)))
    t_pose = np.arange(T0_US, T0_US + SENSOR_DELAY_US + int(seconds * 1e6) + 500_000, INS_PERIOD_US, dtype=np.int64)
    write_ins(partial / "gps" / "ins.csv", poses.ins_columns(route, t_pose, calib.T_vehicle_sensor("ins"), seed))
    write_vo(partial / "vo" / "vo.csv", poses.vo_columns(route, np.sort(np.array(names["stereo/centre"])), seed))
    write_radar_odometry(partial / "gt" / "radar_odometry.csv",
                         poses.radar_odometry_columns(route, np.sort(np.array(names["radar"])),
                                                      calib.T_vehicle_sensor("radar")))
    t_traj = np.arange(T0_US, t_pose[-1] + 1, TRAJECTORY_PERIOD_US, dtype=np.int64)
    poses.write_trajectory(partial / "sim" / "trajectory.csv", route, t_traj)


def _drive_info(preset: str, p: Preset, seconds: float, seed: int, lidar_png: bool) -> dict:
    """sim/info.json: how the drive was made and what its files mean."""
    return {
        "preset": preset, "seed": seed, "seconds": seconds, "t0_us": T0_US,
        "camera_scale": p.camera_scale,
        "camera_sizes": {cam: list(_camera_size(cam, p.camera_scale)) for cam in calib.CAMERA_RIG},
        "rates_hz": {"radar": 1e6 / radar.SCAN_PERIOD_US, "velodyne": 1e6 / lidar.PERIOD_US,
                     **{cam: calib.CAMERA_RIG[cam][5] for cam in calib.CAMERA_RIG}, "ins": 50.0},
        "world_frame": ("NED, the frame of sim/world.json and sim/trajectory.csv; gps/ins.csv "
                        "northing/easting = utm_origin + world (x, y), down = world z"),
        "utm_origin": list(poses.utm_origin(seed)), "utm_zone": poses.UTM_ZONE,
        "camera_height_m": CAMERA_HEIGHT_M,
        "radar": {"row_time": f"row i at row-0 time + {radar.AZ_STEP_US} * i us; file name = row 0",
                  "beam_az_deg": radar.BEAM_AZ_DEG, "beam_el_half_deg": radar_power.BEAM_EL_HALF_DEG},
        "radar_truth": ("sim/radar/<ts>.png: class of the object whose footprint contains the cell "
                        "centre on the beam-centre ray at that azimuth's time and pose (occupancy, any "
                        "height, not only the first surface), else 0 Empty; overlaps: "
                        "Pedestrian > Bike-like > Vehicle > Pole-like > Construction > Vegetation"),
        "radar_visible_truth": {
            "file": "sim/radar_visible/<ts>.png, uint8 (400, 3768), same names as sim/radar",
            "ray": "the beam-centre ray at that azimuth's time and pose (the one of radar_truth)",
            "seen": (f"an object with a radar class (1..6) whose elevation gain exp(-0.5 (gap / "
                     f"sigma_el)^2) >= {radar.VISIBLE_MIN_GAIN}; objects below or above the beam "
                     f"neither label nor block"),
            "rule": (f"cells with centre before the first seen surface s_in: 0 Empty; centre in "
                     f"[s_in, s_in + {radar.VISIBLE_DEPTH_M} m]: that object's class; beyond: 255 "
                     f"hidden; no seen object: Empty to the last bin. The first seen object ends "
                     f"visibility whatever its transmission (poles, trees too); equal s_in: the "
                     f"radar_truth overlap order"),
            "visible_depth_m": radar.VISIBLE_DEPTH_M, "min_elevation_gain": radar.VISIBLE_MIN_GAIN,
        },
        "radar_visible_beam_truth": {
            "file": "sim/radar_visible_beam/<ts>.png, uint8 (400, 3768), same names as sim/radar",
            "ray": (f"all {len(radar.SUB_RAYS)} sub-rays of the {radar.BEAM_AZ_DEG} deg beam at that "
                    f"azimuth's time and pose (offsets {[round(float(np.degrees(o)), 3) for o in radar.SUB_RAYS]} "
                    f"deg, weights {[round(float(w), 4) for w in radar.SUB_WEIGHTS]}), whose echoes "
                    f"the radar scan sums"),
            "seen": "as radar_visible_truth, per sub-ray",
            "rule": ("per sub-ray the radar_visible_truth rule (Empty before its first seen surface, "
                     "that class for visible_depth_m, hidden beyond); per cell: the class of a "
                     "sub-ray that sees an object there (several: the sub-ray of the highest weight, "
                     "equal weights by the radar_truth overlap order), else 0 Empty if any sub-ray "
                     "is Empty there, else 255 hidden"),
            "visible_depth_m": radar.VISIBLE_DEPTH_M, "min_elevation_gain": radar.VISIBLE_MIN_GAIN,
        },
        "velodyne": {"timestamp": "file name = time of the middle firing (column N // 2); raw .png "
                                  "columns carry each firing's time",
                     "firings_per_revolution": lidar.FIRINGS, "period_us": lidar.PERIOD_US,
                     "first_azimuth_rad": VELODYNE_AZ0,
                     "firing_time": "first firing + round(i * period_us / firings_per_revolution)",
                     "motion_compensated": False,
                     "order": "laser-major, like the real .bin files",
                     "no_return": "sky, beyond 100 m, dropouts, rays hitting the ego car's body"},
        "cameras": {"model": "pinhole, real intrinsics (scaled by camera_scale); models/<model>_distortion_lut.bin is the identity table",
                    "pixel_centres": "pixel (row i, column j) shows u = j, v = i",
                    "labels": "sim/<camera>/<ts>.png Cityscapes trainIds, 255 never used"},
        "vo": {"noise_sigma_xyz_rpy": list(poses.VO_NOISE)},
        "radar_odometry": "exact relative radar-frame poses between consecutive scans' row-0 times",
        "lidar_png": bool(lidar_png),
    }


def simulate(out: str | os.PathLike, preset: str = "default", seconds: float | None = None, seed: int = 0,
             lidar_png: bool = False, progress: bool = True, workers: int | None = None) -> Path:
    """Write a complete synthetic drive at `out` (RobotCar layout + sim/ ground truth) and its
    calibration (extrinsics/, models/) in out's parent. Returns the sequence directory."""
    p, seconds, workers = resolve_args(preset, seconds, workers)
    if not png.REFERENCE:
        png.isal_zlib()                    # MissingIsal here, not in a worker
    out, seed = Path(out), int(seed)
    sched = schedule(seconds)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial, calib_tmp = _make_folders(out)
    args = (seed, seconds, p.camera_scale, str(partial), bool(lidar_png))
    names = _write_frames(sched, args, workers, f"simulate {out.name}", progress)
    route, world = (_CTX["route"], _CTX["world"]) if workers <= 1 else build_scene(seed, seconds)
    _write_poses(partial, route, names, seconds, seed)
    world.to_json(partial / "sim" / "world.json")
    info = _drive_info(preset, p, seconds, seed, lidar_png)
    (partial / "sim" / "info.json").write_text(json.dumps(info, indent=1))
    _write_calibration(calib_tmp, p.camera_scale)
    _install_calibration(calib_tmp, out.parent)
    if out.exists():
        shutil.rmtree(out)
    os.replace(partial, out)
    return out
