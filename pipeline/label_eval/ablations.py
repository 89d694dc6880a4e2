"""``evaluate-labels --ablations``: each design choice switched off in turn, the same drive
and seed, through the engine, and scored like the full method."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Mapping

from pipeline.config import Config
from pipeline.engine.runner import run_pipeline
from pipeline.engine.variants import config_variant
from pipeline.label_eval.evaluate import score_all

# Ordered so that one shared work dir reruns as little as possible: the fuse variant last.
ABLATIONS: dict[str, dict[str, dict[str, Any]]] = {
    "full method": {},
    "nearest Cartesian sampling": {"stack": {"label_sampling": "nearest"}},
    "unobserved = Empty": {"accumulate": {"unlabelled": "empty"}},
    "unobserved = ignore (no free space)": {"accumulate": {"unlabelled": "ignore"}},
    "no beam gate": {"accumulate": {"beam_elevation_deg": None}},
    "no shadow behind objects": {"accumulate": {"free_shadow_m": 0.0}},
    "beam-centre support 0.1 deg": {"accumulate": {"centre_support_deg": 0.1}},
    "height band [-1, 1] m": {"accumulate": {"height_band_m": [-1.0, 1.0]}},
    "no per-azimuth motion comp.": {"accumulate": {"motion_compensation": False}},
    "no accumulation (nearest scan)": {"accumulate": {"single_scan": True}},
    "moving classes, whole window": {"accumulate": {"moving_window_s": None}},
    "no class-boundary doubt": {"fuse": {"boundary_px": 0}},
    "no depth doubt": {"fuse": {"depth_doubt_px": 0}},
    "no z-buffer": {"fuse": {"zbuffer": False}},
}


def run_ablations(config: Config, out: Path, *, variants: Mapping[str, Any] = ABLATIONS,
                  workers: int | None = None, progress: bool = True) -> dict[str, dict[str, Any]]:
    """Each variant through the engine (one Dask graph, its caching) in ONE ablation work dir,
    ``out/ablation-work`` (shards to ``out/ablation-shards``, the variant's config at
    ``out/ablation.yaml``): variants run one after the other, so a variant that only changes
    stack reruns only stack; each is scored right after its run (``score_all``)."""
    results = {}
    for name, over in variants.items():
        cfg_path = out / "ablation.yaml"
        cfg = config_variant(config, over, work=out / "ablation-work", shards=out / "ablation-shards",
                             path=cfg_path)
        rc = run_pipeline(cfg, workers=workers, progress=progress, remote=False,
                          out=lambda s: print(s, file=sys.stderr))
        if rc != 0:
            print(f"{name}: some items failed (see python -m pipeline status --config {cfg_path})",
                  file=sys.stderr)
        results[name] = score_all(cfg.work_dir, [Path(s) for s in cfg.sequences])
        print(f"{name}: done", file=sys.stderr)
    return results
