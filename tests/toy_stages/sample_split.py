"""The toy sample stage with its split assigned at plan time, in the meta the way the stack
stage carries it (``split``, ``sequence``, ``timestamps`` newest first), and planned over the
whole dataset at once, like stack: the engine can then write each shard while the graph runs
(``engine.shard_stream``). ``truth_sequences``' samples carry a ``truth`` array; ``fail_keys``
fail; ``lie_keys`` write another split than planned (a plan the samples do not keep)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext
from tests.toy_stages.sample import SPLITS

NAME = "sample"
OUTPUT_EXT = ".npz"
UPSTREAM = ("window",)


@dataclass(frozen=True)
class Params:
    width_px: int = 8
    resolution_m: float = 0.5
    split_fractions: dict[str, float] = field(default_factory=lambda: {"train": 0.5, "val": 0.2, "test": 0.2,
                                                                       "none": 0.1})
    truth_sequences: list[str] = field(default_factory=list)
    fail_keys: list[str] = field(default_factory=list)
    lie_keys: list[str] = field(default_factory=list)
    sleep_s: float = 0.0


def validate(params: Params) -> None:
    if set(params.split_fractions) - set(SPLITS) - {"none"}:
        raise ValueError(f"split_fractions: unknown split in {sorted(params.split_fractions)}")


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    names = list(params.split_fractions)
    p = [params.split_fractions[n] for n in names]
    items = []
    for it in ctx.upstream["window"]:
        split = names[int(rng_for(ctx.seed, "sample-split", it.key).choice(len(names), p=p))]
        items.append(Item(key=it.key, deps=(("window", it.key),),
                          meta={"t": it.meta["t"], "split": split, "sequence": it.sequence,
                                "timestamps": [int(it.meta["t"])]}))
    return items


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    if item.key in params.fail_keys:
        raise ValueError(f"{item.key}: failing as told (fail_keys)")
    if params.sleep_s:
        import time
        time.sleep(params.sleep_s)
    src = np.load(ctx.upstream_output("window", item.key))["total"]
    rng = rng_for(ctx.seed, NAME, item.key)
    w = params.width_px
    radar = (rng.integers(0, 200, (3, w, w)) + np.abs(src[: w]).sum()).astype(np.uint8)
    label = rng.integers(0, 7, (w, w)).astype(np.uint8)
    split = item.meta["split"]
    if item.key in params.lie_keys:
        split = "train" if split != "train" else "val"
    pose = np.eye(4)
    pose[0, 3] = float(src[0])
    extra = {}
    if item.sequence in params.truth_sequences:
        extra["truth"] = rng.integers(0, 7, (w, w)).astype(np.uint8)
    with open(ctx.output_path, "wb") as f:
        np.savez(f, radar=radar, label=label, timestamp=np.int64(item.meta["t"]), pose=pose,
                 sequence=np.str_(item.sequence), split=np.str_(split), resolution_m=np.float64(params.resolution_m),
                 **extra)
    return {"split": split}
