"""Helpers for benchmarks: medians of repeated timings, and one row format for the table."""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from typing import Callable


@dataclass
class Row:
    """One line of the `make bench` table.

    value is the median of the measured quantity in `unit` (e.g. "ms/scan", "MB/s");
    baseline / baseline_value, when given, is the bare operation it builds on, measured in
    the same run, so the ratio value/baseline_value is what to quote.
    """

    bench: str
    case: str
    value: float
    unit: str
    baseline: str | None = None
    baseline_value: float | None = None
    target: str = ""


def median_time(fn: Callable[[], object], repeat: int = 7, warmup: int = 1) -> float:
    """Median wall time of fn() in seconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
