"""A run's data: the train and val splits of the shards, checked, and the class pixel counts
and loss weights from the train split (the labels of the chosen drives, or the truth)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.config import TrainConfig
from model.data import DriveSelection, ShardDataset, check_files, drive_rows
from model.losses import class_weights
from model.rssnet import N_CLASSES, OUTPUT_STRIDE
from pipeline.errors import PipelineError
from pipeline.shards.format import DatasetManifest, open_dataset


def input_size(dataset: ShardDataset) -> int:
    """The dataset's image width (px), checked against the network's output stride."""
    width = dataset.manifest.width_px
    if width and width % OUTPUT_STRIDE:
        raise PipelineError(f"{dataset.dir}: samples are {width}x{width} px but RSS-Net needs a size "
                            f"divisible by {OUTPUT_STRIDE} (set stages.stack.width_px)")
    return width


def check_target(cfg: TrainConfig, dataset_dir: Path, manifest: DatasetManifest) -> None:
    if cfg.target == "truth" and not manifest.has_truth:
        raise PipelineError(f"{dataset_dir}: train.target is truth but this dataset has no truth (its manifest's "
                            f"has_truth is not true: a real drive, a mix, or written before schema 2); "
                            f"train on its labels (target: labels)")


def truth_class_pixels(manifest: DatasetManifest) -> np.ndarray:
    """Σ of the manifest's per-shard ``truth_class_pixels`` over the train split (int64)."""
    try:
        return manifest.truth_class_pixels("train")
    except ValueError as e:
        raise PipelineError(str(e)) from None


def loss_pixels(cfg: TrainConfig, manifest: DatasetManifest, selection: DriveSelection | None) -> np.ndarray:
    """The class pixel counts the loss weights come from: the train split's labels (of the
    chosen drives, from the index, with ``drives``), or its truth (the whole train split: the
    index counts labels only)."""
    if cfg.target == "truth":
        return truth_class_pixels(manifest)
    if selection is not None:
        return np.asarray(selection.class_pixels.get("train", np.zeros(N_CLASSES, np.int64)), np.int64)
    return manifest.class_pixels("train")


@dataclass
class Data:
    """The train and val splits of a run and the loss weights from the train split."""

    train: ShardDataset
    val: ShardDataset
    selection: DriveSelection | None
    size: int                   # samples are size x size px
    pixels: np.ndarray          # class pixel counts the weights come from
    weights: np.ndarray         # per-class loss weights


def open_data(cfg: TrainConfig, dataset_dir: Path) -> Data:
    """The run's splits (checked: target available, shards readable, a non-empty train split)."""
    manifest = open_dataset(dataset_dir)
    check_target(cfg, dataset_dir, manifest)
    check_files(manifest, ("train", "val"))    # a corrupt shard fails here, named
    selection = drive_rows(dataset_dir, cfg.drives) if cfg.drives is not None else None
    truth = cfg.target == "truth"
    train_ds = ShardDataset(dataset_dir, "train", seed=cfg.seed, shuffle=True, flips=cfg.flips, with_truth=truth,
                            rows=None if selection is None else selection.rows.get("train", {}), crop=cfg.crop_px)
    val_ds = ShardDataset(dataset_dir, "val", seed=cfg.seed, shuffle=False, flips=False, with_truth=truth,
                          rows=None if selection is None else selection.rows.get("val", {}))
    if len(train_ds) == 0:
        raise PipelineError(f"{dataset_dir}: the train split has no samples"
                            + (f" of the first {cfg.drives} drive(s) ({', '.join(selection.sequences)})"
                               if selection is not None else ""))
    size = input_size(train_ds)
    if cfg.crop_px is not None and size and cfg.crop_px > size:
        raise PipelineError(f"{dataset_dir}: train.crop_px = {cfg.crop_px} but the samples are {size}x{size} px; "
                            f"lower crop_px or set it to null (whole samples)")
    pixels = loss_pixels(cfg, train_ds.manifest, selection)
    return Data(train_ds, val_ds, selection, size, pixels, class_weights(pixels, empty_weight=cfg.empty_weight))
