"""Train RSS-Net on the shards: ``python -m model.train --config stages.yaml [--key value ...]``.

A trainer to read in one sitting (after nanoGPT's train.py): AdamW with a short warm-up and a
cosine decay, autocast on CUDA (bf16 where supported, else fp16 with a GradScaler), a tqdm bar
with loss and samples/s, validation on the val split each epoch, and after every epoch an
atomic checkpoint ``<paths.runs>/<run_name>/last.pt`` (+ ``best.pt`` by val mIoU) and
``metrics.json``. A rerun resumes from ``last.pt`` (same data order: it is a function of
(seed, epoch)); ``--fresh`` starts over. Any field of TrainConfig can be overridden, e.g.
``--epochs 2 --width 0.5``. Checkpoints hold only tensors and plain Python values, so they load
with ``torch.load(path, weights_only=True)``. On CPU the same seed gives the same weights.

Options for measurements (issue 12; all off by default, which trains exactly as before):
``target: truth`` fits the shards' visible truth instead of the weak labels (255 ignored, class
weights from the manifest's train-split ``truth_class_pixels``); ``input_scans: n`` feeds the
newest n channels only (see ``select_scans``); ``drives: n`` trains and validates on the
samples of the first n sequences only (class weights from their index.parquet pixel counts);
``max_steps: n`` is a fixed number of updates whatever the data size (the cosine schedule spans
n steps; the last epoch is cut short).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from model.config import TrainConfig, config_dict
from model.data import ShardDataset, make_loader
from model.losses import weighted_cross_entropy
from model.metrics import confusion_matrix, iou_per_class, json_float, mean_iou
from model.rssnet import N_CLASSES, RSSNet, count_parameters
from model.run_dir import BEST, LAST, METRICS, set_aside_other_dataset
from model.train_data import Data, open_data
from pipeline.classes import RADAR_CLASSES
from pipeline.errors import PipelineError

WARMUP_FRACTION, FINAL_LR_FRACTION = 0.05, 0.05


# ---------------------------------------------------------------- small helpers
def pick_device(name: str) -> torch.device:
    """auto -> cuda when available, else cpu; cuda without a GPU is an error."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise PipelineError("train.device is cuda but torch sees no GPU (use auto or cpu)")
    return torch.device(name)


def autocast_for(device: torch.device, enabled: bool) -> tuple[Any, torch.dtype | None]:
    """(a context-manager factory, dtype) for mixed precision; off on CPU."""
    if device.type != "cuda" or not enabled:
        return contextlib.nullcontext, None
    dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return (lambda: torch.autocast(device_type="cuda", dtype=dtype)), dtype


def memory_format_for(device: torch.device) -> torch.memory_format:
    """The layout of the model and its inputs: channels-last (NHWC) on CPU, where oneDNN's
    convolutions (most of a step) make a training step 1.08-1.27x faster at width 0.25 than
    the default layout (``make bench``'s model rows, quiet and loaded machine); CUDA keeps the
    default layout its amp path was measured with."""
    return torch.channels_last if device.type == "cpu" else torch.contiguous_format


def lr_at(step: int, total: int, base: float) -> float:
    """Linear warm-up over the first 5% of steps, then cosine decay to 5% of ``base``."""
    warmup = max(1, int(WARMUP_FRACTION * total))
    if step < warmup:
        return base * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (FINAL_LR_FRACTION + (1 - FINAL_LR_FRACTION) * 0.5 * (1 + math.cos(math.pi * progress)))


