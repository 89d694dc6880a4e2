"""``status`` (per stage: done / stale / failed / skipped / missing, and why), ``dag`` (the
stage graph as mermaid), what ``run`` says about its plan (``describe_runs``) and its
failures (``print_failures``), and each stage's items with their outputs, results and errors
(``stage_outcomes``, for code that reads a run's outputs). None of it imports dask nor torch."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from pipeline.config import Config
from pipeline.engine.dataset_check import check_dataset
from pipeline.engine.items import Plan, PlannedItem, dataset_fingerprint_of
from pipeline.stage_api import Item

STATE_ORDER = ("done", "stale", "failed", "skipped", "missing")
SHOW_REASONS = 3
MAX_FAILURES_SHOWN = 5


def status_dict(plan: Plan, *, verify: bool = False) -> dict[str, Any]:
    """JSON-able status: {"stages": {stage: {"total", "done", ..., "failures": [...], "stale_reasons": {...}}},
    "dataset": "up to date" | "missing" | "stale (has X)" | "damaged: ...", "dataset_problems": [...]}.
    The dataset's listed files are checked by size (``verify``: and sha256), not just its manifest."""
    return status_of(plan.config, plan.stages, [plan], verify=verify)


def status_of(config: Config, stages: list[str], pieces: Iterable[Plan], *, verify: bool = False) -> dict[str, Any]:
    """``status_dict`` of a plan in pieces (``plan.plan_pieces``): each piece is counted and let
    go, so the memory is one piece's and the last stage's (key, fingerprint) pairs."""
    count: dict[str, Counter] = {s: Counter() for s in stages}
    stale: dict[str, Counter] = {s: Counter() for s in stages}
    failures: dict[str, list] = {s: [] for s in stages}
    pairs: list[tuple[str, str]] = []
    for piece in pieces:
        for stage in piece.stages:
            for pi in piece.items[stage]:
                count[stage]["missing" if pi.state == "new" else pi.state] += 1
                if pi.state == "stale":
                    stale[stage][pi.reason.removeprefix("stale: ")] += 1
                elif pi.state == "failed":
                    failures[stage].append({"key": pi.key, "error": (pi.full_record() or {}).get("error", "")})
        pairs += [(pi.key, pi.fingerprint) for pi in piece.items.get(stages[-1], [])]
    out: dict[str, Any] = {"config": str(config.path), "work": str(config.work_dir), "stages": {}}
    for stage in stages:
        out["stages"][stage] = {"total": sum(count[stage].values()), **{s: count[stage].get(s, 0) for s in STATE_ORDER},
                                "stale_reasons": dict(stale[stage]), "failures": failures[stage]}
    out["dataset_fingerprint"] = fp = dataset_fingerprint_of(config, pairs)
    out["dataset_dir"] = str(config.dataset_dir)
    state = check_dataset(config.dataset_dir, fp, hashes=verify)
    out["dataset"] = state.describe(fp)
    out["dataset_problems"] = list(state.problems)
    return out


def status_lines(st: dict[str, Any]) -> list[str]:
    width = max([len(s) for s in st["stages"]] + [5])
    lines = [f"{'stage':<{width}}  {'total':>6}  " + "  ".join(f"{s:>7}" for s in STATE_ORDER)]
    for stage, d in st["stages"].items():
        lines.append(f"{stage:<{width}}  {d['total']:>6}  " + "  ".join(f"{d[s]:>7}" for s in STATE_ORDER))
    for stage, d in st["stages"].items():
        for why, n in d["stale_reasons"].items():
            lines.append(f"  {stage}: {n} stale ({why})")
        for f in d["failures"][:SHOW_REASONS]:
            lines.append(f"  {stage} failed {f['key']}: {f['error']}")
        if len(d["failures"]) > SHOW_REASONS:
            lines.append(f"  {stage}: ... and {len(d['failures']) - SHOW_REASONS} more failed")
    lines.append(f"dataset {st['dataset_fingerprint']} at {st['dataset_dir']}: {st['dataset']}")
    for problem in st.get("dataset_problems", [])[1:SHOW_REASONS + 1]:
        lines.append(f"  {problem}")
    return lines


