"""Toy stage 1: one item per ``<seq>/toy/<ts>.txt`` file (a number); output = a small array."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError
from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext

NAME = "source"
OUTPUT_EXT = ".npy"
UPSTREAM: tuple[str, ...] = ()
PLAN_PER_SEQUENCE = True        # plan(one sequence) = that sequence's items of plan(all)


@dataclass(frozen=True)
class Params:
    scale: float = 1.0
    size: int = 16                 # values per output array
    sleep_s: float = 0.0           # pretend to work (lets a test kill a run mid-way)
    burn_iters: int = 0            # CPU-bound work per item (benchmark)


def validate(params: Params) -> None:
    if params.size < 1:
        raise ValueError(f"size: must be at least 1, got {params.size}")
    if params.sleep_s < 0:
        raise ValueError(f"sleep_s: must not be negative, got {params.sleep_s}")


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    items = []
    for seq in ctx.sequences:
        for f in sorted((seq / "toy").glob("*.txt"), key=lambda p: int(p.stem)):
            items.append(Item(key=f"{seq.name}/toy/{f.stem}", inputs=(str(f),), 
                              # absolute paths, as real stages carry them: the engine must
                              # fingerprint them portably (teammates' roots differ)
                              meta={"t": int(f.stem), "sequence": str(seq),
                                    "calibration": str(ctx.calibration[seq.name])}))
    return items


def burn(n: int) -> float:
    """CPU-bound toy work: deliberately a pure-Python loop (holds the GIL)."""
    acc = 0.0
    for i in range(n):
        acc += (i % 7) * 1e-9
    return acc


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    path = Path(item.inputs[0])
    text = path.read_text().strip()
    try:
        value = float(text)
    except ValueError:
        raise FormatError(path, f"expected a number, got {text[:20]!r}") from None
    if params.sleep_s:
        time.sleep(params.sleep_s)
    burn(params.burn_iters)
    arr = rng_for(ctx.seed, NAME, item.key).standard_normal(params.size) * params.scale + value
    with open(ctx.output_path, "wb") as f:
        np.save(f, arr)
    return {"value": value, "omp_threads": os.environ.get("OMP_NUM_THREADS"), "pid": os.getpid()}
