"""Running only some items (tests that need a few scans of a drive): ``item_filter(stage,
items) -> items`` thins each stage's planned items, the stages after it plan from what is
left, and then only what the last stage's items need is kept."""

from __future__ import annotations

from typing import Callable

from pipeline.stage_api import Item

ItemFilter = Callable[[str, list[Item]], list[Item]]


def needed_only(planned: dict[str, list[Item]], stages: list[str]) -> dict[str, list[Item]]:
    """Each stage's items that the last stage's items need (transitively), in plan order."""
    needed = {(stages[-1], it.key) for it in planned[stages[-1]]}
    for stage in reversed(stages):
        for it in planned[stage]:
            if (stage, it.key) in needed:
                needed.update(it.deps)
    return {s: [it for it in planned[s] if (s, it.key) in needed] for s in stages}
