"""Planning at scale (issue 16): ``python -m pipeline run --dry-run`` on 1, 2, 4 and 8 copies
of the default drive, each copy its own sequence (a directory of symlinks to the drive's
sensor folders, so paths, keys and fingerprints differ per copy while the data is shared).
A row per copies count: wall time of the whole command (imports, planning of the four stages,
fingerprints, the report) and the client's peak RSS, medians of RSS_BENCH_PLAN_REPEATS (3)
interleaved runs, after one warm-up that hashes the inputs into the work dir's cache. Three
variants of this tree side by side: the plan cache warm (every drive's pieces cached: the
drives unchanged since the last plan), cold (its entries removed before each run: planned and
stored) and off (``RSS_PLAN_CACHE=0``: planned, nothing stored).

RSS_BENCH_PLAN_BASELINE=<tree> runs the same commands from another checkout (e.g. `git
archive <commit>` unpacked) side by side, as the baseline column. Runs only when the default
drive exists at data/raw/sim-default (``make simulate``; or RSS_BENCH_DRIVE=<sequence dir>)
with calibration beside it (or RSS_BENCH_CALIBRATION=<dir>).
"""

from __future__ import annotations

import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

from common import Row  # noqa: E402

DRIVE = Path(os.environ.get("RSS_BENCH_DRIVE", REPO / "data" / "raw" / "sim-default"))
CALIBRATION = Path(os.environ.get("RSS_BENCH_CALIBRATION", DRIVE.parent))
COPIES = (1, 2, 4, 8)
REPEATS = int(os.environ.get("RSS_BENCH_PLAN_REPEATS", 3))


def make_copies(drive: Path, root: Path, n: int) -> list[Path]:
    """``root/copy-1..n``: directories of symlinks to ``drive``'s entries (separate sequences)."""
    out = []
    for i in range(1, n + 1):
        d = root / f"copy-{i}"
        d.mkdir(parents=True, exist_ok=True)
        for entry in drive.iterdir():
            link = d / entry.name
            if not link.exists():
                link.symlink_to(entry.resolve())
        out.append(d)
    return out


def write_config(path: Path, sequences: list[Path], work: Path, calibration: Path) -> Path:
    """stages.yaml with these sequences, this calibration and work dir (every stage as in the repo)."""
    text = (REPO / "stages.yaml").read_text()
    seqs = "".join(f"    - {s}\n" for s in sequences)
    text = text.replace("    - data/raw/sim-default\n", seqs, 1)
    text = text.replace("  calibration: null", f"  calibration: {calibration}", 1)
    for key in ("work", "shards", "runs"):
        text = text.replace(f"  {key}: data/{key}", f"  {key}: {work.parent / key}", 1)
    path.write_text(text)
    return path


def dry_run(tree: Path, config: Path, env: dict[str, str] | None = None) -> tuple[float, float, int]:
    """(wall s, peak RSS MB, items planned) of one ``run --dry-run`` from ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree), **(env or {}))
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "run", "--dry-run", "--config", str(config)],
                            cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    text = proc.stdout.read().decode(errors="replace")    # small: one line per stage
    proc.stdout.close()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"dry run of {config} from {tree} failed:\n{text[-2000:]}")
    items = sum(int(m) for m in re.findall(r"^\w+: \d+ of (\d+) items", text, re.M))
    return wall, usage.ru_maxrss / 1024, items


PLAN_ONLY = """
import sys, time
from pipeline.config import load_config
from pipeline.engine.plan import Planner, check_pose_files, plan_pieces
cfg = load_config(sys.argv[1])
t0 = time.perf_counter()
planner = Planner(cfg)
try:
    check_pose_files(cfg, planner)
except TypeError:                     # a baseline tree from before the plan cache
    check_pose_files(cfg)
n = sum(len(v) for p, *_ in plan_pieces(planner) for v in p.items.values())
print(time.perf_counter() - t0, n)
"""


def plan_only(tree: Path, config: Path, env: dict[str, str] | None = None) -> float:
    """Seconds of planning alone (the pose check, ``Planner`` and every piece, in one process
    after its imports): what the plan cache saves, without the command's fixed costs."""
    env = dict(os.environ, PYTHONPATH=str(tree), **(env or {}))
    out = subprocess.run([sys.executable, "-c", PLAN_ONLY, str(config)], cwd=tree, env=env, check=True,
                         capture_output=True, text=True).stdout.split()
    return float(out[0])


