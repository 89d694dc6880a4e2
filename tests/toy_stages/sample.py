"""Toy stage 3: one shard-writer sample (the stack stage's .npz layout) per window item."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext

NAME = "sample"
OUTPUT_EXT = ".npz"
UPSTREAM = ("window",)
PLAN_PER_SEQUENCE = True        # plan(one sequence) = that sequence's items of plan(all)
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class Params:
    width_px: int = 8
    resolution_m: float = 0.5
    split_fractions: dict[str, float] = field(default_factory=lambda: {"train": 0.6, "val": 0.2, "test": 0.2})


def validate(params: Params) -> None:
    if params.width_px < 1:
        raise ValueError(f"width_px: must be at least 1, got {params.width_px}")
    if set(params.split_fractions) - set(SPLITS):
        raise ValueError(f"split_fractions: unknown split in {sorted(params.split_fractions)}")
    if abs(sum(params.split_fractions.values()) - 1.0) > 1e-6:
        raise ValueError(f"split_fractions: must sum to 1, got {sum(params.split_fractions.values()):g}")


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    return [Item(key=it.key, deps=(("window", it.key),), meta={"t": it.meta["t"]}) for it in ctx.upstream["window"]]


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    src = np.load(ctx.upstream_output("window", item.key))["total"]
    rng = rng_for(ctx.seed, NAME, item.key)
    w = params.width_px
    radar = (rng.integers(0, 200, (3, w, w)) + np.abs(src[: w]).sum()).astype(np.uint8)
    label = rng.integers(0, 7, (w, w)).astype(np.uint8)
    names = list(params.split_fractions)
    split = names[int(rng.choice(len(names), p=[params.split_fractions[n] for n in names]))]
    pose = np.eye(4)
    pose[0, 3] = float(src[0])
    with open(ctx.output_path, "wb") as f:
        np.savez(f, radar=radar, label=label, timestamp=np.int64(item.meta["t"]), pose=pose,
                 sequence=np.str_(item.sequence), split=np.str_(split), resolution_m=np.float64(params.resolution_m))
    return {"split": split}
