"""Scale toy stage 2 (like fuse): 2.5 LiDAR items a radar scan, each on 4 seg items of its scan."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.stage_api import Item, PlanContext, RunContext
from tests.toy_stages.scale import FUS_PER_SCAN, by_sequence, per_scan, scan_of, write_trivial

NAME = "fus"
OUTPUT_EXT = ".bin"
UPSTREAM = ("seg",)
PLAN_PER_SEQUENCE = True


@dataclass(frozen=True)
class Params:
    cameras: int = 4


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    items = []
    for seq, seg in by_sequence(ctx.upstream["seg"]).items():
        scans: dict[int, list[str]] = {}
        for it in seg:
            scans.setdefault(scan_of(it.key), []).append(it.key)
        for i, keys in scans.items():
            for j in range(per_scan(i, FUS_PER_SCAN)):
                deps = tuple(("seg", keys[(j + c) % len(keys)]) for c in range(min(params.cameras, len(keys))))
                items.append(Item(key=f"{seq}/lidar/{i}_{j}", deps=deps, meta={"scan": i}))
    return items


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    return write_trivial(item, ctx)