def mermaid(stages: list[str], upstream: dict[str, tuple[str, ...]],
            counts: dict[str, int] | None = None) -> str:
    """``flowchart LR`` with one node per stage (item counts when planned) and UPSTREAM edges,
    ending in the shards node."""
    lines = ["flowchart LR"]
    for s in stages:
        label = f"{s}<br/>{counts[s]} items" if counts and s in counts else s
        lines.append(f'    {_node(s)}["{label}"]')
    lines.append('    shards[("shards")]')
    for s in stages:
        for u in upstream[s]:
            lines.append(f"    {_node(u)} --> {_node(s)}")
    if stages:
        lines.append(f"    {_node(stages[-1])} --> shards")
    return "\n".join(lines)


def _node(stage: str) -> str:
    return "st_" + "".join(ch if ch.isalnum() else "_" for ch in stage)


def describe_runs(plan: Plan, runs: list[PlannedItem], blocked: list[PlannedItem],
                  verb: str = "to run") -> list[str]:
    """Per stage: how many items would run, and why."""
    reasons: dict[str, Counter] = {s: Counter() for s in plan.stages}
    for pi in runs:
        reasons[pi.stage][reason_head(pi.reason)] += 1
    totals = {s: len(plan.items[s]) for s in plan.stages}
    return describe_counts(plan.stages, totals, reasons, Counter(pi.stage for pi in blocked), verb)


def describe_counts(stages: list[str], totals: Mapping[str, int], reasons: Mapping[str, Counter],
                    blocked: Mapping[str, int], verb: str = "to run") -> list[str]:
    """``describe_runs`` from counts: per stage its items, those that run by reason, those blocked."""
    lines = []
    for stage in stages:
        why = reasons.get(stage, Counter())
        detail = ", ".join(f"{n} {r}" for r, n in why.most_common())
        lines.append(f"{stage}: {sum(why.values())} of {totals.get(stage, 0)} items {verb}"
                     + (f" ({detail})" if detail else ""))
        if blocked.get(stage):
            lines.append(f"{stage}: {blocked[stage]} items blocked: upstream not done and its stage not selected")
    return lines


def reason_head(reason: str) -> str:
    return reason.split(":", 1)[0] if reason.startswith(("failed before", "skipped before")) else reason


def print_failures(plan: Plan, failures: list[dict], blocked: list[PlannedItem], out: Callable[[str], None]) -> None:
    """The failed and skipped items of a run by stage, the first few errors, and where the
    tracebacks are."""
    by_stage = Counter((r["stage"], r["status"]) for r in failures)
    out("FAILED: " + ", ".join(f"{s}: {n} {st}" for (s, st), n in sorted(by_stage.items())) if failures else
        "not finished:")
    for r in [r for r in failures if r["status"] == "failed"][:MAX_FAILURES_SHOWN]:
        out(f"  {r['stage']} {r['key']}: {r['error']}")
    n_failed = sum(1 for r in failures if r["status"] == "failed")
    if n_failed > MAX_FAILURES_SHOWN:
        out(f"  ... and {n_failed - MAX_FAILURES_SHOWN} more (python -m pipeline status)")
    if blocked:
        out(f"  {len(blocked)} items blocked: their upstream is not done and its stage was not selected")
    out("tracebacks are in the stage manifests (<work>/<stage>.manifest.jsonl); "
        "the next run retries only the failed and skipped items")


@dataclass
class StageOutcome:
    """One stage of a plan as its manifest records it: the planned items, each item's output
    path, the ``info`` its run returned (items done) and why it is not done (the others: the
    error of a failed or skipped item, else the plan's reason)."""

    items: list[Item]
    outputs: dict[str, Path]
    results: dict[str, dict]
    errors: dict[str, str]

    def output(self, key: str) -> Path:
        return self.outputs[key]


def stage_outcomes(plan: Plan) -> dict[str, StageOutcome]:
    """Per stage of ``plan`` (planned after a run): its items and what became of them."""
    out = {}
    for stage in plan.stages:
        items = plan.items[stage]
        errors = {pi.key: (pi.full_record() or {}).get("error", "") if pi.state in ("failed", "skipped") else pi.reason
                  for pi in items if pi.state != "done"}
        out[stage] = StageOutcome(items=[pi.item for pi in items], outputs={pi.key: pi.output for pi in items},
                                  results={pi.key: pi.full_record().get("info", {}) for pi in items if pi.state == "done"},
                                  errors=errors)
    return out
