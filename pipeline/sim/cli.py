"""``python -m pipeline simulate --out DIR [--seconds S] [--seed N] [--preset P] [--lidar-png]``:
one synthetic drive. The flags of ``python -m pipeline simulate --config stages.town.yaml``
are parsed here too; the engine (``pipeline.engine.simulate``) simulates a config's missing
``dataset.simulate`` drives, one task per drive on a Dask cluster (what ``run`` does first)."""

from __future__ import annotations

import argparse
import time
from typing import Callable


def build_parser() -> argparse.ArgumentParser:
    """Every flag of ``python -m pipeline simulate`` (``--config`` and ``--scheduler`` are
    served by the engine: see ``main``'s ``from_config``)."""
    from pipeline.sim.drive import PRESETS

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
    return ap


def main(argv: list[str] | None = None,
         from_config: Callable[[argparse.Namespace], int] | None = None) -> int:
    """One drive (``--out``); with ``--config``, ``from_config(args)`` simulates the config's
    drives (the engine's ``simulate_main`` passes it: the cluster is the engine's)."""
    from pipeline.sim.drive import resolve_args, simulate

    ap = build_parser()
    a = ap.parse_args(argv)
    if a.config is not None:
        if a.out is not None:
            ap.error("--out and --config exclude each other (the config names its drives)")
        if from_config is None:
            ap.error("--config: run it as `python -m pipeline simulate --config ...` (the engine simulates a config's drives)")
        return from_config(a)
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