def write_atomically(path: Path, write) -> None:
    """Call ``write(tmp_path)``, then rename into place: never a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_json(path: Path, obj: Any) -> None:
    write_atomically(path, lambda p: p.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8"))


def save_checkpoint(path: Path, ckpt: dict) -> None:
    write_atomically(path, lambda p: torch.save(ckpt, p))


CHECKPOINT_KEYS = ("model", "config", "epoch")


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """A checkpoint written by this trainer (``weights_only=True``: no pickled code). Anything
    else (random bytes, a truncated file, other pickles, a dict without the trainer's keys) is a
    PipelineError naming the file; torch's own message is not passed on (it may advise
    ``weights_only=False``, which would run whatever code the file holds)."""
    path = Path(path)
    try:
        with warnings.catch_warnings():             # torch's unpickler warnings about foreign files
            warnings.simplefilter("ignore", UserWarning)
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise PipelineError(f"{path}: no such checkpoint") from None
    except Exception as e:  # noqa: BLE001 - torch raises RuntimeError, UnpicklingError, EOFError, ...
        what = ("not a zip archive: truncated, or not a torch checkpoint" if "zip" in str(e).lower()
                else f"{type(e).__name__}: not a checkpoint of plain tensors and values, or a damaged one")
        raise PipelineError(f"{path}: not a readable model.train checkpoint ({what})") from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise PipelineError(f"{path}: not a model.train checkpoint (no {', '.join(map(repr, missing))})")
    return ckpt


def select_scans(x: torch.Tensor, input_scans: int | None) -> torch.Tensor:
    """The newest ``input_scans`` channels of a (B, C, H, W) batch (all for None).

    Channel 0 of a stacked sample is the newest scan in its own frame at its own timestamp
    (pipeline/stages/stack.py: ``_stack_radar`` moves every scan into the frame of
    ``timestamps[0]``, the newest, and channel 0's per-azimuth poses depend on that scan alone;
    the label and truth are sampled with the newest scan's resampler and an rng keyed by the
    item, i.e. the newest timestamp). So ``x[:, :1]`` is exactly the input ``stack.scans: 1``
    makes for the same sample, with the same label and truth. A ``scans: 1`` dataset would
    differ only in holding each drive's first two scans as well, which, as the split squares
    are balanced by sample counts, may move squares between splits: the slice keeps the samples
    and splits identical and needs no second dataset."""
    if input_scans is None:
        return x
    if input_scans > x.shape[1]:
        raise PipelineError(f"train.input_scans is {input_scans} but the samples hold {x.shape[1]} scans")
    return x[:, :input_scans]


def batch_xy(batch: Any, cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(input, target) of a loader batch: target = the label, or the truth for ``target: truth``
    (a dataset opened with truth yields (radar, label, truth))."""
    x, y, *rest = batch
    if cfg.target == "truth":
        y = rest[0]
    return select_scans(x, cfg.input_scans), y


def in_channels(cfg: TrainConfig | dict) -> int:
    """The network's input channels for a config (or a checkpoint's config dict)."""
    n = cfg.get("input_scans") if isinstance(cfg, dict) else cfg.input_scans
    return 3 if n is None else int(n)


@torch.no_grad()
def validation_loss(model: torch.nn.Module, loader, loss_fn, device: torch.device, autocast,
             cfg: TrainConfig | None = None) -> dict:
    """Loss and confusion matrix over one pass of ``loader`` (input and target by ``cfg``)."""
    model.eval()
    conf = np.zeros((N_CLASSES, N_CLASSES), np.int64)
    loss_sum, n = 0.0, 0
    for batch in loader:
        x, y = batch_xy(batch, cfg) if cfg is not None else batch
        x = x.to(device, non_blocking=True, memory_format=memory_format_for(device))
        y = y.to(device, non_blocking=True)
        with autocast():
            logits = model(x)
        loss_sum += float(loss_fn(logits.float(), y)) * len(x)
        n += len(x)
        conf += confusion_matrix(y, logits.argmax(1))
    model.train()
    return {"loss": loss_sum / max(1, n), "confusion": conf}


# ---------------------------------------------------------------- the trainer
def step_budget(cfg: TrainConfig, n_train: int) -> tuple[int, int, int]:
    """(steps per epoch, total steps, epochs): ``max_steps`` fixes the steps, else ``epochs``."""
    steps_per_epoch = math.ceil(n_train / cfg.batch_size)
    if cfg.max_steps is not None:                       # a fixed budget: epochs follow the steps
        return steps_per_epoch, cfg.max_steps, math.ceil(cfg.max_steps / steps_per_epoch)
    return steps_per_epoch, cfg.epochs * steps_per_epoch, cfg.epochs


