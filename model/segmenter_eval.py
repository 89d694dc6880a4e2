"""Score the exported segmenter on the held-out drives' images, at full image size, through
``pipeline.stages.segmenters.segment_images_torchscript`` (exactly what stage 1 writes), against
the simulator's truth; the oracle backend (the truth with stage 1's configured noise) is scored
on the same images beside it.

Writes ``<run_dir>/segmenter_eval.json`` (confusion matrices, per-class IoU, mIoU over the
classes present in the truth, pixel accuracy), ``segmenter_eval.md`` (the table) and
``confusion.png`` (row-normalised: each true class's pixels by predicted class).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from model.config import SegmenterConfig
from model.deeplab import N_CLASSES
from model.metrics import confusion_matrix, iou_per_class, json_float, row_normalised
from model.segmenter_data import heldout_frame_list, load_frame
from model.train import save_json, write_atomically
from pipeline.classes import CITYSCAPES_TRAIN_IDS
from pipeline.seeding import rng_for

EVAL_JSON, EVAL_MD, CONFUSION_PNG = "segmenter_eval.json", "segmenter_eval.md", "confusion.png"


def scores(conf: np.ndarray) -> dict[str, Any]:
    """Per-class IoU (None where a class is neither in the truth nor predicted), mIoU over the
    classes present in the truth, pixel accuracy, pixels per true class."""
    iou = iou_per_class(conf)
    present = conf.sum(1) > 0
    return {"iou": {n: json_float(v) for n, v in zip(CITYSCAPES_TRAIN_IDS, iou)},
            "miou": json_float(float(np.mean(np.nan_to_num(iou[present])))) if present.any() else None,
            "pixel_accuracy": json_float(np.trace(conf) / max(1, conf.sum())),
            "pixels": {n: int(v) for n, v in zip(CITYSCAPES_TRAIN_IDS, conf.sum(1))},
            "confusion": conf.tolist()}


def segment_batch(images: list[np.ndarray], model_path: Path, cfg: SegmenterConfig, device: str,
                  half: bool) -> list[np.ndarray]:
    from pipeline.stages.segmenters import segment_images_torchscript

    return segment_images_torchscript(images, str(model_path), device=device, half=half,
                                      input_size=cfg.input_size, batch_size=cfg.eval_batch_size)


def evaluate(cfg: SegmenterConfig, drives: Sequence[Path], *, model_path: Path | None = None,
             oracle_params: Any = None, device: str = "cpu", half: bool = False, seed: int = 0,
             progress: bool = True) -> dict[str, Any]:
    """Confusions of the network (and of the oracle with ``oracle_params``, a segment
    ``Params``, when given) over the held-out frames of ``drives``; writes the reports."""
    from pipeline.stages import segment

    model_path = Path(cfg.out) if model_path is None else Path(model_path)
    frames = heldout_frame_list(cfg, drives)
    conf = np.zeros((N_CLASSES, N_CLASSES), np.int64)
    oracle_conf = conf.copy()
    t_net = 0.0
    bar = tqdm(total=len(frames), desc="evaluate", unit="img", disable=not progress, dynamic_ncols=True)
    for start in range(0, len(frames), cfg.eval_batch_size):
        chunk = frames[start:start + cfg.eval_batch_size]
        loaded = [load_frame(f) for f in chunk]
        t0 = time.perf_counter()
        preds = segment_batch([rgb for rgb, _ in loaded], model_path, cfg, device, half)
        t_net += time.perf_counter() - t0
        for frame, (_, truth), pred in zip(chunk, loaded, preds):
            conf += confusion_matrix(truth, pred, N_CLASSES)
            if oracle_params is not None:
                key = segment.item_key(frame.drive.name, frame.camera, frame.timestamp)
                noisy = segment._undistorted_label(segment.oracle_label(
                    frame.truth, oracle_params, rng_for(seed, segment.NAME, key)), frame.meta)
                oracle_conf += confusion_matrix(truth, noisy, N_CLASSES)
        bar.update(len(chunk))
    bar.close()
    result = {"model": str(model_path), "images": len(frames), "drives": [str(d) for d in drives],
              "input_size": list(cfg.input_size), "device": device, "half": half,
              "images_per_s_full_size": len(frames) / max(t_net, 1e-9),
              "network": scores(conf), "oracle": scores(oracle_conf) if oracle_params is not None else None}
    write_reports(Path(cfg.run_dir), result)
    return result


def table(result: dict[str, Any]) -> str:
    """The markdown table of per-class IoU (classes present in the held-out truth)."""
    net, oracle = result["network"], result.get("oracle")
    total = max(1, sum(net["pixels"].values()))
    head = "| trainId | class | pixel share | IoU |" + (" oracle IoU |" if oracle else "")
    lines = [head, "|---:|---|---:|---:|" + ("---:|" if oracle else "")]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for i, name in enumerate(CITYSCAPES_TRAIN_IDS):
        if net["pixels"][name] == 0:
            continue
        row = f"| {i} | {name} | {100 * net['pixels'][name] / total:.2f} % | {fmt(net['iou'][name])} |"
        lines.append(row + (f" {fmt(oracle['iou'][name])} |" if oracle else ""))
    for label, key in (("**mIoU** (present classes)", "miou"), ("pixel accuracy", "pixel_accuracy")):
        lines.append(f"| | {label} | | {fmt(net[key])} |" + (f" {fmt(oracle[key])} |" if oracle else ""))
    return "\n".join(lines)


def write_reports(run_dir: Path, result: dict[str, Any]) -> None:
    save_json(run_dir / EVAL_JSON, result)
    text = (f"# Segmenter on held-out simulated images\n\n{result['images']} images of "
            f"{', '.join(Path(d).name for d in result['drives'])} at full size, model {result['model']} "
            f"(input {result['input_size'][0]} x {result['input_size'][1]})\n\n{table(result)}\n")
    write_atomically(run_dir / EVAL_MD, lambda p: p.write_text(text, encoding="utf-8"))
    write_atomically(run_dir / CONFUSION_PNG, lambda p: confusion_png(p, np.array(result["network"]["confusion"])))


def confusion_png(path: Path, conf: np.ndarray) -> None:
    """Row-normalised confusion of the classes present in the truth (rows) or predicted (columns)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keep = np.flatnonzero((conf.sum(1) > 0) | (conf.sum(0) > 0))
    m = row_normalised(conf)[np.ix_(keep, keep)]
    names = [CITYSCAPES_TRAIN_IDS[i] for i in keep]
    fig, ax = plt.subplots(figsize=(1 + 0.5 * len(keep), 0.8 + 0.45 * len(keep)))
    im = ax.imshow(m, vmin=0, vmax=1, cmap="viridis")
    for r in range(len(keep)):
        for c in range(len(keep)):
            if m[r, c] >= 0.01:
                ax.text(c, r, f"{m[r, c]:.2f}", ha="center", va="center", fontsize=6,
                        color="black" if m[r, c] > 0.5 else "white")
    ax.set_xticks(range(len(keep)), names, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(keep)), names, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true (row-normalised)")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)
