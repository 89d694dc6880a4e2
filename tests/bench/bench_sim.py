"""Simulator speed: the `small` preset end to end (what the tests build), one frame of each
sensor at full resolution, and with RSS_BENCH_FULL=1 the `default` 40 s drive. Baselines: the
bare cost of writing the same output (copying the finished drive; saving the frame with the
pipeline.robotcar writer), measured in the same run."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from common import Row, median_time


def run() -> list[Row]:
    from pipeline.robotcar import RadarScan, save_bayer_image, save_radar, save_velodyne_bin
    from pipeline.robotcar.radar import encode_radar
    from pipeline.seeding import rng_for
    from pipeline.sim import calib, camera, lidar, look, radar
    from pipeline.sim.drive import PNG_BAYER, PNG_LABEL, PNG_RADAR_POWER, T0_US, _write_png, build_scene, simulate

    rows: list[Row] = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    try:
        n = [0]

        def small() -> None:
            n[0] += 1
            simulate(tmp / f"s{n[0]}" / "sim-small", preset="small", seed=0, progress=False)

        t_small = median_time(small, repeat=3, warmup=0)
        src = tmp / "s1"
        t_copy = median_time(lambda: shutil.copytree(src, tmp / f"copy{time.perf_counter_ns()}"), repeat=3, warmup=0)
        rows.append(Row("sim", "small preset, 3.5 s drive, 1 process", t_small, "s/drive",
                        "copy of the finished drive", t_copy, "<= 15 s"))

        route, world = build_scene(0, 40.0)
        t = T0_US + 5_000_000
        T_vr = calib.T_vehicle_sensor("radar")
        ts, enc, power, _, _, _ = radar.simulate_scan(world, route, T_vr, t, rng_for(0, "b"))
        scan = RadarScan(timestamps=ts, encoder=enc, valid=np.ones(400, bool), power=power)
        rows.append(Row("sim", "radar scan (400 x 3768) + truth", 1e3 * median_time(
            lambda: radar.simulate_scan(world, route, T_vr, t, rng_for(0, "b")), repeat=5), "ms/scan",
            "save_radar of the scan", 1e3 * median_time(lambda: save_radar(tmp / "r.png", scan, compression=1), repeat=5)))
        raw = encode_radar(scan)
        rows.append(Row("sim", "radar power PNG as the drive writes it (pipeline.sim.png, ISA-L)", 1e3 * median_time(
            lambda: _write_png(tmp / "p.png", raw, PNG_RADAR_POWER), repeat=5), "ms/scan",
            "cv2.imencode, the RSS_ISAL=0 reference", 1e3 * median_time(
                lambda: _write_png(tmp / "p.png", raw, PNG_RADAR_POWER, reference=True), repeat=5)))
        T_vl = calib.T_vehicle_sensor("velodyne_left")
        sc = lidar.simulate_scan(world, route, T_vl, t, np.pi, rng_for(0, "b"))
        pts, inten, _ = lidar.points_from_raw(sc.ranges, sc.azimuth, sc.intensity, sc.label)
        rows.append(Row("sim", "velodyne scan (1085 x 32 firings)", 1e3 * median_time(
            lambda: lidar.simulate_scan(world, route, T_vl, t, np.pi, rng_for(0, "b")), repeat=7), "ms/scan",
            "save_velodyne_bin of the scan", 1e3 * median_time(lambda: save_velodyne_bin(tmp / "v.bin", pts, inten), repeat=7)))
        for cam_dir in ("stereo/centre", "mono_left"):
            model, pattern, stem, w, h, _ = calib.CAMERA_RIG[cam_dir]
            pin = camera.Pinhole(*calib.camera_intrinsics(model, 1.0), w, h)
            T_wc = route.poses(np.array([t]))[0] @ calib.T_vehicle_sensor(stem)
            _, rgb = camera.render(world, T_wc, t, pin)
            rows.append(Row("sim", f"{cam_dir} frame {w}x{h} (label + colour)", 1e3 * median_time(
                lambda: camera.render(world, T_wc, t, pin), repeat=5), "ms/frame",
                "save_bayer_image of the frame", 1e3 * median_time(lambda: save_bayer_image(tmp / "c.png", rgb, pattern), repeat=5)))

            def drive_frame() -> None:                  # what drive.py does per camera frame
                frame = camera.render_code(world, T_wc, t, pin)
                _write_png(tmp / "b.png", camera.bayer_from_code(frame, pattern, look.sensor_noise(0, cam_dir, t)), PNG_BAYER)
                _write_png(tmp / "l.png", camera.label_from_code(frame), PNG_LABEL)

            def head_frame() -> None:                   # the same before render_code / unfiltered PNGs
                label, rgb = camera.render(world, T_wc, t, pin)
                save_bayer_image(tmp / "b.png", rgb, pattern)
                _write_png(tmp / "l.png", label, PNG_LABEL, reference=True)

            t_head = median_time(head_frame, repeat=5)
            rows.append(Row("sim", f"{cam_dir} frame as the drive writes it (code image, Bayer + label PNGs)",
                            1e3 * median_time(drive_frame, repeat=5), "ms/frame",
                            "render + save_bayer_image + label PNG", 1e3 * t_head))

        if os.environ.get("RSS_BENCH_FULL") == "1":
            t0 = time.perf_counter()
            c0 = os.times()
            simulate(tmp / "full" / "sim-default", preset="default", seed=0, progress=False)
            wall = time.perf_counter() - t0
            c1 = os.times()
            cpu = (c1.user + c1.children_user + c1.system + c1.children_system) - (c0.user + c0.children_user + c0.system + c0.children_system)
            size = sum(p.stat().st_size for p in (tmp / "full").rglob("*") if p.is_file()) / 1e6
            load = os.getloadavg()[0]
            rows.append(Row("sim", f"default preset, 40 s drive, 2 processes ({size:.0f} MB, load {load:.1f})",
                            wall, "s/drive", "CPU seconds of the same run", cpu, "<= 180 s"))
            rows.append(Row("sim", f"default preset, drive-seconds per CPU second ({size / 40.0 * 60:.0f} MB per drive-minute)",
                            40.0 / cpu, "drive-s/CPU-s", None, None, ">= 1.5"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows
