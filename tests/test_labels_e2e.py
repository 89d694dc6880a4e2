"""The labels a network learns from, end to end on the small simulated drive, judged against
the simulator's visible truth: with the defaults (LiDAR free space, doubt at boundaries,
footprint sampling) strong object echoes are not taught as Empty and the Cartesian sampling
keeps the object cells; the old behaviour (unobserved = Empty, no doubt, nearest sampling)
fails the same checks."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from pipeline.config import load_config
from pipeline.engine.plan import build_plan
from pipeline.engine.report import stage_outcomes
from pipeline.engine.runner import run_pipeline
from pipeline.engine.variants import config_variant
from pipeline.label_eval.evaluate import ScanFiles, score_outputs
from pipeline.label_eval.audit import score_stacked

REPO = Path(__file__).resolve().parents[1]
OLD = {"accumulate": {"unlabelled": "empty"}, "fuse": {"boundary_px": 0, "depth_doubt_px": 0},
       "stack": {"label_sampling": "nearest"}}


def _scores(seq: Path, work: Path, overrides: dict) -> tuple[dict, dict]:
    raw = yaml.safe_load((REPO / "stages.yaml").read_text())
    raw["dataset"]["sequences"] = [str(seq)]
    (work / "stages.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    cfg = config_variant(load_config(work / "stages.yaml"), overrides, work=work / "work", shards=work / "shards",
                         path=work / "variant.yaml")
    run_pipeline(cfg, scheduler="synchronous", progress=False, remote=False, out=lambda s: None)
    runs = stage_outcomes(build_plan(cfg))
    for name, r in runs.items():
        assert not r.errors, f"{name}: {list(r.errors.items())[:2]}"
    acc, stack = runs["accumulate"], runs["stack"]
    scans = [ScanFiles(acc.output(it.key), seq / "sim" / "radar_visible" / f"{it.meta['timestamp']}.png",
                       seq / "radar" / f"{it.meta['timestamp']}.png") for it in acc.items]
    cart = score_stacked([stack.output(it.key) for it in stack.items])
    assert cart is not None, "stacked samples carry no truth"
    return score_outputs(scans), cart


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["defaults", "old behaviour"])
def test_strong_object_echoes_are_not_taught_as_empty(small_drive, tmp_path_factory, variant):
    work = tmp_path_factory.mktemp("e2e-" + variant.replace(" ", "-"))
    polar, cart = _scores(small_drive, work, {} if variant == "defaults" else OLD)
    audit = polar["audit"]
    ok = (audit["object_as_empty"] <= 0.2 and audit["empty_precision"] >= 0.8
          and cart["object_pixels_kept"] >= 0.95)
    facts = (f"strong object returns labelled Empty {audit['object_as_empty']}, Empty precision on "
             f"strong returns {audit['empty_precision']}, object pixels kept {cart['object_pixels_kept']}")
    if variant == "defaults":
        assert ok, facts
    else:
        assert not ok, "the old behaviour passes the checks too: " + facts