def resume(cfg: TrainConfig, run_dir: Path, device: torch.device, model, optimizer, scaler,
           metrics: dict) -> tuple[int, float]:
    """Load ``last.pt`` into the model, optimiser and scaler (and the metrics of the epochs it
    holds); (epochs done, best val mIoU). A checkpoint of another width/input/target/drives/crop or
    one that does not fit is an error suggesting ``--fresh``."""
    last_path = run_dir / LAST
    try:
        ckpt = load_checkpoint(last_path, device)
    except PipelineError as err:
        raise PipelineError(f"{err}; cannot resume from it: use --fresh to start over") from None
    if ckpt["config"]["width"] != cfg.width:
        raise PipelineError(f"{last_path}: was trained with width {ckpt['config']['width']}, "
                            f"config says {cfg.width}; use --fresh to start over")
    for key in ("input_scans", "target", "drives", "crop_px"):
        if ckpt["config"].get(key, TrainConfig.__dataclass_fields__[key].default) != getattr(cfg, key):
            raise PipelineError(f"{last_path}: was trained with {key} {ckpt['config'].get(key)!r}, config says "
                                f"{getattr(cfg, key)!r}; use --fresh to start over")
    try:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
    except (RuntimeError, KeyError, TypeError, ValueError) as e:
        raise PipelineError(f"{last_path}: its weights or optimiser state do not fit this run "
                            f"({str(e).splitlines()[0][:160]}); use --fresh to start over") from None
    if ckpt.get("scaler"):
        scaler.load_state_dict(ckpt["scaler"])
    start_epoch = int(ckpt["epoch"])
    best = ckpt["best_val_miou"] if ckpt.get("best_val_miou") is not None else -math.inf
    if (run_dir / METRICS).exists():
        old = json.loads((run_dir / METRICS).read_text(encoding="utf-8"))
        metrics["epochs"] = [e for e in old.get("epochs", []) if e["epoch"] < start_epoch]
        metrics["best"] = old.get("best")
    print(f"resuming {last_path} after epoch {start_epoch} (--fresh to start over)")
    return start_epoch, best


def train_epoch(cfg: TrainConfig, model, optimizer, scaler, loss_fn, autocast, device: torch.device, data: Data,
                epoch: int, budget: tuple[int, int, int], progress: bool) -> dict[str, Any]:
    """One epoch of updates (cut short where ``max_steps`` ends); its record for metrics.json."""
    steps_per_epoch, total_steps, n_epochs = budget
    loader = make_loader(data.train, cfg.batch_size, cfg.num_workers, pin_memory=device.type == "cuda")
    steps = min(steps_per_epoch, total_steps - epoch * steps_per_epoch)
    bar = tqdm(loader, total=steps, desc=f"epoch {epoch + 1}/{n_epochs}", disable=not progress, dynamic_ncols=True)
    loss_sum, seen, t0 = 0.0, 0, time.perf_counter()
    # max_steps may end the last epoch early (islice fetches no batch beyond it).
    for i, batch in enumerate(bar if steps == steps_per_epoch else itertools.islice(bar, steps)):
        x, y = batch_xy(batch, cfg)
        lr = lr_at(epoch * steps_per_epoch + i, total_steps, cfg.lr)
        for group in optimizer.param_groups:
            group["lr"] = lr
        x = x.to(device, non_blocking=True, memory_format=memory_format_for(device))
        y = y.to(device, non_blocking=True)
        with autocast():
            loss = loss_fn(model(x).float(), y)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        loss_sum += float(loss.detach()) * len(x)
        seen += len(x)
        bar.set_postfix(loss=f"{loss_sum / seen:.4f}", samples_s=f"{seen / (time.perf_counter() - t0):.1f}")
    bar.close()
    train_time = time.perf_counter() - t0
    record: dict[str, Any] = {"epoch": epoch, "train_loss": loss_sum / max(1, seen),
                              "samples_per_s": seen / train_time, "train_time_s": train_time, "lr_end": lr}
    if cfg.max_steps is not None:
        record["steps_end"] = epoch * steps_per_epoch + steps
    return record


