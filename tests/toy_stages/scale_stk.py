"""Scale toy stage 4 (like stack): one sample a radar scan from the third on, on its acc item
and three radar inputs."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.stage_api import Item, PlanContext, RunContext
from tests.toy_stages.scale import by_sequence, radar_file, scan_of, scan_times, write_trivial

NAME = "stk"
OUTPUT_EXT = ".bin"
UPSTREAM = ("acc",)
PLAN_PER_SEQUENCE = True


@dataclass(frozen=True)
class Params:
    scans: int = 3


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    acc = by_sequence(ctx.upstream["acc"])
    items = []
    n = int(params.scans)
    for seq in ctx.sequences:
        times = scan_times(seq)
        for it in acc.get(seq.name, []):
            i = scan_of(it.key)
            if i >= n - 1:
                items.append(Item(key=it.key, deps=(("acc", it.key),),
                                  inputs=tuple(radar_file(seq, times[i - d]) for d in range(n)),
                                  meta={"t": times[i], "split": "train"}))
    return items


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    return write_trivial(item, ctx) | {"split": "train"}
