"""Variants of one config: the same stages.yaml with some stage parameters overridden, run in
a work dir of its own (ablations; tests that compare two settings on one drive)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Mapping

import yaml

from pipeline.config import Config, load_config, to_plain


def config_variant(config: Config, overrides: Mapping[str, Mapping[str, Any]], *, work: Path,
                   shards: Path, path: Path) -> Config:
    """``config`` with ``overrides`` (``{stage: {param: value}}``) applied and its outputs under
    ``work`` and ``shards``: written to ``path`` (the resolved config, every path absolute)
    and loaded back, so the variant is checked like any stages.yaml and ``python -m pipeline
    status --config <path>`` shows its state."""
    raw = copy.deepcopy(config.raw)
    raw["paths"]["work"] = str(work)
    raw["paths"]["shards"] = str(shards)
    for stage, params in overrides.items():
        raw["stages"][stage].update(params)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(yaml.safe_dump(to_plain(raw), sort_keys=False))
    return load_config(path)