def validation_record(cfg: TrainConfig, model, loss_fn, autocast, device: torch.device, val_ds: ShardDataset) -> dict:
    """val loss, mIoU (all classes and non-Empty) and per-class IoU of one pass over val."""
    val = validation_loss(model, make_loader(val_ds, cfg.batch_size, min(cfg.num_workers, len(val_ds.shards))),
                          loss_fn, device, autocast, cfg)
    iou = iou_per_class(val["confusion"])
    return dict(val_loss=val["loss"], val_miou=json_float(mean_iou(val["confusion"])),
                val_miou_non_empty=json_float(mean_iou(val["confusion"], skip_empty=True)),
                val_iou={n: json_float(v) for n, v in zip(RADAR_CLASSES, iou)})


def checkpoint(cfg: TrainConfig, model, optimizer, scaler, epoch: int, best: float, data: Data) -> dict:
    """What ``last.pt`` (and ``best.pt``) hold after ``epoch``: tensors and plain values only."""
    return {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "scaler": scaler.state_dict() if scaler.is_enabled() else None,
            "epoch": epoch + 1, "config": config_dict(cfg),
            "data_state": {"seed": cfg.seed, "next_epoch": epoch + 1,
                           "order": "shard order + in-shard permutation + flips by (seed, epoch)"},
            "best_val_miou": None if best == -math.inf else float(best),
            "class_weights": data.weights.tolist(), "class_names": list(RADAR_CLASSES),
            "dataset_fingerprint": data.train.manifest.fingerprint,
            "input_size": data.size}


