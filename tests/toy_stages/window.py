"""Toy stage 2: per source item, the sum of the source arrays in a window around it (like
accumulate: depends on several upstream items)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.stage_api import Item, PlanContext, RunContext

NAME = "window"
OUTPUT_EXT = ".npz"
UPSTREAM = ("source",)
PLAN_PER_SEQUENCE = True        # plan(one sequence) = that sequence's items of plan(all)


@dataclass(frozen=True)
class Params:
    half_width: int = 1
    offset: float = 0.0
    mode: str = "sum"


def validate(params: Params) -> None:
    if params.half_width < 0:
        raise ValueError(f"half_width: must not be negative, got {params.half_width}")
    if params.mode not in ("sum", "mean"):
        raise ValueError(f"mode: expected sum or mean, got {params.mode!r}")


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    by_seq: dict[str, list[Item]] = {}
    for it in ctx.upstream["source"]:
        by_seq.setdefault(it.sequence, []).append(it)
    items = []
    for seq, src in by_seq.items():
        for i, it in enumerate(src):
            lo, hi = max(0, i - params.half_width), min(len(src), i + params.half_width + 1)
            items.append(Item(key=it.key, deps=tuple(("source", s.key) for s in src[lo:hi]),
                              meta={"t": it.meta["t"]}))
    return items


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    arrays = [np.load(ctx.upstream_output(s, k)) for s, k in item.deps]
    total = np.sum(arrays, axis=0) + params.offset
    if params.mode == "mean":
        total = total / len(arrays)
    with open(ctx.output_path, "wb") as f:
        np.savez(f, total=total, n=np.int64(len(arrays)))
    return {"n": len(arrays)}
