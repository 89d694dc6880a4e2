"""Scale toy stage 3 (like accumulate): one item a radar scan on every fus item of the scans
within ``half_window`` scans of it (29: ~145 deps, each fus item in ~59 windows)."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.stage_api import Item, PlanContext, RunContext
from tests.toy_stages.scale import by_sequence, radar_file, scan_of, scan_times, write_trivial

NAME = "acc"
OUTPUT_EXT = ".bin"
UPSTREAM = ("fus",)
PLAN_PER_SEQUENCE = True


@dataclass(frozen=True)
class Params:
    half_window: int = 29


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    fus = by_sequence(ctx.upstream["fus"])
    items = []
    h = int(params.half_window)
    for seq in ctx.sequences:
        scans: dict[int, list[tuple[str, str]]] = {}
        for it in fus.get(seq.name, []):
            scans.setdefault(scan_of(it.key), []).append(("fus", it.key))
        times = scan_times(seq)
        for i, t in enumerate(times):
            deps = tuple(d for s in range(max(0, i - h), min(len(times), i + h + 1)) for d in scans.get(s, ()))
            items.append(Item(key=f"{seq.name}/radar/{i}", inputs=(radar_file(seq, t),), deps=deps,
                              meta={"t": t}))
    return items


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    return write_trivial(item, ctx)