def train(cfg: TrainConfig, dataset_dir: str | Path, run_dir: str | Path, *, fresh: bool = False,
          progress: bool = True) -> dict:
    """Train (or resume) one run; returns the metrics dict also written to metrics.json."""
    dataset_dir, run_dir = Path(dataset_dir), Path(run_dir)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device)
    autocast, amp_dtype = autocast_for(device, cfg.amp)
    torch.manual_seed(cfg.seed)
    data = open_data(cfg, dataset_dir)
    loss_fn = weighted_cross_entropy(data.weights, device, unlabelled_weight=cfg.unlabelled_weight)
    model = RSSNet(width=cfg.width, in_ch=in_channels(cfg)).to(device, memory_format=memory_format_for(device))
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    budget = step_budget(cfg, len(data.train))
    _, total_steps, n_epochs = budget

    metrics: dict[str, Any] = {
        "run_name": cfg.run_name, "config": config_dict(cfg),
        "dataset": {"dir": str(dataset_dir), "fingerprint": data.train.manifest.fingerprint},
        "parameters": count_parameters(model), "input_size": data.size, "device": str(device),
        "amp": str(amp_dtype).replace("torch.", "") if amp_dtype else None,
        "class_pixels_train": data.pixels.tolist(), "class_weights": data.weights.tolist(),
        "class_names": list(RADAR_CLASSES), "epochs": [], "best": None,
    }
    if cfg.drives is not None or cfg.max_steps is not None or cfg.target != "labels" or cfg.input_scans is not None:
        metrics.update(train_samples=len(data.train), val_samples=len(data.val), total_steps=total_steps,
                       target=cfg.target, input_channels=in_channels(cfg),
                       sequences=None if data.selection is None else list(data.selection.sequences))
    start_epoch, best = 0, -math.inf
    if fresh and (run_dir / BEST).exists():
        (run_dir / BEST).unlink()                       # a stale best.pt would outlive the new run
    if (run_dir / LAST).exists() and not fresh:           # labels changed since: a new run
        with contextlib.suppress(PipelineError):               # (an unreadable one: resume says so)
            set_aside_other_dataset(run_dir, load_checkpoint(run_dir / LAST).get("dataset_fingerprint"),
                                    str(data.train.manifest.fingerprint))
    if (run_dir / LAST).exists() and not fresh:
        start_epoch, best = resume(cfg, run_dir, device, model, optimizer, scaler, metrics)
    print(f"RSS-Net width {cfg.width}: {metrics['parameters']:,} parameters; {len(data.train)} train / "
          f"{len(data.val)} val samples of {data.size}x{data.size} px; device {device}"
          + (f" ({metrics['amp']} autocast)" if amp_dtype else ""))
    if "total_steps" in metrics:
        print(f"target {cfg.target}, {in_channels(cfg)} input channel(s), "
              + (f"random {cfg.crop_px}x{cfg.crop_px} crops, " if cfg.crop_px else "")
              + f"{total_steps} steps over {n_epochs} epoch(s)"
              + (f"; drives: {', '.join(data.selection.sequences)}" if data.selection is not None else ""))
    if start_epoch >= n_epochs:
        budget_txt = f"train.max_steps = {cfg.max_steps}" if cfg.max_steps is not None else f"train.epochs = {cfg.epochs}"
        print(f"already trained for {start_epoch} epoch(s) ({budget_txt}); nothing to do")
        return metrics
    if len(data.val) == 0:
        print("the val split is empty: skipping validation (best.pt is not written)")

    model.train()
    for epoch in range(start_epoch, n_epochs):
        data.train.set_epoch(epoch)
        record = train_epoch(cfg, model, optimizer, scaler, loss_fn, autocast, device, data, epoch, budget, progress)
        if len(data.val):
            record.update(validation_record(cfg, model, loss_fn, autocast, device, data.val))
        metrics["epochs"].append(record)
        val_miou = record.get("val_miou")
        is_best = val_miou is not None and val_miou > best
        if is_best:
            best = val_miou
            metrics["best"] = {"epoch": epoch, "val_miou": val_miou}
        ckpt = checkpoint(cfg, model, optimizer, scaler, epoch, best, data)
        save_checkpoint(run_dir / LAST, ckpt)
        if is_best:
            save_checkpoint(run_dir / BEST, ckpt)
        save_json(run_dir / METRICS, metrics)
        msg = f"epoch {epoch + 1}/{n_epochs}: loss {record['train_loss']:.4f}, {record['samples_per_s']:.1f} samples/s"
        if val_miou is not None:
            msg += f", val mIoU {val_miou:.3f} (non-Empty {record['val_miou_non_empty'] or 0:.3f})"
        print(msg + (" *best*" if is_best else ""), flush=True)
    return metrics


def load_train_config(path: str | Path, overrides: list[str] | None = None) -> tuple[TrainConfig, Path, Path]:
    """stages.yaml -> (its ``train:`` with the command-line ``--key value`` overrides, the dataset
    dir ``<paths.shards>/<dataset.name>``, the runs dir ``<paths.runs>``), all checked by
    pipeline.config (the raw drives need not exist: shards may have been pulled)."""
    from pipeline.config import load_config, with_overrides
    config = load_config(path, check_paths=False)
    return with_overrides(config.train, overrides or []), config.dataset_dir, config.paths.runs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.train", description=__doc__.split("\n")[0],
                                     epilog="Any train.* key of stages.yaml overrides as --key value.",
                                     allow_abbrev=False)
    parser.add_argument("--config", default="stages.yaml", help="stages.yaml (default: %(default)s)")
    parser.add_argument("--fresh", action="store_true", help="ignore last.pt and start over")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args, overrides = parser.parse_known_args(argv)
    cfg, dataset_dir, runs_dir = load_train_config(args.config, overrides)
    train(cfg, dataset_dir, runs_dir / cfg.run_name, fresh=args.fresh, progress=not args.no_progress)
    return 0


if __name__ == "__main__":
    from pipeline.errors import run_verb
    sys.exit(run_verb(main, sys.argv[1:]))
