"""``python -m pipeline simulate --out DIR [--seconds S] [--seed N] [--preset P] [--lidar-png]``,
or ``python -m pipeline simulate --config stages.town.yaml``: the config's ``dataset.simulate``
drives that are missing, one task per drive on a Dask cluster (what ``run`` does first)."""

from __future__ import annotations

import argparse
import sys
import time


def main(argv: list[str] | None = None) -> int:
    from pipeline.sim.drive import PRESETS, resolve_args, simulate

    ap = argparse.ArgumentParser(prog="python -m pipeline simulate",
                                 description="write a synthetic drive in the Oxford Radar RobotCar layout, "
                                             "with ground truth under <out>/sim/ and calibration beside it; "
                                             "or (--config) every missing drive of a config's dataset.simulate")
    ap.add_argument("--out", default=None, help="sequence directory to write (e.g. data/raw/sim-default)")
    ap.add_argument("--config", default=None,
                    help="instead of --out: simulate the missing dataset.simulate drives of this config "
                         "(e.g. stages.town.yaml), in parallel, one task per drive")
    ap.add_argument("--scheduler", default="local", help="with --config: local | synchronous | tcp://host:port")
    ap.add_argument("--preset", default="default", choices=sorted(PRESETS))
    ap.add_argument("--seconds", type=float, default=None, help="drive length (default: the preset's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lidar-png", action="store_true", help="also write raw velodyne .png scans")
    ap.add_argument("--workers", type=int, default=None,
                    help="processes (default: the preset's; with --config: cluster workers, default: cores)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    if a.config is not None:
        if a.out is not None:
            ap.error("--out and --config exclude each other (the config names its drives)")
        return _from_config(a)
    if a.out is None:
        ap.error("one of --out or --config is required")
    try:
        resolve_args(a.preset, a.seconds, a.workers)
    except ValueError as err:                     # impossible arguments (too short a drive...)
        ap.error(str(err))
    t0 = time.perf_counter()
    seq = simulate(a.out, preset=a.preset, seconds=a.seconds, seed=a.seed, lidar_png=a.lidar_png,
                   progress=not a.quiet, workers=a.workers)
    print(f"wrote {seq} in {time.perf_counter() - t0:.1f} s")
    return 0


def _from_config(a: argparse.Namespace) -> int:
    from pipeline.config import load_config
    from pipeline.engine.runner import simulate_drives
    from pipeline.engine.scheduler import open_executor
    from pipeline.errors import PipelineError

    cfg = load_config(a.config)
    if cfg.dataset.simulate is None:
        raise PipelineError(f"{a.config}: no dataset.simulate section: nothing to simulate")
    todo = cfg.drives_to_simulate()
    if not todo:
        print(f"all {len(cfg.simulated)} drives of {a.config} are there ({cfg.dataset.simulate.root})")
        return 0
    t0 = time.perf_counter()
    with open_executor(a.scheduler, a.workers) as ex:
        n_bad = simulate_drives(cfg, ex, progress=not a.quiet and sys.stderr.isatty())
    if n_bad:
        return 1
    print(f"wrote {len(todo)} drives into {cfg.dataset.simulate.root} in {time.perf_counter() - t0:.1f} s")
    return 0
