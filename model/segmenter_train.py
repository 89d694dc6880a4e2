"""Train stage 1's DeepLabv3+ (model/deeplab.py) on cached camera images and their simulator
truth, and export it to TorchScript.

Cross-entropy over the 19 trainIds (255 ignored), optionally weighted by 1/sqrt(pixel share)
(capped) so that poles, signs and people count; AdamW with RSS-Net's trainer's schedule (5 %
warm-up, cosine decay to 5 %, ``model.train.lr_at``). Each step's batch and augmentation
(horizontal flip, rescale by a random factor then crop or pad back to the input size,
brightness / contrast) are functions of (seed, step) alone, so a run is deterministic for a
seed at a fixed thread count, and a resumed run continues exactly where it stopped. Every
``checkpoint_every`` steps the model and optimiser go atomically to ``<run_dir>/last.pt``
(plain tensors and values: ``torch.load(..., weights_only=True)``).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from model.config import SegmenterConfig, config_dict
from model.deeplab import N_CLASSES, DeepLabV3Plus, count_parameters
from model.segmenter_data import Arrays
from model.train import autocast_for, lr_at, pick_device, save_checkpoint, save_json, write_atomically
from pipeline.classes import CITYSCAPES_TRAIN_IDS, IGNORE
from pipeline.errors import PipelineError
from pipeline.seeding import rng_for
from pipeline.stages.segmenters import IMAGENET_MEAN, IMAGENET_STD

LAST, TRAIN_JSON = "last.pt", "segmenter_train.json"
# A checkpoint of other values of these cannot be resumed under this config.
TRAINING_KEYS = ("width", "steps", "batch_size", "lr", "weight_decay", "class_weighting", "max_class_weight",
                 "scale_range", "flips", "color_jitter", "seed", "input_size")
_MEAN = torch.from_numpy(IMAGENET_MEAN).view(3, 1, 1)
_STD = torch.from_numpy(IMAGENET_STD).view(3, 1, 1)


def class_pixels(y: np.ndarray) -> np.ndarray:
    """int64 (19,) pixels of each trainId in ``y`` (255 left out)."""
    return np.bincount(y.reshape(-1), minlength=256)[:N_CLASSES].astype(np.int64)


def class_weights(pixels: np.ndarray, cfg: SegmenterConfig) -> np.ndarray:
    """float32 (19,): 1 each (``none``), or 1/sqrt(pixel share) scaled so the average pixel
    weighs 1, capped at ``max_class_weight`` (``sqrt_inverse``); absent classes 0."""
    pixels = np.asarray(pixels, np.float64)
    if cfg.class_weighting == "none":
        return np.ones(N_CLASSES, np.float32)
    share = pixels / max(1.0, pixels.sum())
    w = np.where(share > 0, 1.0 / np.sqrt(np.where(share > 0, share, 1.0)), 0.0)
    w /= max(1e-12, float((share * w).sum()))
    return np.minimum(w, cfg.max_class_weight).astype(np.float32)


def augment(x: torch.Tensor, y: torch.Tensor, rng: np.random.Generator,
            cfg: SegmenterConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """One sample (float (3, H, W) normalised, int64 (H, W)) flipped, rescaled and cropped or
    padded (image: the mean colour, truth: ignore) back to (H, W), brightness / contrast jittered."""
    h, w = y.shape
    if cfg.flips and rng.random() < 0.5:
        x, y = x.flip(-1), y.flip(-1)
    s = float(rng.uniform(*cfg.scale_range))
    sh, sw = max(1, round(h * s)), max(1, round(w * s))
    if (sh, sw) != (h, w):
        x = F.interpolate(x[None], size=(sh, sw), mode="bilinear", align_corners=False)[0]
        y = F.interpolate(y[None, None].float(), size=(sh, sw), mode="nearest")[0, 0].long()
    xo, yo = torch.zeros(3, h, w), torch.full((h, w), IGNORE, dtype=torch.int64)
    top, left = int(rng.integers(0, abs(sh - h) + 1)), int(rng.integers(0, abs(sw - w) + 1))
    src_r = slice(top, top + h) if sh >= h else slice(0, sh)      # crop from the big one ...
    dst_r = slice(0, h) if sh >= h else slice(top, top + sh)      # ... or pad the small one
    src_c = slice(left, left + w) if sw >= w else slice(0, sw)
    dst_c = slice(0, w) if sw >= w else slice(left, left + sw)
    xo[:, dst_r, dst_c], yo[dst_r, dst_c] = x[:, src_r, src_c], y[src_r, src_c]
    if cfg.color_jitter:
        j = cfg.color_jitter
        contrast, brightness = 1 + rng.uniform(-j, j), rng.uniform(-j, j) / 2
        rgb = ((xo * _STD + _MEAN) * contrast + brightness).clamp_(0, 1)
        xo = (rgb - _MEAN) / _STD
    return xo, yo


def batch_at(arrays: Arrays, step: int, cfg: SegmenterConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The augmented batch of ``step``: samples in the order of a permutation per pass over the
    data, both drawn from (seed, pass) and (seed, step)."""
    n, b = len(arrays.y), cfg.batch_size
    idx = []
    for pos in range(step * b, step * b + b):
        epoch, i = divmod(pos, n)
        idx.append(int(rng_for(cfg.seed, "segmenter", "order", str(epoch)).permutation(n)[i]))
    rng = rng_for(cfg.seed, "segmenter", "augment", str(step))
    xs, ys = zip(*(augment(torch.from_numpy(arrays.x[i].astype(np.float32)), torch.from_numpy(arrays.y[i]).long(),
                           rng, cfg) for i in idx))
    return torch.stack(xs), torch.stack(ys)


