"""The ``dataset.simulate`` drives of a config, one task per drive on the cluster that then
runs the stages (``run`` does this first; ``simulate --config`` does only this)."""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pipeline.config import Config
from pipeline.engine.preflight import work_lock
from pipeline.engine.report import MAX_FAILURES_SHOWN


@dataclass(frozen=True)
class DriveJob:
    """One ``dataset.simulate`` drive: a task of its own on the cluster."""
    seed: int
    out: str
    preset: str
    seconds: float | None


def simulate_drive(job: DriveJob) -> dict:
    """Write one synthetic drive in this (worker) process; a result, never an exception. The
    simulator writes ``<out>.partial`` and renames it when complete, so a failed or killed task
    leaves no half drive; the same seed gives the same bytes whichever worker runs it."""
    t0 = time.perf_counter()
    try:
        from pipeline.sim.drive import simulate

        simulate(job.out, preset=job.preset, seconds=job.seconds, seed=job.seed, workers=1, progress=False)
    except Exception as err:
        return {"status": "failed", "error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc(),
                "duration_s": time.perf_counter() - t0}
    return {"status": "done", "duration_s": time.perf_counter() - t0}


def describe_drives(config: Config, verb: str = "to simulate") -> list[str]:
    """One line on the ``dataset.simulate`` drives still missing (none: no line)."""
    todo = config.drives_to_simulate()
    sim = config.dataset.simulate
    if not todo or sim is None:
        return []
    names = ", ".join(d.name for _, d in todo[:4]) + (", ..." if len(todo) > 4 else "")
    seconds = f"{sim.seconds:g} s" if sim.seconds is not None else "the preset's length"
    return [f"simulate: {len(todo)} of {len(config.simulated)} drives {verb} ({names}; preset {sim.preset}, "
            f"{seconds}) into {sim.root}"]


def simulate_drives(config: Config, ex: Any, *, progress: bool = True, out: Callable[[str], None] = print) -> int:
    """Simulate every missing ``dataset.simulate`` drive of ``config`` on executor ``ex`` (one
    task per drive, on the cluster that then runs the stages); returns how many failed (each
    reported by name; it left only ``<drive>.partial``, which the next run starts again)."""
    todo = config.drives_to_simulate()
    sim = config.dataset.simulate
    if not todo or sim is None:
        return 0
    for line in describe_drives(config):
        out(line)
    jobs = [DriveJob(seed=s, out=str(d), preset=sim.preset, seconds=sim.seconds) for s, d in todo]
    from tqdm import tqdm
    failed: list[tuple[DriveJob, dict]] = []
    # two simulations of one drive would share (and delete) its <drive>.partial
    with work_lock(sim.root, "another process is simulating drives here"):
        todo = config.drives_to_simulate()     # what the lock holder before us left to do
        jobs = [j for j in jobs if Path(j.out) in {d for _, d in todo}]
        bar = tqdm(total=len(jobs), desc=f"{'simulate':<12}", unit="drive", disable=not progress,
                   dynamic_ncols=True)
        try:
            _simulate_jobs(ex, jobs, failed, bar)
        finally:
            bar.close()
    if failed:
        out(f"FAILED: simulate: {len(failed)} of {len(jobs)} drives")
        for job, res in sorted(failed, key=lambda f: f[0].seed)[:MAX_FAILURES_SHOWN]:
            where = _last_frame(res.get("traceback", ""))
            out(f"  {job.out} (seed {job.seed}): {res['error']}" + (f" ({where})" if where else ""))
        if len(failed) > MAX_FAILURES_SHOWN:
            out(f"  ... and {len(failed) - MAX_FAILURES_SHOWN} more")
        out("a failed drive leaves only <drive>.partial; the next run simulates it again "
            "(the stages run once every drive is there)")
    return len(failed)


def _simulate_jobs(ex: Any, jobs: list[DriveJob], failed: list, bar: Any) -> None:
    for i, res in ex.each(simulate_drive, jobs, names=[f"simulate-{Path(j.out).name}" for j in jobs]):
        if isinstance(res, BaseException):   # the task itself died (worker killed, out of memory)
            res = {"status": "failed", "error": f"task lost: {type(res).__name__}: {res}", "traceback": ""}
        if res["status"] != "done":
            failed.append((jobs[i], res))
            bar.set_postfix_str(f"{len(failed)} failed", refresh=False)
        bar.update()


def _last_frame(tb: str) -> str:
    """``file:line in function`` of a traceback's innermost frame ('' if none)."""
    frames = [ln.strip() for ln in tb.splitlines() if ln.strip().startswith('File "')]
    if not frames:
        return ""
    parts = frames[-1].split('"')
    rest = parts[2] if len(parts) > 2 else ""
    line = rest.split("line", 1)[-1].split(",")[0].strip()
    func = rest.split(" in ", 1)[-1].strip() if " in " in rest else ""
    return f"at {parts[1]}:{line}" + (f" in {func}" if func else "")


def simulate_config(path: str, *, scheduler: str = "local", workers: int | None = None,
                    progress: bool = True) -> int:
    """``python -m pipeline simulate --config <path>``: the missing ``dataset.simulate`` drives
    of that config, one task per drive on ``scheduler``; the exit code (1: a drive failed)."""
    from pipeline.config import load_config
    from pipeline.engine.scheduler import open_executor
    from pipeline.errors import PipelineError

    cfg = load_config(path)
    if cfg.dataset.simulate is None:
        raise PipelineError(f"{path}: no dataset.simulate section: nothing to simulate")
    todo = cfg.drives_to_simulate()
    if not todo:
        print(f"all {len(cfg.simulated)} drives of {path} are there ({cfg.dataset.simulate.root})")
        return 0
    t0 = time.perf_counter()
    with open_executor(scheduler, workers) as ex:
        n_bad = simulate_drives(cfg, ex, progress=progress)
    if n_bad:
        return 1
    print(f"wrote {len(todo)} drives into {cfg.dataset.simulate.root} in {time.perf_counter() - t0:.1f} s")
    return 0
