"""``python -m pipeline run | status | dag | simulate``: argument parsing only; the work is in
runner, plan, report and simulate (``simulate``'s flags are pipeline.sim.cli's)."""

from __future__ import annotations

import argparse
import json
import sys

from pipeline.config import load_config
from pipeline.errors import PipelineError


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def run_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline run",
                                 description="Run the stages of stages.yaml on Dask (in bounded chunks) and write shards.")
    ap.add_argument("--config", default="stages.yaml")
    ap.add_argument("--stages", type=_csv, default=None, help="comma-separated stages to run (default: all)")
    ap.add_argument("--force", action="append", default=[], metavar="STAGE",
                    help="rerun every item of STAGE (and so everything downstream); repeatable")
    ap.add_argument("--dry-run", action="store_true", help="say per stage what would run and why")
    ap.add_argument("--scheduler", default="local", help="local | synchronous | tcp://host:port")
    ap.add_argument("--workers", type=int, default=None, help="local cluster worker processes (default: cores)")
    ap.add_argument("--batch", type=int, default=None,
                    help="items per Dask task (default: per stage, up to 8 consecutive items while "
                         "every worker keeps at least 4 tasks of the stage; 1 = one task per item)")
    ap.add_argument("--chunk-items", type=int, default=None, metavar="N",
                    help="items per submitted chunk (default 16384; 0: plan everything first, then one graph)")
    ap.add_argument("--max-tasks", type=int, default=None, metavar="N",
                    help="tasks in the scheduler at once (default 20000)")
    ap.add_argument("--no-remote", action="store_true", help="do not pull a matching dataset from remote.url")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    ap.add_argument("--verify", action="store_true",
                    help="before calling the dataset up to date, check every shard's sha256 too (not only its size)")
    args = ap.parse_args(argv)
    from pipeline.engine.feed import CHUNK_ITEMS, MAX_TASKS
    from pipeline.engine.runner import run_pipeline

    cfg = load_config(args.config)
    chunk = CHUNK_ITEMS if args.chunk_items is None else args.chunk_items
    max_tasks = MAX_TASKS if args.max_tasks is None else args.max_tasks
    if chunk < 0 or max_tasks < 1:
        raise PipelineError("--chunk-items: expected 0 or more; --max-tasks: expected at least 1")
    return run_pipeline(cfg, stages=args.stages, force=tuple(s for f in args.force for s in _csv(f)),
                        dry_run=args.dry_run, scheduler=args.scheduler, workers=args.workers,
                        remote=not args.no_remote, batch=args.batch, verify=args.verify,
                        progress=not args.no_progress and sys.stderr.isatty(),
                        chunk_items=chunk, max_tasks=max_tasks)


def status_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline status",
                                 description="Per stage: items done, stale, failed, skipped, missing (and why).")
    ap.add_argument("--config", default="stages.yaml")
    ap.add_argument("--json", action="store_true", help="machine-readable output")
    ap.add_argument("--verify", action="store_true", help="check the dataset's shards by sha256 too (not only size)")
    args = ap.parse_args(argv)
    from pipeline.engine.plan import pieces_of
    from pipeline.engine.report import status_lines, status_of
    from pipeline.engine.simulate import describe_drives

    def status(c):   # planned and counted one piece (sequence) at a time
        return status_of(c, c.stage_names, (p for p, *_ in pieces_of(c)), verify=args.verify)

    cfg = load_config(args.config)
    todo = [d for _, d in cfg.drives_to_simulate()]
    head = describe_drives(cfg)
    if todo:  # plan the drives already there; the others are "to simulate"
        have = cfg.without_sequences(todo)
        if have.sequences:
            st = status(have)
            head.append(f"(stages and dataset below: the {len(have.sequences)} sequences there so far)")
        else:
            st = {"config": str(cfg.path), "work": str(cfg.work_dir), "stages": {}}
            head.append("stages: planned once the drives exist (`python -m pipeline run` simulates them first; "
                        f"`python -m pipeline simulate --config {args.config}` only simulates)")
        st["to_simulate"] = [str(d) for d in todo]
    else:
        st = status(cfg)
    if args.json:
        print(json.dumps(st, indent=2))
    else:
        print("\n".join(head + (status_lines(st) if st["stages"] else [])))
    return 0


def dag_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline dag", description="Print the stage graph (mermaid).")
    ap.add_argument("--config", default="stages.yaml")
    ap.add_argument("--no-counts", action="store_true", help="do not plan (no item counts)")
    args = ap.parse_args(argv)
    from pipeline.engine.report import mermaid

    cfg = load_config(args.config, check_paths=False)
    stages = cfg.stage_names
    upstream = {s: tuple(cfg.stage_module(s).UPSTREAM) for s in stages}
    counts = None
    todo = cfg.drives_to_simulate()
    if todo and not args.no_counts:
        print(f"(no item counts: {len(todo)} of {len(cfg.simulated)} drives to simulate)", file=sys.stderr)
    if not args.no_counts and all(p.is_dir() for p in cfg.sequences):
        from pipeline.engine.plan import pieces_of
        try:
            counts = dict.fromkeys(stages, 0)
            for piece, *_ in pieces_of(cfg):
                for s in piece.stages:
                    counts[s] += len(piece.items[s])
        except PipelineError as err:
            counts = None
            print(f"(no item counts: {err})", file=sys.stderr)
    print(mermaid(stages, upstream, counts))
    return 0


def simulate_main(argv: list[str]) -> int:
    """``python -m pipeline simulate``: one drive (``--out``, pipeline.sim.cli), or the missing
    drives of a config (``--config``) on the engine's cluster."""
    from pipeline.engine.simulate import simulate_config
    from pipeline.sim.cli import main

    return main(argv, from_config=lambda a: simulate_config(a.config, scheduler=a.scheduler, workers=a.workers,
                                                            progress=not a.quiet and sys.stderr.isatty()))