def load_state(path: Path, device: torch.device | str = "cpu") -> dict:
    """A checkpoint of this trainer, loaded with ``weights_only=True``; anything else is a
    PipelineError naming the file."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            ckpt = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise PipelineError(f"{path}: no segmenter checkpoint (run `python -m model.segmenter train`)") from None
    except Exception as err:  # noqa: BLE001 - torch raises many types for a foreign or damaged file
        raise PipelineError(f"{path}: not a readable segmenter checkpoint ({type(err).__name__})") from None
    if not isinstance(ckpt, dict) or not {"model", "config", "step"} <= set(ckpt):
        raise PipelineError(f"{path}: not a model.segmenter checkpoint (no model/config/step)")
    return ckpt


def _resume(path: Path, cfg: SegmenterConfig, arrays: Arrays, model, optimizer, device) -> tuple[int, list]:
    """(steps done, loss log) of ``last.pt`` loaded into the model and optimiser."""
    ckpt = load_state(path, device)
    want = config_dict(cfg)
    for key in TRAINING_KEYS:
        if ckpt["config"].get(key) != want[key]:
            raise PipelineError(f"{path}: trained with {key} {ckpt['config'].get(key)!r}, config says {want[key]!r}; "
                                "use --fresh to start over")
    if ckpt.get("data_key") != arrays.key:
        raise PipelineError(f"{path}: trained on other images (cache key {ckpt.get('data_key')}, now {arrays.key}); "
                            "use --fresh to start over")
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    print(f"resuming {path} after step {ckpt['step']} (--fresh to start over)", flush=True)
    return int(ckpt["step"]), list(ckpt.get("log", []))


def _state(model, optimizer, step: int, cfg: SegmenterConfig, arrays: Arrays, weights, log) -> dict:
    return {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
            "config": config_dict(cfg), "data_key": arrays.key, "class_weights": [float(v) for v in weights],
            "class_names": list(CITYSCAPES_TRAIN_IDS), "log": log}


def train(cfg: SegmenterConfig, arrays: Arrays, *, fresh: bool = False, progress: bool = True) -> dict[str, Any]:
    """Train (or resume) to ``cfg.steps``; the summary also written to ``<run_dir>/segmenter_train.json``."""
    run_dir = Path(cfg.run_dir)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device)
    autocast, amp_dtype = autocast_for(device, cfg.amp)
    torch.manual_seed(cfg.seed)
    model = DeepLabV3Plus(width=cfg.width).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    pixels = class_pixels(arrays.y)
    weights = class_weights(pixels, cfg)
    loss_weight = torch.from_numpy(weights).to(device)
    start, log = 0, []
    if (run_dir / LAST).exists() and not fresh:
        start, log = _resume(run_dir / LAST, cfg, arrays, model, optimizer, device)
    print(f"DeepLabv3+ width {cfg.width}: {count_parameters(model):,} parameters; {len(arrays.y)} images of "
          f"{arrays.y.shape[1]}x{arrays.y.shape[2]}; {cfg.steps} steps of {cfg.batch_size} on {device}", flush=True)
    if start >= cfg.steps:
        print(f"already trained for {start} steps (segmenter.steps = {cfg.steps}); nothing to do "
              "(--fresh to start over)")
    model.train()
    bar = tqdm(range(start, cfg.steps), total=cfg.steps, initial=start, desc="train", disable=not progress,
               dynamic_ncols=True)
    t0, window = time.perf_counter(), []
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, cfg.steps, cfg.lr)
        x, y = batch_at(arrays, step, cfg)
        x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)
        with autocast():
            logits = model(x)
        loss = F.cross_entropy(logits.float(), y, weight=loss_weight, ignore_index=IGNORE)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        window.append(float(loss.detach()))
        done = step + 1 - start
        rate = done * cfg.batch_size / (time.perf_counter() - t0)
        bar.set_postfix(loss=f"{np.mean(window):.3f}", img_s=f"{rate:.1f}")
        if (step + 1) % 20 == 0 or step + 1 == cfg.steps:
            log.append({"step": step + 1, "loss": float(np.mean(window))})
            window = []
        if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps:
            save_checkpoint(run_dir / LAST, _state(model, optimizer, step + 1, cfg, arrays, weights, log))
    bar.close()
    seconds = time.perf_counter() - t0
    summary = {"config": config_dict(cfg), "parameters": count_parameters(model), "images": len(arrays.y),
               "device": str(device), "steps_run": cfg.steps - start, "train_seconds": seconds,
               "images_per_s": (cfg.steps - start) * cfg.batch_size / max(seconds, 1e-9),
               "class_pixels": dict(zip(CITYSCAPES_TRAIN_IDS, pixels.tolist())),
               "class_weights": dict(zip(CITYSCAPES_TRAIN_IDS, map(float, weights))), "loss": log,
               "data_key": arrays.key}
    if start < cfg.steps or not (run_dir / TRAIN_JSON).exists():   # a rerun with nothing to do keeps the record
        save_json(run_dir / TRAIN_JSON, summary)
    return summary


def trained_model(cfg: SegmenterConfig, path: Path | None = None) -> tuple[DeepLabV3Plus, dict]:
    """The network of ``<run_dir>/last.pt`` (eval mode, CPU) and its checkpoint."""
    path = Path(cfg.run_dir) / LAST if path is None else Path(path)
    ckpt = load_state(path)
    model = DeepLabV3Plus(width=float(ckpt["config"]["width"]))
    model.load_state_dict(ckpt["model"])
    if ckpt["step"] < int(ckpt["config"]["steps"]):
        print(f"warning: {path} holds step {ckpt['step']} of {ckpt['config']['steps']} (training unfinished)")
    return model.eval(), ckpt


def export(cfg: SegmenterConfig, model: torch.nn.Module | None = None) -> Path:
    """TorchScript of the trained network, written atomically to ``cfg.out`` (and what it is,
    in ``<out>.json``); the torchscript backend's cache of that file is cleared."""
    from pipeline.stages.segmenters import load_torchscript

    ckpt: dict = {}
    if model is None:
        model, ckpt = trained_model(cfg)
    scripted = torch.jit.script(model.cpu().eval())
    out = Path(cfg.out)
    write_atomically(out, lambda p: torch.jit.save(scripted, str(p)))
    load_torchscript.cache_clear()
    info = {"network": "DeepLabv3+ (model/deeplab.py), MobileNetV2 backbone, output stride 16",
            "width": cfg.width, "parameters": count_parameters(model), "input_size": list(cfg.input_size),
            "classes": list(CITYSCAPES_TRAIN_IDS), "step": ckpt.get("step"), "train_seeds": list(cfg.train_seeds),
            "preprocess": "pipeline.stages.segmenters.preprocess: bilinear resize to input_size, ImageNet mean/std",
            "stage_1": f"stages.segment: backend torchscript, checkpoint {out}, input_size {list(cfg.input_size)}"}
    save_json(out.with_suffix(".json"), info)
    print(f"exported {out} ({out.stat().st_size / 1e6:.1f} MB, {info['parameters']:,} parameters)", flush=True)
    return out
