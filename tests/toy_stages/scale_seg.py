"""Scale toy stage 1 (like segment): ~6.7 camera items a radar scan, no deps (tests/toy_stages/scale.py)."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.stage_api import Item, PlanContext, RunContext
from tests.toy_stages.scale import SEG_PER_SCAN, per_scan, radar_file, scan_times, write_trivial

NAME = "seg"
OUTPUT_EXT = ".bin"
UPSTREAM: tuple[str, ...] = ()
PLAN_PER_SEQUENCE = True


@dataclass(frozen=True)
class Params:
    pass


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    items = []
    for seq in ctx.sequences:
        for i, t in enumerate(scan_times(seq)):
            inputs = (radar_file(seq, t),)
            for j in range(per_scan(i, SEG_PER_SCAN)):
                items.append(Item(key=f"{seq.name}/cam/{i}_{j}", inputs=inputs, meta={"t": t + j}))
    return items


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    return write_trivial(item, ctx)
