"""Calibrate the oracle segmenter against a real network: choose ``oracle_bloat_px``,
``oracle_edge_noise`` and ``oracle_swap_prob`` so that the oracle's confusion on held-out
images matches the network's, and say how close it gets.

Why: on synthetic drives stage 1 defaults to the oracle (the simulator's truth with seeded
noise). It stands for a real network only if its errors look like one's. Given pairs of
(truth, network prediction) at the image size stage 1 writes, every combination of a grid of
oracle settings corrupts the same truths, and the settings whose row-normalised confusion is
nearest the network's win. The distance is the mean over true classes of the total-variation
distance between the two rows (each class counts alike, so thin classes matter as much as road).
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from model.metrics import confusion_matrix, iou_per_class, row_normalised

N_TRAIN_IDS = 19
MIN_CLASS_PIXELS = 2000          # a true class with fewer pixels is too noisy to compare
# 48 settings around stages.yaml's (2, 0.3, 0.02): each costs ~25 ms an image (104 held-out images)
DEFAULT_GRID = {"bloat_px": (0, 1, 2, 4), "edge_noise": (0.0, 0.3, 1.0), "swap_prob": (0.0, 0.02, 0.1, 0.3)}
FIT_JSON, FIT_MD = "oracle_fit.json", "oracle_fit.md"


@dataclass(frozen=True)
class OracleSetting:
    """One oracle noise setting (the names of segment's ``oracle_*`` keys without the prefix)."""
    bloat_px: int
    edge_noise: float
    swap_prob: float


def confusion19(truth: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """19 x 19 trainId counts (rows truth, columns prediction); truth 255 and predictions
    outside the 19 trainIds are left out."""
    keep = (pred < N_TRAIN_IDS) & (truth < N_TRAIN_IDS)
    return confusion_matrix(truth[keep], pred[keep], n_classes=N_TRAIN_IDS)


def compared_classes(reference: np.ndarray, min_pixels: int = MIN_CLASS_PIXELS) -> np.ndarray:
    """The true classes with at least ``min_pixels`` pixels in ``reference``."""
    return np.nonzero(np.asarray(reference).sum(1) >= min_pixels)[0]


def confusion_distance(a: np.ndarray, b: np.ndarray, classes: Sequence[int]) -> float:
    """Mean over ``classes`` of the total-variation distance (half the L1) between the
    row-normalised rows of confusions ``a`` and ``b``: 0 = the same errors, 1 = disjoint."""
    ra, rb = row_normalised(a), row_normalised(b)
    idx = np.asarray(list(classes), dtype=np.int64)
    if not len(idx):
        raise ValueError("no class to compare (every class has too few pixels)")
    return float(0.5 * np.abs(ra[idx] - rb[idx]).sum(1).mean())


def oracle_confusion(truths: Sequence[np.ndarray], setting: OracleSetting, seed: int = 0) -> np.ndarray:
    """The oracle's 19 x 19 confusion over ``truths`` at ``setting`` (image i drawn with
    seed (seed, i), so every setting sees the same random streams)."""
    from pipeline.stages import oracle

    total = np.zeros((N_TRAIN_IDS, N_TRAIN_IDS), np.int64)
    for i, truth in enumerate(truths):
        noisy = oracle.corrupt(truth, bloat_px=setting.bloat_px, edge_fraction=setting.edge_noise,
                               swap_prob=setting.swap_prob, rng=np.random.default_rng([seed, i]))
        total += confusion19(truth, noisy)
    return total


def grid_settings(grid: dict[str, Sequence] | None = None) -> list[OracleSetting]:
    """Every combination of ``grid`` (DEFAULT_GRID where None)."""
    g = DEFAULT_GRID if grid is None else grid
    return [OracleSetting(int(b), float(e), float(s))
            for b, e, s in itertools.product(g["bloat_px"], g["edge_noise"], g["swap_prob"])]


def fit_oracle(truths: Sequence[np.ndarray], network: np.ndarray, settings: Iterable[OracleSetting],
               *, seed: int = 0, progress: bool = False) -> list[tuple[OracleSetting, float]]:
    """(setting, distance to the network's confusion ``network``) for every setting, nearest
    first (ties keep the settings' order)."""
    settings = list(settings)
    classes = compared_classes(network)
    if progress:
        from tqdm import tqdm
        settings_iter = tqdm(settings, desc="oracle settings", unit="setting")
    else:
        settings_iter = settings
    scored = [(s, confusion_distance(oracle_confusion(truths, s, seed), network, classes))
              for s in settings_iter]
    return sorted(scored, key=lambda sd: sd[1])


def per_class_table(confusions: dict[str, np.ndarray], names: Sequence[str],
                    classes: Sequence[int]) -> list[str]:
    """Markdown rows: per compared class, IoU and recall (row diagonal) under each confusion."""
    cols = list(confusions)
    head = "| class | " + " | ".join(f"{c} IoU / recall" for c in cols) + " |"
    rows = [head, "|---|" + "---|" * len(cols)]
    stats = {c: (iou_per_class(m), np.diag(row_normalised(m))) for c, m in confusions.items()}
    for k in classes:
        cells = [f"{stats[c][0][k]:.3f} / {stats[c][1][k]:.3f}" for c in cols]
        rows.append(f"| {names[k]} | " + " | ".join(cells) + " |")
    return rows


def summary(scored: list[tuple[OracleSetting, float]], current: OracleSetting,
            current_distance: float) -> dict:
    """JSON-ready: the best setting, its distance, the current setting's, the five nearest."""
    best, dist = scored[0]
    return {"best": asdict(best), "best_distance": dist, "current": asdict(current),
            "current_distance": current_distance,
            "nearest": [dict(asdict(s), distance=d) for s, d in scored[:5]]}


def heldout_truths(cfg) -> list[np.ndarray]:
    """The truth of every held-out frame the segmenter's evaluation scored, as stage 1 sees it
    (undistorted; the identity on simulated drives)."""
    from model import segmenter_data as data
    from pipeline.stages import segment

    drives = data.ensure_drives(cfg, cfg.heldout_seeds, progress=False)
    return [segment._undistorted_label(segment.read_truth(f.truth), f.meta)
            for f in data.heldout_frame_list(cfg, drives)]


def report(fit: dict, confusions: dict[str, np.ndarray]) -> str:
    """The markdown of ``oracle_fit.md``: the settings and their distances, then per class."""
    from pipeline.classes import CITYSCAPES_TRAIN_IDS

    b, c = fit["best"], fit["current"]
    lines = ["# The oracle calibrated against the segmenter (held-out images)", "",
             f"distance = mean over true classes of the total-variation distance between "
             f"row-normalised confusions (0 = the same errors)", "",
             "| oracle setting | bloat_px | edge_noise | swap_prob | distance to the network |",
             "|---|---:|---:|---:|---:|",
             f"| current (stages.yaml) | {c['bloat_px']} | {c['edge_noise']} | {c['swap_prob']} | "
             f"{fit['current_distance']:.3f} |",
             f"| nearest of the grid | {b['bloat_px']} | {b['edge_noise']} | {b['swap_prob']} | "
             f"{fit['best_distance']:.3f} |", ""]
    classes = compared_classes(confusions["network"])
    lines += per_class_table(confusions, CITYSCAPES_TRAIN_IDS, classes)
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """``python -m model.oracle_fit --config stages.deeplab.yaml``: after ``model.segmenter
    evaluate``, fit the oracle to the network's confusion on the same held-out images."""
    from model.segmenter import load_segmenter_config
    from model.train import save_json, write_atomically

    ap = argparse.ArgumentParser(prog="python -m model.oracle_fit", description=main.__doc__.split("\n")[0])
    ap.add_argument("--config", default="stages.deeplab.yaml")
    ap.add_argument("--seed", type=int, default=0, help="the oracle's random streams")
    args = ap.parse_args(argv)
    cfg, segment_params = load_segmenter_config(args.config)
    run_dir = Path(cfg.run_dir)
    eval_json = run_dir / "segmenter_eval.json"
    if not eval_json.is_file():
        raise SystemExit(f"{eval_json}: missing; run python -m model.segmenter evaluate --config {args.config} first")
    network = np.array(json.loads(eval_json.read_text())["network"]["confusion"], np.int64)
    truths = heldout_truths(cfg)
    current = OracleSetting(int(segment_params.oracle_bloat_px), float(segment_params.oracle_edge_noise),
                            float(segment_params.oracle_swap_prob))
    scored = fit_oracle(truths, network, grid_settings(), seed=args.seed, progress=True)
    current_conf = oracle_confusion(truths, current, args.seed)
    fit = summary(scored, current, confusion_distance(current_conf, network, compared_classes(network)))
    best_conf = oracle_confusion(truths, scored[0][0], args.seed)
    text = report(fit, {"network": network, "oracle now": current_conf, "oracle fitted": best_conf})
    save_json(run_dir / FIT_JSON, dict(fit, images=len(truths), grid=DEFAULT_GRID))
    write_atomically(run_dir / FIT_MD, lambda p: p.write_text(text, encoding="utf-8"))
    print(text)
    print(f"written: {run_dir / FIT_MD}, {FIT_JSON}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
