"""Planning at scale (issue 16): ``python -m pipeline run --dry-run`` on 1, 2, 4 and 8 copies
of the default drive, each copy its own sequence (a directory of symlinks to the drive's
sensor folders, so paths, keys and fingerprints differ per copy while the data is shared).
A row per copies count: wall time of the whole command (imports, planning of the four stages,
fingerprints, the report) and the client's peak RSS, medians of RSS_BENCH_PLAN_REPEATS (3)
interleaved runs, after one warm-up that hashes the inputs into the work dir's cache.

RSS_BENCH_PLAN_BASELINE=<tree> runs the same commands from another checkout (e.g. `git
archive <commit>` unpacked) side by side, as the baseline column. Runs only when the default
drive exists at data/raw/sim-default (``make simulate``; or RSS_BENCH_DRIVE=<sequence dir>)
with calibration beside it (or RSS_BENCH_CALIBRATION=<dir>).
"""

from __future__ import annotations

import os
import re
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


def dry_run(tree: Path, config: Path) -> tuple[float, float, int]:
    """(wall s, peak RSS MB, items planned) of one ``run --dry-run`` from ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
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


def run() -> list[Row]:
    if not (DRIVE / "radar.timestamps").exists():
        print(f"bench_plan: no drive at {DRIVE} (make simulate): skipped", file=sys.stderr)
        return []
    baseline = os.environ.get("RSS_BENCH_PLAN_BASELINE")
    trees = {"now": REPO} | ({"baseline": Path(baseline).resolve()} if baseline else {})
    with tempfile.TemporaryDirectory(prefix="bench-plan-") as tmp:
        root = Path(tmp)
        seqs = make_copies(DRIVE, root / "drives", max(COPIES))
        configs = {n: write_config(root / f"copies-{n}.yaml", seqs[:n], root / "work", CALIBRATION) for n in COPIES}
        for tree in trees.values():
            dry_run(tree, configs[max(COPIES)])   # warm-up: hashes every input once (cached by path)
        per_copy = dry_run(REPO, configs[1])[2]
        times = {(t, n): [] for t in trees for n in COPIES}
        mem = {(t, n): [] for t in trees for n in COPIES}
        for _ in range(REPEATS):
            for n in COPIES:
                for t, tree in trees.items():
                    wall, mb, _ = dry_run(tree, configs[n])
                    times[(t, n)].append(wall)
                    mem[(t, n)].append(mb)
    rows = []
    for n in COPIES:
        items = n * per_copy
        med = {t: (statistics.median(times[(t, n)]), statistics.median(mem[(t, n)])) for t in trees}
        base = med.get("baseline")
        rows.append(Row("plan", f"run --dry-run, {n} copies of the default drive ({items} items)", med["now"][0],
                        "s", "baseline tree" if base else None, base[0] if base else None))
        rows.append(Row("plan", f"client peak RSS, {n} copies ({items} items)", med["now"][1], "MB",
                        "baseline tree" if base else None, base[1] if base else None))
    for t in trees:     # the slope: what each further item costs (fixed start-up cost left out)
        lo, hi = (statistics.median(times[(t, n)]) for n in (1, max(COPIES)))
        mlo, mhi = (statistics.median(mem[(t, n)]) for n in (1, max(COPIES)))
        extra = (max(COPIES) - 1) * per_copy
        rows.append(Row("plan", f"per further item, 1 -> {max(COPIES)} copies ({t} tree)",
                        (hi - lo) / extra * 1e3, "ms/item"))
        rows.append(Row("plan", f"client memory per further item, 1 -> {max(COPIES)} copies ({t} tree)",
                        (mhi - mlo) / extra * 1024, "KB/item"))
    return rows


if __name__ == "__main__":
    for r in run():
        print(r)
