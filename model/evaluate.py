"""Evaluate a trained RSS-Net on the test split:
``python -m model.evaluate --config stages.yaml [--checkpoint PATH] [--split test]``.

Writes ``<paths.runs>/<run_name>/eval.json`` and PNG figures under ``.../figures/``:

- row-normalised confusion matrices (rows = true class) over the full sensing horizon and over
  a foreshortened one (pixels within ``train.foreshortened_radius_m`` of the sensor, using the
  manifest's ``resolution_m``), with per-class IoU, mIoU over all 7 classes and over the 6
  non-Empty ones (classes neither present nor predicted are left out of the means);
- the same numbers for two trivial baselines, so the model's are worth something:
  *majority* (every pixel = the train split's most common class, from the manifest) and
  *threshold* (channel-0 intensity > tau -> the most common non-Empty train class, else Empty;
  tau fitted on the train split to maximise non-Empty mIoU);
- figures: the confusion matrices, and raw scan / target / prediction side by side for the
  first ``train.eval_figures`` test samples (Cartesian, row 0 = ahead, a fixed palette).

When the dataset has truth (manifest ``has_truth``: the simulator's *visible* radar truth, on
synthetic drives), ``eval.json`` also holds ``truth``: on both horizons, the model against the
truth, the weak labels themselves against the truth (twice: label 255 counted as Empty, and
only where the label is not 255, with the labelled fraction) and the two baselines against the
truth. Truth 255 (hidden) is never scored. The label scores above stay as they were, so runs on
real and synthetic drives compare; the truth scores say how much of the model's error is the
labels'. Figures add the model-vs-truth and labels-vs-truth confusions and a truth panel.

The checkpoint defaults to ``best.pt`` of the run (else ``last.pt``). The network's input
follows the checkpoint's config: a model trained with ``input_scans: n`` sees the newest n
channels here too (eval.json ``input_channels``), whatever the config given says.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from model.config import TrainConfig
from model.data import ShardDataset, check_files, make_loader
from model.metrics import confusion_matrix, iou_per_class, json_float, mean_iou, row_normalised
from model.rssnet import N_CLASSES, RSSNet
from model.train import (BEST, LAST, autocast_for, in_channels, load_checkpoint, load_train_config, memory_format_for,
                         pick_device, save_json, select_scans)
from pipeline.classes import EMPTY, IGNORE, RADAR_CLASSES
from pipeline.errors import PipelineError
from pipeline.shards.format import open_dataset

# A fixed palette: class -> RGB (255 = ignore -> grey).
PALETTE = np.array([
    (0, 0, 0),          # Empty
    (230, 130, 50),     # Construction
    (250, 220, 30),     # Pole-like
    (230, 25, 60),      # Pedestrian
    (40, 120, 255),     # Vehicle
    (210, 70, 230),     # Bike-like
    (60, 200, 60),      # Vegetation
], dtype=np.uint8)
IGNORE_RGB = (128, 128, 128)
HORIZONS = ("full", "foreshortened")
# eval.json ``truth`` sections: what is scored against the truth, and the table's row names.
TRUTH_ROWS = {
    "model": "RSS-Net vs truth",
    "labels_ignore_as_empty": "labels vs truth (255 = Empty)",
    "labels_where_labelled": "labels vs truth (labelled only)",
}


def colourise(label: np.ndarray) -> np.ndarray:
    """(H, W) class ids -> (H, W, 3) uint8 RGB with the fixed palette (255 grey)."""
    lut = np.zeros((256, 3), np.uint8)
    lut[:] = IGNORE_RGB
    lut[:len(PALETTE)] = PALETTE
    return lut[np.asarray(label, dtype=np.int64).clip(0, 255)]


def radius_mask(width_px: int, resolution_m: float, radius_m: float) -> np.ndarray:
    """(W, W) bool: pixel centres within ``radius_m`` of the sensor (the SDK's grid: pixel i is
    at (i - (W - 1) / 2) * resolution metres)."""
    c = (np.arange(width_px) - (width_px - 1) / 2.0) * resolution_m
    return np.hypot(c[:, None], c[None, :]) <= radius_m


def batch_histogram(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor | None = None) -> np.ndarray:
    """int64 (7, 256): pixels of each true class per channel-0 intensity (ignore left out)."""
    v = torch.round(x[:, 0] * 255).to(torch.int64)
    keep = y != IGNORE
    if mask is not None:
        keep &= mask
    return torch.bincount(y[keep] * 256 + v[keep], minlength=N_CLASSES * 256).reshape(N_CLASSES, 256).numpy()


def intensity_histograms(ds: ShardDataset, num_workers: int = 0, progress: bool = False) -> np.ndarray:
    """``batch_histogram`` summed over a whole split."""
    hist = np.zeros((N_CLASSES, 256), np.int64)
    for x, y in tqdm(make_loader(ds, 8, num_workers), desc=f"histograms ({ds.split})",
                     disable=not progress, leave=False):
        hist += batch_histogram(x, y)
    return hist


def threshold_confusions(hist: np.ndarray, cls: int) -> np.ndarray:
    """(257, 7, 7) confusion of "intensity > tau -> cls, else Empty" for tau = -1..255."""
    above = np.concatenate([hist[:, ::-1].cumsum(1)[:, ::-1], np.zeros((hist.shape[0], 1), np.int64)], 1)
    # above[:, k] = pixels with intensity >= k; tau = k - 1 predicts cls for intensity >= k.
    total = hist.sum(1)
    conf = np.zeros((257,) + (hist.shape[0],) * 2, np.int64)
    conf[:, :, cls] += above.T
    conf[:, :, EMPTY] += (total[:, None] - above).T
    return conf


def fit_threshold(train_hist: np.ndarray, cls: int) -> int:
    """The tau in -1..255 maximising non-Empty mIoU on the train histograms (smallest on ties)."""
    scores = [mean_iou(c, skip_empty=True) for c in threshold_confusions(train_hist, cls)]
    return int(np.nanargmax(np.nan_to_num(scores, nan=-1.0))) - 1


def summary(conf: np.ndarray) -> dict[str, Any]:
    """IoU numbers of one confusion matrix, JSON-able."""
    return {"miou": json_float(mean_iou(conf)), "miou_non_empty": json_float(mean_iou(conf, skip_empty=True)),
            "iou": {n: json_float(v) for n, v in zip(RADAR_CLASSES, iou_per_class(conf))},
            "confusion_normalised": row_normalised(conf).round(6).tolist(),
            "confusion_counts": conf.tolist(), "pixels": int(conf.sum())}


def plot_confusion(conf: np.ndarray, title: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    norm = row_normalised(conf)
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    im = ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i in range(norm.shape[0]):
        for j in range(norm.shape[1]):
            ax.text(j, i, f"{norm[i, j]:.2f}", ha="center", va="center", fontsize=8,
                    color="white" if norm[i, j] > 0.5 else "black")
    ax.set_xticks(range(N_CLASSES), RADAR_CLASSES, rotation=45, ha="right")
    ax.set_yticks(range(N_CLASSES), RADAR_CLASSES)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_sample(radar: np.ndarray, target: np.ndarray, pred: np.ndarray, title: str, path: Path,
                truth: np.ndarray | None = None) -> None:
    """Raw scan (channel 0, newest) / target / prediction (/ truth, when given) side by side,
    with a class legend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    panels = [(radar, "radar scan (newest)"), (colourise(target), "target (weak label)"),
              (colourise(pred), "prediction")]
    if truth is not None:
        panels.append((colourise(truth), "truth (visible)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 4.4))
    for ax, (img, name) in zip(axes, panels):
        ax.imshow(img, cmap="gray" if img.ndim == 2 else None, interpolation="nearest")
        ax.set_title(name)
        ax.axis("off")
    handles = [Patch(color=PALETTE[i] / 255, label=n) for i, n in enumerate(RADAR_CLASSES)]
    handles.append(Patch(color=np.array(IGNORE_RGB) / 255, label="ignore / hidden"))
    fig.legend(handles=handles, loc="lower center", ncol=8, fontsize=8, frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def default_checkpoint(run_dir: Path) -> Path:
    for name in (BEST, LAST):
        if (run_dir / name).exists():
            return run_dir / name
    raise PipelineError(f"{run_dir}: no {BEST} or {LAST}: train first (make train)")


def labels_vs_truth(label: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Confusions of the weak labels (as predictions; rows = truth) against the truth: with
    label 255 counted as Empty (what a "no point here" cell claims), and only where the label is
    not 255 (how right the labels that exist are). Truth 255 is left out of both."""
    as_empty = torch.where(label == IGNORE, torch.full_like(label, EMPTY), label)
    labelled = label != IGNORE
    if mask is not None:
        labelled = labelled & mask
    return confusion_matrix(truth, as_empty, mask=mask), confusion_matrix(truth, label, mask=labelled)


class Tally:
    """What one pass over the evaluated split adds up, per horizon: confusion matrices (by what
    is compared) and channel-0 intensity histograms per target class (for the baselines)."""

    def __init__(self, mask: np.ndarray):
        self.masks: dict[str, torch.Tensor | None] = {"full": None, "foreshortened": torch.from_numpy(mask)}
        self.conf: dict[tuple[str, str], np.ndarray] = defaultdict(lambda: np.zeros((N_CLASSES,) * 2, np.int64))
        self.hist: dict[tuple[str, str], np.ndarray] = defaultdict(lambda: np.zeros((N_CLASSES, 256), np.int64))

    def add(self, x: torch.Tensor, y: torch.Tensor, pred: torch.Tensor, truth: torch.Tensor | None) -> None:
        """Score one batch: model vs labels, and with truth, model and labels vs truth."""
        for horizon, m in self.masks.items():
            self.conf["labels", horizon] += confusion_matrix(y, pred, mask=m)
            self.hist["labels", horizon] += batch_histogram(x, y, m)
            if truth is None:
                continue
            self.conf["truth:model", horizon] += confusion_matrix(truth, pred, mask=m)
            as_empty, labelled = labels_vs_truth(y, truth, m)
            self.conf["truth:labels_ignore_as_empty", horizon] += as_empty
            self.conf["truth:labels_where_labelled", horizon] += labelled
            self.hist["truth", horizon] += batch_histogram(x, truth, m)


def on_horizons(conf: dict[tuple[str, str], np.ndarray], key: str, radius_m: float) -> dict[str, Any]:
    """``{"full": summary, "foreshortened": {"radius_m", **summary}}`` of one comparison."""
    return {"full": summary(conf[key, "full"]),
            "foreshortened": {"radius_m": radius_m, **summary(conf[key, "foreshortened"])}}


def baselines_for(hist: dict[tuple[str, str], np.ndarray], target: str, majority: int, commonest: int,
                  tau: int, radius_m: float) -> dict[str, Any]:
    """The majority and threshold baselines (fitted on the train labels) scored against
    ``target`` ("labels" or "truth") on both horizons."""
    conf: dict[tuple[str, str], np.ndarray] = {}
    for horizon in HORIZONS:
        h = hist[target, horizon]
        maj = np.zeros((N_CLASSES, N_CLASSES), np.int64)
        maj[:, majority] = h.sum(1)
        conf["majority", horizon] = maj
        conf["threshold", horizon] = threshold_confusions(h, commonest)[tau + 1]
    return {"majority": {"class": RADAR_CLASSES[majority], **on_horizons(conf, "majority", radius_m)},
            "threshold": {"class": RADAR_CLASSES[commonest], "tau": tau, **on_horizons(conf, "threshold", radius_m)}}


def truth_section(tally: Tally, baselines: dict[str, Any], radius_m: float) -> dict[str, Any]:
    """eval.json ``truth``: the model, the weak labels and the baselines against the truth."""
    out: dict[str, Any] = {"note": "rows = the visible truth's class; pixels where the truth is 255 (hidden) are never scored"}
    for name in TRUTH_ROWS:
        out[name] = on_horizons(tally.conf, f"truth:{name}", radius_m)
    for horizon in HORIZONS:
        scored = tally.conf["truth:labels_ignore_as_empty", horizon].sum()
        labelled = tally.conf["truth:labels_where_labelled", horizon].sum()
        out["labels_where_labelled"][horizon]["labelled_fraction"] = json_float(labelled / scored if scored else math.nan)
    out["baselines"] = baselines
    return out


def print_table(result: dict[str, Any], radius_m: float) -> None:
    """Non-Empty mIoU (full / within the radius) of every scored comparison, one line each."""
    def line(name: str, entry: dict[str, Any]) -> None:
        full, near = entry["full"], entry["foreshortened"]
        print(f"  {name:<34} {full['miou_non_empty'] or 0:.3f} / {near['miou_non_empty'] or 0:.3f}"
              f"   (all 7: {full['miou'] or 0:.3f})")

    b = result["baselines"]
    print(f"{result['split']}: {result['samples']} samples; mIoU over non-Empty classes (full / within "
          f"{radius_m:g} m):")
    line("RSS-Net vs labels", result)
    line("majority vs labels", b["majority"])
    line(f"threshold (tau={b['threshold']['tau']}) vs labels", b["threshold"])
    truth = result.get("truth")
    if truth:
        print("  against the visible truth (pixels the truth marks hidden, 255, never scored):")
        for name, row in TRUTH_ROWS.items():
            line(row, truth[name])
        line("majority vs truth", truth["baselines"]["majority"])
        line("threshold vs truth", truth["baselines"]["threshold"])


def write_figures(result: dict[str, Any], tally: Tally, samples: list[tuple], run_dir: Path,
                  radius_m: float) -> list[str]:
    """Confusion plots (vs labels; with truth also model and labels vs truth) and sample panels;
    returns their paths relative to ``run_dir``."""
    split, horizon_m = result["split"], result["width_px"] * result["resolution_m"] / 2
    plots = [("labels", "full", f"{split}: full horizon ({horizon_m:.0f} m)", "confusion_full"),
             ("labels", "foreshortened", f"{split}: within {radius_m:g} m", "confusion_foreshortened")]
    if result.get("truth"):
        plots += [("truth:model", "full", f"{split}: RSS-Net vs truth, full horizon", "confusion_truth_full"),
                  ("truth:model", "foreshortened", f"{split}: RSS-Net vs truth, within {radius_m:g} m",
                   "confusion_truth_foreshortened"),
                  ("truth:labels_where_labelled", "full", f"{split}: labels (labelled only) vs truth",
                   "confusion_labels_vs_truth_full")]
    names = []
    for key, horizon, title, stem in plots:
        names.append(f"figures/{stem}.png")
        plot_confusion(tally.conf[key, horizon], title, run_dir / names[-1])
    for i, (radar, target, pred, truth) in enumerate(samples):
        names.append(f"figures/sample_{i:02d}.png")
        plot_sample(radar, target, pred, f"{split} sample {i}", run_dir / names[-1], truth=truth)
    return names


@torch.no_grad()
def evaluate(cfg: TrainConfig, dataset_dir: str | Path, run_dir: str | Path, *,
             checkpoint: str | Path | None = None, split: str = "test", progress: bool = True,
             tau: int | None = None, figures: bool = True) -> dict:
    """Score a checkpoint on ``split`` and the two baselines (against the labels, and against the
    truth when the dataset has it); writes eval.json and figures. ``tau``: the threshold
    baseline's fitted tau when already known (it depends only on the dataset's train split), to
    skip the pass over the train split that fits it. ``figures=False`` writes none."""
    dataset_dir, run_dir = Path(dataset_dir), Path(run_dir)
    ckpt_path = Path(checkpoint) if checkpoint else default_checkpoint(run_dir)
    if not ckpt_path.exists():
        raise PipelineError(f"{ckpt_path}: no such checkpoint")
    check_files(open_dataset(dataset_dir), ("train", split))    # a corrupt shard fails here, named
    device = pick_device(cfg.device)
    autocast, _ = autocast_for(device, cfg.amp)
    ckpt = load_checkpoint(ckpt_path, device)
    input_scans = ckpt["config"].get("input_scans")
    model = RSSNet(width=float(ckpt["config"]["width"]), in_ch=in_channels(ckpt["config"]))
    model = model.to(device, memory_format=memory_format_for(device))
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, KeyError, TypeError, ValueError) as e:
        raise PipelineError(f"{ckpt_path}: its weights do not fit RSS-Net width {ckpt['config'].get('width')} with "
                            f"{in_channels(ckpt['config'])} input channel(s) ({str(e).splitlines()[0][:160]})") from None
    model.eval()

    train = ShardDataset(dataset_dir, "train", shuffle=False, flips=False)
    with_truth = train.manifest.has_truth
    test = ShardDataset(dataset_dir, split, shuffle=False, flips=False, with_truth=with_truth)
    if len(test) == 0:
        raise PipelineError(f"{dataset_dir}: the {split} split has no samples")
    # the grid from the manifest (verify checks every shard's attributes against it)
    resolution, width_px = test.manifest.resolution_m, test.manifest.width_px
    radius = cfg.foreshortened_radius_m
    (run_dir / "figures").mkdir(parents=True, exist_ok=True)

    workers = min(cfg.num_workers, len(test.shards))
    tally: Tally | None = None
    samples: list[tuple] = []
    for x, y, *rest in tqdm(make_loader(test, cfg.batch_size, workers), desc=f"evaluate ({split})",
                            total=-(-len(test) // cfg.batch_size), disable=not progress):
        truth = rest[0] if rest else None
        if tally is None:
            tally = Tally(radius_mask(x.shape[-1], resolution, radius))
        with autocast():
            pred = model(select_scans(x, input_scans).to(device, memory_format=memory_format_for(device))).argmax(1).cpu()
        tally.add(x, y, pred, truth)
        for i in range(min(len(x), cfg.eval_figures - len(samples))):
            samples.append((np.round(x[i, 0].numpy() * 255).astype(np.uint8), y[i].numpy(), pred[i].numpy(),
                            None if truth is None else truth[i].numpy()))
    assert tally is not None

    # Baselines, from the train split's counts (majority) and intensities (threshold).
    pixels = train.manifest.class_pixels("train")
    majority = int(np.argmax(pixels))
    commonest = int(np.argmax(pixels[1:]) + 1)
    if tau is None:
        tau = fit_threshold(intensity_histograms(train, min(cfg.num_workers, len(train.shards)), progress), commonest)

    result = {
        "checkpoint": str(ckpt_path), "epoch": int(ckpt["epoch"]), "split": split, "samples": len(test),
        "resolution_m": resolution, "width_px": width_px, "class_names": list(RADAR_CLASSES),
        **({"input_channels": in_channels(ckpt["config"])} if input_scans is not None else {}),
        **on_horizons(tally.conf, "labels", radius),
        "baselines": baselines_for(tally.hist, "labels", majority, commonest, tau, radius),
        "has_truth": with_truth,
    }
    if with_truth:
        result["truth"] = truth_section(tally, baselines_for(tally.hist, "truth", majority, commonest, tau, radius),
                                        radius)
    result["figures"] = write_figures(result, tally, samples, run_dir, radius) if figures else []
    save_json(run_dir / "eval.json", result)
    print_table(result, radius)
    print(f"wrote {run_dir / 'eval.json'}" + (f" and {len(result['figures'])} figures in {run_dir / 'figures'}"
                                              if figures else ""))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.evaluate", description=__doc__.split("\n")[0],
                                     allow_abbrev=False)
    parser.add_argument("--config", default="stages.yaml")
    parser.add_argument("--checkpoint", default=None, help="default: <runs>/<run_name>/best.pt, else last.pt")
    parser.add_argument("--split", default="test", help="default: %(default)s")
    parser.add_argument("--no-progress", action="store_true")
    args, overrides = parser.parse_known_args(argv)
    cfg, dataset_dir, runs_dir = load_train_config(args.config, overrides)
    evaluate(cfg, dataset_dir, runs_dir / cfg.run_name, checkpoint=args.checkpoint, split=args.split,
             progress=not args.no_progress)
    return 0


if __name__ == "__main__":
    from pipeline.errors import run_verb
    sys.exit(run_verb(main, sys.argv[1:]))
