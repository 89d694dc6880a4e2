"""The trainers' settings as torch-free dataclasses: RSS-Net's (stages.yaml ``train:``) and the
camera segmenter's (``segmenter:``, model/segmenter.py): their fields, their defaults (what
stages.yaml asks) and the rules across them. ``pipeline.config`` reads and checks
the section (and command-line overrides) against it; this module imports nothing of the pipeline.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional


@dataclass
class TrainConfig:
    """stages.yaml ``train:``. Only plain bool/int/float/str/Optional/Literal types, which
    pipeline.config's checker reads from the type hints."""

    run_name: str = "default"                # checkpoints/metrics under <paths.runs>/<run_name>/
    width: float = 0.25                      # channel multiplier; 1.0 = the paper's ~8M parameters
    epochs: int = 36                         # of whole samples (stages.yaml: 100 epochs of crops, ~8 min)
    batch_size: int = 4
    lr: float = 0.004                        # AdamW peak learning rate (cosine decay to 5% of it);
                                             # stages.yaml: 0.016, with its crops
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
    crop_px: Optional[int] = None            # train on random crop_px x crop_px crops of each sample
                                             # (None = whole samples; stages.yaml: 160); val and test
                                             # see whole samples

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
            (self.crop_px is None or (self.crop_px >= 16 and self.crop_px % 16 == 0),
             "crop_px: must be a multiple of 16 (RSS-Net's output stride), or null = whole samples"),
            (bool(self.run_name) and "/" not in self.run_name and self.run_name not in (".", ".."),
             "run_name: must be a plain folder name"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)


ALL_CAMERAS = ("stereo/centre", "mono_left", "mono_right", "mono_rear")


@dataclass
class SegmenterConfig:
    """stages.yaml ``segmenter:``: the DeepLabv3+ of stage 1 (model/deeplab.py), trained on
    simulated drives of seeds no label dataset uses (0 is the default drive, 1..16 the town's),
    scored on held-out drives of other seeds. Relative paths resolve against the config file."""

    drives_root: Path = Path("data/raw/segmenter")   # drive <s> is <drives_root>/seed-<s:03d>
    train_seeds: tuple[int, ...] = (901, 902, 903, 904)
    heldout_seeds: tuple[int, ...] = (951, 952)
    seconds: float = 12.0                    # length of each drive
    preset: Literal["default", "small", "tiny"] = "default"   # default: full-size camera images
    workers: int = 2                         # drives simulated at once (one process each)
    cameras: tuple[str, ...] = ALL_CAMERAS
    frame_stride: int = 4                    # every n-th image of each camera of the train drives
    heldout_frame_stride: int = 12           # ... of the held-out drives (scored at full image size)
    input_size: tuple[int, int] = (240, 320)  # [H, W] the network sees (stages.segment.input_size)
    width: float = 0.5                       # MobileNetV2 / head width multiplier
    steps: int = 450                         # updates of batch_size images
    batch_size: int = 8
    lr: float = 0.004                        # AdamW peak; 5 % warm-up, cosine decay to 5 %
    weight_decay: float = 0.0001
    class_weighting: Literal["none", "sqrt_inverse"] = "sqrt_inverse"   # loss weight ~ 1/sqrt(pixel share)
    max_class_weight: float = 10.0           # ... capped at this many times the mean pixel's
    scale_range: tuple[float, float] = (0.75, 1.5)   # random rescale of each image, then crop / pad
    flips: bool = True                       # random horizontal flips
    color_jitter: float = 0.2                # random brightness / contrast change of up to this fraction
    threads: int = 1                         # torch CPU threads while training (0 = torch's default); 1: on a
                                             # shared 2-core CPU, 2 threads collapse (5x slower) when another
                                             # process takes a core, 1 thread does not
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = True                         # CUDA only: bf16 autocast (fp16 + GradScaler where bf16 is missing)
    seed: int = 0
    checkpoint_every: int = 100              # steps between atomic checkpoints (a rerun resumes)
    eval_batch_size: int = 4
    out: Path = Path("data/models/deeplab_sim.ts")   # the exported TorchScript model
    run_dir: Path = Path("data/runs/segmenter")       # checkpoint, cached images, scores

    def validate(self) -> None:
        """ValueError ``"<field>: <what is wrong>"`` for an impossible value."""
        seeds = tuple(self.train_seeds) + tuple(self.heldout_seeds)
        checks = [
            (len(self.train_seeds) >= 1, "train_seeds: needs at least one seed"),
            (len(self.heldout_seeds) >= 1, "heldout_seeds: needs at least one seed"),
            (len(set(self.train_seeds)) == len(self.train_seeds), "train_seeds: a seed is listed twice"),
            (len(set(self.heldout_seeds)) == len(self.heldout_seeds), "heldout_seeds: a seed is listed twice"),
            (not set(self.train_seeds) & set(self.heldout_seeds),
             f"heldout_seeds: {sorted(set(self.train_seeds) & set(self.heldout_seeds))} also in train_seeds"),
            (all(s >= 0 for s in seeds), "train_seeds: seeds must be >= 0"),
            (self.seconds > 0, "seconds: must be > 0"), (self.workers >= 1, "workers: must be >= 1"),
            (len(self.cameras) >= 1, "cameras: needs at least one camera"),
            (len(set(self.cameras)) == len(self.cameras), "cameras: a camera is listed twice"),
            (self.frame_stride >= 1, "frame_stride: must be >= 1"),
            (self.heldout_frame_stride >= 1, "heldout_frame_stride: must be >= 1"),
            (min(self.input_size) >= 16, "input_size: [height, width] must both be >= 16"),
            (self.width > 0, "width: must be > 0"), (self.steps >= 1, "steps: must be >= 1"),
            (self.batch_size >= 1, "batch_size: must be >= 1"), (self.lr > 0, "lr: must be > 0"),
            (self.weight_decay >= 0, "weight_decay: must be >= 0"),
            (self.max_class_weight >= 1, "max_class_weight: must be >= 1"),
            (0 < self.scale_range[0] <= self.scale_range[1], "scale_range: must be [low, high] with 0 < low <= high"),
            (0 <= self.color_jitter < 1, "color_jitter: must be in [0, 1)"),
            (self.threads >= 0, "threads: must be >= 0"),
            (self.checkpoint_every >= 1, "checkpoint_every: must be >= 1"),
            (self.eval_batch_size >= 1, "eval_batch_size: must be >= 1"),
            (Path(self.out).suffix == ".ts", "out: expected a .ts file (TorchScript)"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)


def config_dict(cfg: TrainConfig | SegmenterConfig) -> dict[str, Any]:
    """Plain-dict form (for checkpoints and metrics; paths as strings)."""
    return {k: str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(cfg).items()}


__all__ = ["TrainConfig", "SegmenterConfig", "config_dict"]
