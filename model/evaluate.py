"""Evaluate a trained RSS-Net on the test split:
``python -m model.evaluate --config stages.yaml [--checkpoint PATH] [--split test]``.

Writes ``<paths.runs>/<run_name>/eval.json`` and PNG figures under ``.../figures/``:

- row-normalised confusion matrices (rows = true class) over the full sensing horizon and over
  a foreshortened one (pixels within ``train.foreshortened_radius_m`` of the sensor, using the
  shards' ``resolution_m``), with per-class IoU, mIoU over all 7 classes and over the 6
  non-Empty ones (classes neither present nor predicted are left out of the means);
- the same numbers for two trivial baselines, so the model's are worth something:
  *majority* (every pixel = the train split's most common class, from the manifest) and
  *threshold* (channel-0 intensity > tau -> the most common non-Empty train class, else Empty;
  tau fitted on the train split to maximise non-Empty mIoU);
- figures: the confusion matrices, and raw scan / target / prediction side by side for the
  first ``train.eval_figures`` test samples (Cartesian, row 0 = ahead, a fixed palette).

The checkpoint defaults to ``best.pt`` of the run (else ``last.pt``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from tqdm import tqdm

from model.config import TrainConfig, load_train_config
from model.data import ShardDataset, make_loader
from model.losses import train_class_pixels
from model.metrics import confusion_matrix, iou_per_class, json_float, mean_iou, row_normalised
from model.rssnet import N_CLASSES, RSSNet
from model.train import BEST, LAST, autocast_for, load_checkpoint, pick_device, save_json
from pipeline.classes import EMPTY, IGNORE, RADAR_CLASSES
from pipeline.errors import FormatError, PipelineError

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


def shard_resolution(ds: ShardDataset) -> float:
    """The ``resolution_m`` attr of the split's shards (all must agree)."""
    values = set()
    for s in ds.shards:
        path = ds.dir / s.file
        try:
            with h5py.File(path, "r") as f:
                values.add(float(f.attrs["resolution_m"]))
        except (OSError, KeyError) as e:
            raise FormatError(path, f"cannot read the resolution_m attr ({e})") from None
    if len(values) != 1:
        raise FormatError(ds.dir, f"shards of split {ds.split!r} disagree on resolution_m: {sorted(values)}")
    return values.pop()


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


