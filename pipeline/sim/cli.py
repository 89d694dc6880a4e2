"""``python -m pipeline simulate --out DIR [--seconds S] [--seed N] [--preset P] [--lidar-png]``."""

from __future__ import annotations

import argparse
import time


def main(argv: list[str] | None = None) -> int:
    from pipeline.sim.drive import PRESETS, resolve_args, simulate

    ap = argparse.ArgumentParser(prog="python -m pipeline simulate",
                                 description="write a synthetic drive in the Oxford Radar RobotCar layout, "
                                             "with ground truth under <out>/sim/ and calibration beside it")
    ap.add_argument("--out", required=True, help="sequence directory to write (e.g. data/raw/sim-default)")
    ap.add_argument("--preset", default="default", choices=sorted(PRESETS))
    ap.add_argument("--seconds", type=float, default=None, help="drive length (default: the preset's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lidar-png", action="store_true", help="also write raw velodyne .png scans")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: the preset's)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    try:
        resolve_args(a.preset, a.seconds, a.workers)
    except ValueError as err:                     # impossible arguments (too short a drive...)
        ap.error(str(err))
    t0 = time.perf_counter()
    seq = simulate(a.out, preset=a.preset, seconds=a.seconds, seed=a.seed, lidar_png=a.lidar_png,
                   progress=not a.quiet, workers=a.workers)
    print(f"wrote {seq} in {time.perf_counter() - t0:.1f} s")
    return 0
