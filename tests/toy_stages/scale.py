"""Toy stages of the real pipeline's shape, for the scale benchmark (tests/bench/bench_scale.py)
and the streaming tests: per radar scan ~6.7 ``seg`` items (camera images, no deps), 2.5
``fus`` items (LiDAR scans, 4 seg deps each), 1 ``acc`` item (all fus items of the scans
within ``half_window`` scans: ~145 deps, as accumulate's 16 s window) and 1 ``stk`` item
(one acc dep, three radar inputs; from the third scan on). Trivial work: each item writes a
few bytes. The four stage modules are ``scale_seg``, ``scale_fus``, ``scale_acc`` and
``scale_stk``; this module holds what they share and writes the drives."""

from __future__ import annotations

import time
from pathlib import Path

import yaml

from pipeline.stage_api import Item, RunContext

TIMES = "scale.timestamps"       # per sequence: one radar scan time a line
PERIOD_US = 250_000              # 4 Hz, the radar's rate
SEG_PER_SCAN = (67, 10)          # 6.7 camera images a radar scan
FUS_PER_SCAN = (5, 2)            # 2.5 LiDAR scans a radar scan
ITEMS_PER_SCAN = 6.7 + 2.5 + 1 + 1


def per_scan(i: int, ratio: tuple[int, int]) -> int:
    """How many items scan ``i`` has at ``ratio`` (num, den) a scan: the totals stay exact."""
    num, den = ratio
    return (i + 1) * num // den - i * num // den


def scan_times(seq: Path) -> list[int]:
    return [int(x) for x in (Path(seq) / TIMES).read_text().split()]


def radar_file(seq: Path, t: int) -> str:
    return str(Path(seq) / "radar" / f"{t}.bin")


def by_sequence(items: list[Item]) -> dict[str, list[Item]]:
    out: dict[str, list[Item]] = {}
    for it in items:
        out.setdefault(it.sequence, []).append(it)
    return out


def scan_of(key: str) -> int:
    """The scan index an item key carries (``<seq>/<sensor>/<scan>_<j>``)."""
    return int(key.rsplit("/", 1)[1].split("_")[0])


def write_trivial(item: Item, ctx: RunContext) -> dict:
    """The trivial work: the key's bytes as the output; the wall time it started (the
    benchmark's time to the first task)."""
    t0 = time.time()
    ctx.output_path.write_bytes(item.key.encode())
    return {"t": round(t0, 4)}


STAGES = {"seg": "tests.toy_stages.scale_seg", "fus": "tests.toy_stages.scale_fus",
          "acc": "tests.toy_stages.scale_acc", "stk": "tests.toy_stages.scale_stk"}


def scans_for(n_items: int) -> int:
    """Radar scans that make about ``n_items`` items of the four stages."""
    return max(3, round(n_items / ITEMS_PER_SCAN))


def make_scale_project(root: Path, n_scans: int, scans_per_sequence: int, *, half_window: int = 29,
                       shards: str = "null") -> Path:
    """``root/raw/seq-<k>`` drives of ``scans_per_sequence`` radar scans each (``n_scans`` in all;
    one small input file a scan) and ``root/stages.yaml`` with the four scale stages."""
    seqs = []
    left, k = int(n_scans), 0
    while left > 0:
        n = min(left, int(scans_per_sequence))
        seq = root / "raw" / f"seq-{k:03d}"
        (seq / "radar").mkdir(parents=True, exist_ok=True)
        times = [1_600_000_000_000_000 + k * 10**12 + i * PERIOD_US for i in range(n)]
        for t in times:
            (seq / "radar" / f"{t}.bin").write_bytes(t.to_bytes(8, "little"))
        (seq / TIMES).write_text("".join(f"{t}\n" for t in times))
        seqs.append(f"raw/{seq.name}")
        left -= n
        k += 1
    stages = {name: {"module": mod} for name, mod in STAGES.items()}
    stages["acc"]["half_window"] = int(half_window)
    doc = {"dataset": {"name": "scale", "sequences": seqs}, "paths": {"work": "work", "shards": "shards",
                                                                     "runs": "runs"},
           "seed": 1, "stages": stages,
           "shards": {"samples_per_shard": 1000, "compression": "gzip", "compression_level": 1},
           "remote": {"url": None, "reuse": True}}
    path = root / "stages.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path