def plot_sample(radar: np.ndarray, target: np.ndarray, pred: np.ndarray, title: str, path: Path) -> None:
    """Raw scan (channel 0, newest) / target / prediction side by side, with a class legend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    fig, axes = plt.subplots(1, 3, figsize=(12, 4.4))
    for ax, img, name in zip(axes, (radar, colourise(target), colourise(pred)),
                             ("radar scan (newest)", "target", "prediction")):
        ax.imshow(img, cmap="gray" if img.ndim == 2 else None, interpolation="nearest")
        ax.set_title(name)
        ax.axis("off")
    handles = [Patch(color=PALETTE[i] / 255, label=n) for i, n in enumerate(RADAR_CLASSES)]
    handles.append(Patch(color=np.array(IGNORE_RGB) / 255, label="ignore"))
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


@torch.no_grad()
def evaluate(cfg: TrainConfig, dataset_dir: str | Path, run_dir: str | Path, *,
             checkpoint: str | Path | None = None, split: str = "test", progress: bool = True) -> dict:
    """Score a checkpoint on ``split`` and the two baselines; writes eval.json and figures."""
    dataset_dir, run_dir = Path(dataset_dir), Path(run_dir)
    ckpt_path = Path(checkpoint) if checkpoint else default_checkpoint(run_dir)
    if not ckpt_path.exists():
        raise PipelineError(f"{ckpt_path}: no such checkpoint")
    device = pick_device(cfg.device)
    autocast, _ = autocast_for(device, cfg.amp)
    ckpt = load_checkpoint(ckpt_path, device)
    model = RSSNet(width=float(ckpt["config"]["width"])).to(device)
    model.load_state_dict(ckpt["model"])
    model.eval()

    test = ShardDataset(dataset_dir, split, shuffle=False, flips=False)
    train = ShardDataset(dataset_dir, "train", shuffle=False, flips=False)
    if len(test) == 0:
        raise PipelineError(f"{dataset_dir}: the {split} split has no samples")
    resolution = shard_resolution(test)
    width_px = int(test.manifest.get("width_px") or 0)
    figures_dir = run_dir / "figures"
    figures_dir.mkdir(parents=True, exist_ok=True)

    workers = min(cfg.num_workers, len(test.shards))
    conf_full = np.zeros((N_CLASSES, N_CLASSES), np.int64)
    conf_near = np.zeros_like(conf_full)
    mask = None
    hist_full = np.zeros((N_CLASSES, 256), np.int64)      # for the threshold baseline
    hist_near = np.zeros_like(hist_full)
    samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for x, y in tqdm(make_loader(test, cfg.batch_size, workers), desc=f"evaluate ({split})",
                     total=-(-len(test) // cfg.batch_size), disable=not progress):
        if mask is None:
            width_px = width_px or x.shape[-1]
            mask = radius_mask(x.shape[-1], resolution, cfg.foreshortened_radius_m)
        with autocast():
            pred = model(x.to(device)).argmax(1).cpu()
        conf_full += confusion_matrix(y, pred)
        conf_near += confusion_matrix(y, pred, mask=torch.from_numpy(mask))
        hist_full += batch_histogram(x, y)
        hist_near += batch_histogram(x, y, torch.from_numpy(mask))
        for i in range(min(len(x), cfg.eval_figures - len(samples))):
            samples.append((np.round(x[i, 0].numpy() * 255).astype(np.uint8), y[i].numpy(), pred[i].numpy()))

    # Baselines, from the train split's counts (majority) and intensities (threshold).
    pixels = train_class_pixels(train.manifest, N_CLASSES)
    majority = int(np.argmax(pixels))
    commonest = int(np.argmax(pixels[1:]) + 1)
    train_hist = intensity_histograms(train, min(cfg.num_workers, len(train.shards)), progress)
    tau = fit_threshold(train_hist, commonest)
    baselines: dict[str, Any] = {}
    for horizon, hist in (("full", hist_full), ("foreshortened", hist_near)):
        maj = np.zeros((N_CLASSES, N_CLASSES), np.int64)
        maj[:, majority] = hist.sum(1)
        thr = threshold_confusions(hist, commonest)[tau + 1]
        baselines.setdefault("majority", {"class": RADAR_CLASSES[majority]})[horizon] = summary(maj)
        baselines.setdefault("threshold", {"class": RADAR_CLASSES[commonest], "tau": tau})[horizon] = summary(thr)

    result = {
        "checkpoint": str(ckpt_path), "epoch": int(ckpt["epoch"]), "split": split, "samples": len(test),
        "resolution_m": resolution, "width_px": width_px, "class_names": list(RADAR_CLASSES),
        "full": summary(conf_full),
        "foreshortened": {"radius_m": cfg.foreshortened_radius_m, **summary(conf_near)},
        "baselines": baselines,
    }
    plot_confusion(conf_full, f"{split}: full horizon ({width_px * resolution / 2:.0f} m)",
                   figures_dir / "confusion_full.png")
    plot_confusion(conf_near, f"{split}: within {cfg.foreshortened_radius_m:g} m",
                   figures_dir / "confusion_foreshortened.png")
    result["figures"] = ["figures/confusion_full.png", "figures/confusion_foreshortened.png"]
    for i, (radar, target, pred) in enumerate(samples):
        name = f"figures/sample_{i:02d}.png"
        plot_sample(radar, target, pred, f"{split} sample {i}", run_dir / name)
        result["figures"].append(name)
    save_json(run_dir / "eval.json", result)

    rows = [("RSS-Net", result["full"], result["foreshortened"]),
            ("majority", baselines["majority"]["full"], baselines["majority"]["foreshortened"]),
            (f"threshold (tau={tau})", baselines["threshold"]["full"], baselines["threshold"]["foreshortened"])]
    print(f"{split}: {len(test)} samples; mIoU over non-Empty classes (full / within "
          f"{cfg.foreshortened_radius_m:g} m):")
    for name, full, near in rows:
        print(f"  {name:<22} {full['miou_non_empty'] or 0:.3f} / {near['miou_non_empty'] or 0:.3f}"
              f"   (all 7: {full['miou'] or 0:.3f})")
    print(f"wrote {run_dir / 'eval.json'} and {len(result['figures'])} figures in {figures_dir}")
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
    from pipeline.__main__ import run_verb
    sys.exit(run_verb(main, sys.argv[1:]))
