"""What runs: ``Selector`` decides, piece after piece of a plan, which items run (not done,
forced, or downstream of an item that runs) and which are blocked (their upstream is not done
in a stage not selected). Planning itself is ``plan``'s."""

from __future__ import annotations

import dataclasses

from pipeline.engine.items import Plan, PlannedItem


class Selector:
    """Which items run, piece after piece of a plan. An item runs when it is not done, its
    stage is forced, or an item it depends on runs (so --force and re-runs propagate
    downstream). ``stages`` limits which stages run; an item whose upstream is not done in a
    stage not selected is blocked. What later pieces may depend on is kept (``keep``)."""

    def __init__(self, stages: list[str] | None = None, force: tuple[str, ...] = (), all_stages: list[str] = ()):
        self.selected = set(stages) if stages else set(all_stages)
        self.force = tuple(force)
        self.runs: set[tuple[str, str]] = set()
        self.blocked: set[tuple[str, str]] = set()

    def select(self, plan: Plan, keep: set[str] | None = None) -> tuple[list[PlannedItem], list[PlannedItem]]:
        """(items of ``plan`` to run in stage order, items blocked); then only the run and
        blocked keys of the stages in ``keep`` are remembered (None: all of them)."""
        runs, blocked = self.runs, self.blocked
        out: list[PlannedItem] = []
        blocked_items: list[PlannedItem] = []
        for stage in plan.stages:
            for pi in plan.items[stage]:
                reason = None
                if any(d in blocked for d in pi.item.deps):
                    reason = "blocked"
                elif stage in self.force:
                    reason = "forced"
                elif pi.state != "done":
                    reason = pi.reason
                elif any(d in runs for d in pi.item.deps):
                    reason = "upstream reruns"
                if reason is None:
                    continue
                key = (stage, pi.key)
                if stage not in self.selected or reason == "blocked":
                    blocked.add(key)
                    if stage in self.selected:
                        blocked_items.append(dataclasses.replace(pi, reason="upstream not done (stage not selected)"))
                    continue
                runs.add(key)
                out.append(dataclasses.replace(pi, reason=reason))
        if keep is not None:
            self.runs = {k for k in runs if k[0] in keep}
            self.blocked = {k for k in blocked if k[0] in keep}
        return out, blocked_items


def select_runs(plan: Plan, *, stages: list[str] | None = None, force: tuple[str, ...] = ()) -> tuple[
        list[PlannedItem], list[PlannedItem]]:
    """(items to run in stage order, items blocked because an unselected upstream is not done);
    see ``Selector``."""
    return Selector(stages, force, plan.stages).select(plan)
