"""`make bench`: runs every tests/bench/bench_*.py (or those named on the command line) and
prints one table. Each module defines ``run() -> list[Row]``. Numbers are medians; ratios are
against a baseline measured side by side in the same run (this machine is shared and noisy)."""

from __future__ import annotations

import importlib.util
import sys
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))

from common import Row  # noqa: E402


def load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def fmt(v: float | None) -> str:
    if v is None:
        return ""
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"


def main(argv: list[str]) -> int:
    files = sorted(HERE.glob("bench_*.py"))
    if argv:
        files = [f for f in files if any(a in f.stem for a in argv)]
    rows: list[Row] = []
    failed = 0
    for f in files:
        print(f"running {f.stem} ...", file=sys.stderr, flush=True)
        try:
            rows += load(f).run()
        except Exception:  # a broken benchmark must not hide the others
            failed += 1
            traceback.print_exc()
    head = ("bench", "case", "median", "unit", "baseline", "baseline median", "ratio", "target")
    table = [head]
    for r in rows:
        ratio = (r.value / r.baseline_value) if r.baseline_value else None
        table.append((r.bench, r.case, fmt(r.value), r.unit, r.baseline or "", fmt(r.baseline_value),
                      f"{ratio:.2f}x" if ratio else "", r.target))
    widths = [max(len(str(row[i])) for row in table) for i in range(len(head))]
    for i, row in enumerate(table):
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)))
        if i == 0:
            print("  ".join("-" * w for w in widths))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