def run() -> list[Row]:
    if not (DRIVE / "radar.timestamps").exists():
        print(f"bench_plan: no drive at {DRIVE} (make simulate): skipped", file=sys.stderr)
        return []
    baseline = os.environ.get("RSS_BENCH_PLAN_BASELINE")
    off = {"RSS_PLAN_CACHE": "0"}
    # name: (tree, environment, remove the plan cache first)
    variants = {"warm": (REPO, {}, False), "cold": (REPO, {}, True), "off": (REPO, off, False)}
    if baseline:
        variants["baseline tree"] = (Path(baseline).resolve(), off, False)
    with tempfile.TemporaryDirectory(prefix="bench-plan-") as tmp:
        root = Path(tmp)
        seqs = make_copies(DRIVE, root / "drives", max(COPIES))
        configs = {n: write_config(root / f"copies-{n}.yaml", seqs[:n], root / "work", CALIBRATION) for n in COPIES}
        cache = root / "work" / ".plancache"
        for tree, env, _ in variants.values():
            dry_run(tree, configs[max(COPIES)], env)   # warm-up: hashes every input once (cached by path)
        per_copy = dry_run(REPO, configs[1])[2]
        times = {(v, n): [] for v in variants for n in COPIES}
        mem = {(v, n): [] for v in variants for n in COPIES}
        planning: dict[tuple[str, int], list[float]] = {}
        for _ in range(REPEATS):
            for n in COPIES:
                for v, (tree, env, cold) in variants.items():
                    if cold:
                        shutil.rmtree(cache, ignore_errors=True)
                    elif v == "warm":
                        dry_run(tree, configs[n], env)        # this config's pieces cached
                    wall, mb, _ = dry_run(tree, configs[n], env)
                    times[(v, n)].append(wall)
                    mem[(v, n)].append(mb)
                    if n in (1, max(COPIES)) and v != "cold":
                        planning.setdefault((v, n), []).append(plan_only(tree, configs[n], env))
    med = {k: statistics.median(v) for k, v in times.items()}
    mmed = {k: statistics.median(v) for k, v in mem.items()}
    base = "baseline tree" if baseline else "off"
    off_label = f"plan cache off{' (baseline tree)' if baseline else ''}"
    rows = []
    for n in COPIES:
        items = n * per_copy
        for v in ("warm", "cold"):
            rows.append(Row("plan", f"run --dry-run, {n} copies ({items} items), plan cache {v}", med[(v, n)], "s",
                            off_label, med[(base, n)]))
        rows.append(Row("plan", f"client peak RSS, {n} copies ({items} items), plan cache warm", mmed[("warm", n)],
                        "MB", off_label, mmed[(base, n)]))
    pmed = {k: statistics.median(v) for k, v in planning.items()}
    extra = (max(COPIES) - 1) * per_copy
    for n in (1, max(COPIES)):
        rows.append(Row("plan", f"planning alone, {n} copies ({n * per_copy} items), plan cache warm",
                        pmed[("warm", n)], "s", off_label, pmed[(base, n)]))
    rows.append(Row("plan", f"planning alone per further item, 1 -> {max(COPIES)} copies, plan cache warm",
                    (pmed[("warm", max(COPIES))] - pmed[("warm", 1)]) / extra * 1e3, "ms/item", off_label,
                    (pmed[(base, max(COPIES))] - pmed[(base, 1)]) / extra * 1e3))
    for v in variants:     # the slope: what each further item costs (fixed start-up cost left out)
        label = v if v == "baseline tree" else f"plan cache {v}"
        rows.append(Row("plan", f"per further item, 1 -> {max(COPIES)} copies ({label})",
                        (med[(v, max(COPIES))] - med[(v, 1)]) / extra * 1e3, "ms/item"))
        rows.append(Row("plan", f"client memory per further item, 1 -> {max(COPIES)} copies ({label})",
                        (mmed[(v, max(COPIES))] - mmed[(v, 1)]) / extra * 1024, "KB/item"))
    return rows


if __name__ == "__main__":
    for r in run():
        print(r)
