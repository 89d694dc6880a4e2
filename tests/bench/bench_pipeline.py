"""End-to-end pipeline throughput on the default synthetic drive (oracle segmenter, all four
stages, shards written) with the engine's local cluster: radar scans per second, peak memory
per worker, and the per-stage time breakdown (summed item time from the stage manifests).

Runs only when the default drive exists at data/raw/sim-default (``make simulate``; or
RSS_BENCH_DRIVE=<sequence dir>) or with RSS_BENCH_FULL=1 (which simulates it first). Target: >= 4 radar scans/s and < 2 GB per worker
on a 2-core machine. Variants (one Dask task per item instead of the automatic packing, a
single LiDAR, and stage 1 with `make segmenter`'s DeepLab where data/models/deeplab_sim.ts or
RSS_BENCH_SEGMENTER exists) are measured beside the default so the options are numbers, not
guesses; RSS_BENCH_VARIANTS=0 skips them (=only: only them).
RSS_BENCH_REPEATS (default 3) runs every variant that many times, interleaved; the table
shows medians and the slowest run. RSS_BENCH_KEEP=<dir> keeps each variant's work dir and
config there (for evaluate-labels).
"""

from __future__ import annotations

import json
import shutil
import statistics
import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO))

from common import Row  # noqa: E402

DRIVE = Path(os.environ.get("RSS_BENCH_DRIVE", REPO / "data" / "raw" / "sim-default"))
STAGES = ("segment", "fuse", "accumulate", "stack")
# `make segmenter`'s network: where it exists, stage 1 with it is one more variant
SEGMENTER = Path(os.environ.get("RSS_BENCH_SEGMENTER", REPO / "data" / "models" / "deeplab_sim.ts"))


def _ensure_drive() -> bool:
    if (DRIVE / "radar.timestamps").exists():
        return True
    if os.environ.get("RSS_BENCH_FULL") != "1":
        print("bench_pipeline: skipped (no data/raw/sim-default; make simulate or RSS_BENCH_FULL=1)",
              file=sys.stderr)
        return False
    from pipeline.sim.drive import simulate
    simulate(DRIVE, preset="default", seconds=40, seed=0, progress=True)
    return True


def _run_once(tmp: Path, name: str, overrides: dict, batch: int | None = None) -> dict:
    from pipeline.config import load_config
    from pipeline.engine.manifest import StageManifest
    from pipeline.engine.runner import run_pipeline

    shutil.rmtree(tmp / name, ignore_errors=True)   # every run starts from nothing
    raw = yaml.safe_load((REPO / "stages.yaml").read_text())
    raw["dataset"]["sequences"] = [str(DRIVE)]
    raw["dataset"]["name"] = f"bench-{name}"
    raw["paths"] = {"work": str(tmp / name / "work"), "shards": str(tmp / name / "shards"),
                    "runs": str(tmp / name / "runs")}
    raw["remote"]["url"] = None
    for stage, kv in overrides.items():
        raw["stages"][stage].update(kv)
    cfg_path = tmp / f"{name}.yaml"
    cfg_path.write_text(yaml.safe_dump(raw, sort_keys=False))
    cfg = load_config(cfg_path)
    t0 = time.perf_counter()
    lines: list[str] = []
    rc = run_pipeline(cfg, progress=False, out=lines.append, batch=batch)
    if rc != 0:
        print("\n".join(lines[-20:]), file=sys.stderr)
    wall = time.perf_counter() - t0
    per_stage, peak = {}, 0.0
    n_radar = 0
    for s in STAGES:
        recs = StageManifest(cfg.work_dir, s).load()
        per_stage[s] = sum(r.get("duration_s", 0.0) for r in recs.values())
        peak = max([peak] + [float(r.get("info", {}).get("peak_rss_mb", 0.0)) for r in recs.values()])
        if s == "accumulate":
            n_radar = len(recs)
    return {"rc": rc, "wall_s": wall, "per_stage_s": per_stage, "peak_rss_mb": peak, "radar_scans": n_radar}


def run() -> list[Row]:
    if not _ensure_drive():
        return []
    default = "default (2 LiDARs, stride 4)"
    variants = {default: ({}, None)}
    if os.environ.get("RSS_BENCH_VARIANTS", "1") == "only":
        variants = {}
    if os.environ.get("RSS_BENCH_VARIANTS", "1") != "0":
        variants["default, one task per item (--batch 1)"] = ({}, 1)
        variants["1 LiDAR (velodyne_left)"] = ({"segment": {"lidars": ["velodyne_left"]}}, None)
    if SEGMENTER.is_file() and os.environ.get("RSS_BENCH_VARIANTS", "1") != "0":
        variants["DeepLab segmenter (torchscript, 240 x 320)"] = (
            {"segment": {"backend": "torchscript", "checkpoint": str(SEGMENTER), "input_size": [240, 320]}}, None)
    # the machine is shared and its two cores do not always run two processes at full speed:
    # every variant runs RSS_BENCH_REPEATS times, interleaved, and the table shows medians
    repeats = max(1, int(os.environ.get("RSS_BENCH_REPEATS", "3")))
    runs: dict[str, list[dict]] = {name: [] for name in variants}
    keep = os.environ.get("RSS_BENCH_KEEP")          # a directory: keep the work dirs there
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as d:
        root = Path(keep) if keep else Path(d)
        root.mkdir(parents=True, exist_ok=True)
        for _ in range(repeats):
            for name, (over, batch) in variants.items():
                r = _run_once(root, "v" + "".join(ch if ch.isalnum() else "-" for ch in name)[:24], over, batch)
                print(f"{name}: {json.dumps(r)}", file=sys.stderr)
                runs[name].append(r)
    med = statistics.median
    rate = {name: med([r["radar_scans"] / r["wall_s"] for r in rs]) for name, rs in runs.items()}
    rows: list[Row] = []
    for name, rs in runs.items():
        base = (default, rate[default]) if name != default and default in rate else (None, None)
        rows.append(Row("pipeline", f"{name}: end to end (median of {len(rs)})", rate[name], "radar scans/s",
                        *base, target=">= 4"))
        rows.append(Row("pipeline", f"{name}: slowest of {len(rs)}", min(r["radar_scans"] / r["wall_s"] for r in rs),
                        "radar scans/s"))
        rows.append(Row("pipeline", f"{name}: peak RSS per worker", max(r["peak_rss_mb"] for r in rs), "MB",
                        target="< 2048"))
        for s in STAGES:
            rows.append(Row("pipeline", f"{name}: {s} (summed item time)",
                            med([1000 * r["per_stage_s"][s] / max(r["radar_scans"], 1) for r in rs]), "ms/radar scan"))
        bad = [r["rc"] for r in rs if r["rc"] != 0]
        if bad:
            rows.append(Row("pipeline", f"{name}: exit code", bad[0], "rc", target="0"))
    return rows


if __name__ == "__main__":
    for row in run():
        print(row)
