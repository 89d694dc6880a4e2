"""Stage 1's DeepLabv3+ of our own: ``python -m model.segmenter train|export|evaluate|all
--config stages.deeplab.yaml [--fresh] [--key value ...]``.

- ``train``: simulate the config's ``segmenter.train_seeds`` drives where missing (``workers``
  at a time), cache their camera images as the network sees them (model/segmenter_data.py),
  train (model/segmenter_train.py; a rerun resumes ``<run_dir>/last.pt``, ``--fresh`` starts
  over);
- ``export``: TorchScript of ``last.pt`` to ``segmenter.out`` (what ``stages.segment.checkpoint``
  names), atomically;
- ``evaluate``: score ``segmenter.out`` on the ``heldout_seeds`` drives' images at full size
  through the torchscript backend, beside the oracle backend (model/segmenter_eval.py);
- ``all``: the three, timing each phase into ``<run_dir>/segmenter_timings.json``.

Any ``segmenter.*`` key overrides as ``--key value`` (e.g. ``--steps 50 --drives-root /tmp/d``).
The seeds are reserved: no label dataset uses seeds >= 900 (0 is the default drive, 1..16 the
town), and a config whose ``dataset.simulate`` shares one is refused when it is loaded.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

from model.config import SegmenterConfig

PHASES = ("train", "export", "evaluate", "all")
TIMINGS_JSON = "segmenter_timings.json"


def load_segmenter_config(path: str | Path, overrides: list[str] | None = None) -> tuple[SegmenterConfig, Any]:
    """(stages.yaml's ``segmenter:`` with the command-line overrides, the segment stage's Params),
    both checked by pipeline.config (the label dataset's drives need not exist)."""
    from pipeline.config import load_config, with_overrides

    config = load_config(path, check_paths=False)
    cfg = with_overrides(config.segmenter, overrides or [], "segmenter")
    segment = config.stage_params("segment") if "segment" in config.stage_names else None
    return cfg, segment


def eval_device(cfg: SegmenterConfig) -> str:
    from model.train import pick_device

    return str(pick_device(cfg.device))


def run_train(cfg: SegmenterConfig, *, fresh: bool, progress: bool, timings: dict) -> dict:
    from model import segmenter_data as data
    from model.segmenter_train import train

    drives = timed(timings, "simulate_train_drives",
                   lambda: data.ensure_drives(cfg, cfg.train_seeds, progress=progress))
    frames = data.train_frames(cfg, drives)
    arrays = timed(timings, "cache_images", lambda: data.cached_arrays(cfg, frames, progress=progress))
    return timed(timings, "train", lambda: train(cfg, arrays, fresh=fresh, progress=progress))


def run_evaluate(cfg: SegmenterConfig, segment_params: Any, *, progress: bool, timings: dict) -> dict:
    from model import segmenter_data as data
    from model.segmenter_eval import evaluate, table

    drives = timed(timings, "simulate_heldout_drives",
                   lambda: data.ensure_drives(cfg, cfg.heldout_seeds, progress=progress))
    result = timed(timings, "evaluate", lambda: evaluate(cfg, drives, oracle_params=segment_params,
                                                         device=eval_device(cfg), progress=progress))
    print(table(result))
    print(f"written: {Path(cfg.run_dir) / 'segmenter_eval.md'}, segmenter_eval.json, confusion.png")
    return result


def cpu_seconds() -> float:
    """CPU time (user + system) of this process and of its finished children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def timed(timings: dict, name: str, fn: Callable[[], Any]) -> Any:
    """``fn()``, its wall time added to ``timings[name]`` and its CPU time (this process and
    the simulator's) to ``timings["cpu"][name]`` (seconds; on a shared machine the CPU time
    says what the phase costs, the wall time what it took), both printed."""
    t0, c0 = time.perf_counter(), cpu_seconds()
    out = fn()
    cpu = timings.setdefault("cpu", {})
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
    cpu[name] = cpu.get(name, 0.0) + cpu_seconds() - c0
    print(f"[{name}: {timings[name]:.1f} s wall, {cpu[name]:.1f} s CPU]", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.segmenter", description=__doc__.split("\n")[0],
                                     epilog="Any segmenter.* key of the config overrides as --key value.",
                                     allow_abbrev=False)
    parser.add_argument("phase", choices=PHASES)
    parser.add_argument("--config", default="stages.deeplab.yaml", help="config (default: %(default)s)")
    parser.add_argument("--fresh", action="store_true", help="ignore <run_dir>/last.pt and train from scratch")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args, overrides = parser.parse_known_args(argv)
    cfg, segment_params = load_segmenter_config(args.config, overrides)
    progress, timings, t0, c0 = not args.no_progress, {"cpu": {}}, time.perf_counter(), cpu_seconds()
    if args.phase == "all":      # every drive at once: the held-out ones simulate beside the others
        from model.segmenter_data import ensure_drives
        timed(timings, "simulate", lambda: ensure_drives(cfg, cfg.train_seeds + cfg.heldout_seeds, progress=progress))
    if args.phase in ("train", "all"):
        run_train(cfg, fresh=args.fresh, progress=progress, timings=timings)
    if args.phase in ("export", "all"):
        from model.segmenter_train import export
        timed(timings, "export", lambda: export(cfg))
    if args.phase in ("evaluate", "all"):
        run_evaluate(cfg, segment_params, progress=progress, timings=timings)
    timings["total"] = time.perf_counter() - t0
    timings["cpu"]["total"] = cpu_seconds() - c0
    if args.phase == "all":
        from model.train import save_json
        save_json(Path(cfg.run_dir) / TIMINGS_JSON, timings)
    print("wall time: " + json.dumps({k: round(v, 1) for k, v in timings.items() if k != "cpu"}))
    print("CPU time: " + json.dumps({k: round(v, 1) for k, v in timings["cpu"].items()}))
    return 0


if __name__ == "__main__":
    from pipeline.errors import run_verb
    sys.exit(run_verb(main, sys.argv[1:]))
