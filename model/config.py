"""The trainer's settings (stages.yaml ``train:``) as a torch-free dataclass: its fields, their
defaults (what stages.yaml asks) and the rules across them. ``pipeline.config`` reads and checks
the section (and command-line overrides) against it; this module imports nothing of the pipeline.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal, Optional


@dataclass
class TrainConfig:
    """stages.yaml ``train:``. Only plain bool/int/float/str/Optional/Literal types, which
    pipeline.config's checker reads from the type hints."""

    run_name: str = "default"                # checkpoints/metrics under <paths.runs>/<run_name>/
    width: float = 0.25                      # channel multiplier; 1.0 = the paper's ~8M parameters
    epochs: int = 36                         # ~10 min on a 2-core CPU
    batch_size: int = 4
    lr: float = 0.004                        # AdamW peak learning rate (cosine decay to 5% of it)
    weight_decay: float = 0.0001
    num_workers: int = 1                     # DataLoader workers (each reads whole shards)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = 0
    foreshortened_radius_m: float = 40.0     # evaluation also within this radius of the sensor
    # Additions beyond the first stages.yaml (all have defaults):
    amp: bool = True                         # autocast on CUDA (bf16 where supported, else fp16 + GradScaler)
    flips: bool = True                       # random horizontal/vertical flips of train samples
    empty_weight: float = 0.1                # the loss weight of Empty (the paper: 0.1)
    unlabelled_weight: float = 0.05          # >0: unlabelled (255) target pixels count as Empty with this
                                             # loss weight (0 = ignored, the paper)
    eval_figures: int = 4                    # scan/target/prediction panels written by evaluate
    threads: int = 1                         # torch CPU threads (0 = torch's default, all cores); fixed
                                             # so CPU runs are reproducible and survive a shared machine
    # For measurements (issue 12; model/learning_curve.py). The defaults train as before.
    target: Literal["labels", "truth"] = "labels"  # what the loss fits: the weak labels, or the shards'
                                             # visible truth (255 ignored either way; needs has_truth)
    input_scans: Optional[int] = None        # feed only the newest n channels (None = all): n = 1 is
                                             # the input of stack.scans: 1 on the same samples
    drives: Optional[int] = None             # train and val on the first n sequences only (sorted
                                             # names, from index.parquet); test is always whole
    max_steps: Optional[int] = None          # a fixed number of updates (overrides epochs; the last
                                             # epoch is cut short; the LR schedule spans max_steps)

    def validate(self) -> None:
        """ValueError ``"<field>: <what is wrong>"`` for an impossible value."""
        checks = [
            (self.width > 0, "width: must be > 0"), (self.epochs >= 1, "epochs: must be >= 1"),
            (self.batch_size >= 1, "batch_size: must be >= 1"), (self.lr > 0, "lr: must be > 0"),
            (self.weight_decay >= 0, "weight_decay: must be >= 0"),
            (self.num_workers >= 0, "num_workers: must be >= 0"),
            (self.foreshortened_radius_m > 0, "foreshortened_radius_m: must be > 0"),
            (self.eval_figures >= 0, "eval_figures: must be >= 0"),
            (self.threads >= 0, "threads: must be >= 0"),
            (self.empty_weight > 0, "empty_weight: must be > 0"),
            (self.unlabelled_weight >= 0 and math.isfinite(self.unlabelled_weight), "unlabelled_weight: must be >= 0"),
            (self.input_scans is None or self.input_scans >= 1, "input_scans: must be >= 1 (or null = all)"),
            (self.drives is None or self.drives >= 1, "drives: must be >= 1 (or null = all)"),
            (self.max_steps is None or self.max_steps >= 1, "max_steps: must be >= 1 (or null = epochs)"),
            (bool(self.run_name) and "/" not in self.run_name and self.run_name not in (".", ".."),
             "run_name: must be a plain folder name"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)


def config_dict(cfg: TrainConfig) -> dict[str, Any]:
    """Plain-dict form (for checkpoints and metrics)."""
    return dataclasses.asdict(cfg)


__all__ = ["TrainConfig", "config_dict"]
