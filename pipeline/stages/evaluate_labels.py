"""``python -m pipeline evaluate-labels``: score the weak radar labels against the simulator's
truth, and (``--ablations``) show what each design choice is worth.

What counts (per polar cell, 400 x 3768 per radar scan):
- prediction = the accumulate output ``label``; truth = ``<seq>/sim/radar/<ts>.png``, which is
  *occupancy*: every cell whose centre lies inside an object's footprint (a building's
  interior too), so LiDAR-derived labels, which sit on surfaces, can never fill it.
- strict (per cell): over cells with prediction != 255 and truth != 255 (with
  ``unlabelled: empty`` every cell: cells no point fell in are predicted Empty, as the network
  is trained): precision TP/(TP+FP), recall TP/(TP+FN), IoU TP/(TP+FP+FN); mIoU over the
  classes present. Interiors make strict recall small by construction.
- tolerant (what a weak label can be judged on): labelled cells are those with ``count > 0``.
  A label of class k is right where the truth has k within ±1 azimuth and ±3 range bins
  (0.9°, ±0.13 m: a surface point and the footprint's first cell centre differ by up to one
  bin, a thin pole can fall between beam-centre rays). Object boundary cells are where a ray
  enters an object (truth non-Empty, inner neighbour Empty), occluded ones included.
  precision_tol = right labels k / labels k; recall_tol = boundary cells of k with a label k
  within tolerance / boundary cells of k; f1_tol; mF1 = mean f1_tol over the object classes.
- coverage = boundary cells with any label within tolerance / boundary cells.
- accuracy = labelled cells whose label is right (Empty: strict; objects: tolerant) / labelled.
- coverage and accuracy also by range band: 0-20, 20-40, 40-80, 80+ m (bin centre range).

Ablations (each switches one design choice off, same drive, same seed; segment and fuse
outputs are shared where their params agree): no z-buffer; no per-azimuth motion
compensation; no accumulation (only the nearest LiDAR scan of each LiDAR); moving classes
accumulated from the whole window.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from pipeline.classes import EMPTY, IGNORE, RADAR_CLASSES
from pipeline.errors import FormatError, PipelineError
from pipeline.geometry.polar import N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M

from ._io import read_label_png
from .accumulate import read_polar_labels

BANDS_M: tuple[tuple[float, float], ...] = ((0, 20), (20, 40), (40, 80), (80, np.inf))
BAND_NAMES = ("0-20m", "20-40m", "40-80m", "80m+")
K = len(RADAR_CLASSES)

# Ordered so that one shared work dir reruns as little as possible: the fuse variant last.
ABLATIONS: dict[str, dict[str, dict[str, Any]]] = {
    "full method": {},
    "no per-azimuth motion comp.": {"accumulate": {"motion_compensation": False}},
    "no accumulation (nearest scan)": {"accumulate": {"single_scan": True}},
    "moving classes, whole window": {"accumulate": {"moving_window_s": None}},
    "no z-buffer": {"fuse": {"zbuffer": False}},
}


def _band_of_bins() -> np.ndarray:
    centre = (np.arange(N_BINS) + 0.5) * RADAR_RESOLUTION_M
    band = np.zeros(N_BINS, np.int64)
    for i, (lo, hi) in enumerate(BANDS_M):
        band[(centre >= lo) & (centre < hi)] = i
    return band


TOL_AZ, TOL_BINS = 1, 3     # tolerance: ±1 azimuth (0.9°), ±3 range bins (±0.13 m)


def _dilate(mask: np.ndarray) -> np.ndarray:
    k = np.ones((2 * TOL_AZ + 1, 2 * TOL_BINS + 1), np.uint8)
    import cv2
    return cv2.dilate(mask.view(np.uint8), k).view(bool)


def surface_cells(truth: np.ndarray) -> np.ndarray:
    """Where each ray enters an object: a non-Empty truth cell whose inner neighbour along
    range is Empty (or the first bin). The sensor-facing boundary of every object."""
    obj = (truth != EMPTY) & (truth != IGNORE)
    inner = np.zeros_like(obj)
    inner[:, 1:] = obj[:, :-1]
    return obj & ~inner


class LabelScore:
    """Accumulates, over scans and per range band: the strict cell confusion matrix, and the
    tolerant counts (a label counts where the truth has that class within ±1 azimuth and ±3
    bins; object boundaries count as found where a label of their class lies that close)."""

    def __init__(self):
        nb = len(BANDS_M)
        self.conf = np.zeros((nb, K, K), np.int64)       # [band, truth, pred], scored cells
        self.lab_total = np.zeros(nb, np.int64)          # labelled cells (count > 0)
        self.lab_correct = np.zeros(nb, np.int64)        # ... with a correct label (tolerant)
        self.pred_k = np.zeros((nb, K), np.int64)        # labelled cells predicted k (k >= 1)
        self.pred_hit = np.zeros((nb, K), np.int64)      # ... with truth k within tolerance
        self.surf_k = np.zeros((nb, K), np.int64)        # object boundary cells of class k
        self.surf_hit = np.zeros((nb, K), np.int64)      # ... with a label k within tolerance
        self.surf_cov = np.zeros(nb, np.int64)           # ... with any label within tolerance
        self.scans = 0
        self._band = np.broadcast_to(_band_of_bins(), (N_AZIMUTHS, N_BINS))

    def _by_band(self, mask: np.ndarray, band: np.ndarray) -> np.ndarray:
        return np.bincount(band[mask], minlength=len(BANDS_M))

    def add(self, pred: np.ndarray, count: np.ndarray, truth: np.ndarray) -> None:
        band = self._band if pred.shape == (N_AZIMUTHS, N_BINS) else \
            np.broadcast_to(_band_of_bins()[:pred.shape[1]], pred.shape)
        scored = (pred != IGNORE) & (truth != IGNORE) & (truth < K) & (pred < K)
        idx = (band * K + truth.astype(np.int64)) * K + pred.astype(np.int64)
        self.conf += np.bincount(idx[scored], minlength=len(BANDS_M) * K * K).reshape(self.conf.shape)
        labelled = (count > 0) & (pred < K)
        surf = surface_cells(truth)
        correct = labelled & (pred == truth)
        for k in range(1, K):
            pk = labelled & (pred == k)
            tk_near = _dilate(truth == k)
            hit = pk & tk_near
            correct |= hit
            self.pred_k[:, k] += self._by_band(pk, band)
            self.pred_hit[:, k] += self._by_band(hit, band)
            sk = surf & (truth == k)
            self.surf_k[:, k] += self._by_band(sk, band)
            self.surf_hit[:, k] += self._by_band(sk & _dilate(pk), band)
        self.surf_cov += self._by_band(surf & _dilate(labelled), band)
        self.lab_total += self._by_band(labelled, band)
        self.lab_correct += self._by_band(correct, band)
        self.scans += 1

    def summary(self) -> dict[str, Any]:
        c = self.conf.sum(axis=0)
        tp = np.diag(c).astype(float)
        fp = c.sum(axis=0) - tp
        fn = c.sum(axis=1) - tp
        div = lambda a, b: np.where(np.asarray(b) > 0, np.asarray(a, float) / np.maximum(b, 1), np.nan)  # noqa: E731
        prec, rec, iou = div(tp, tp + fp), div(tp, tp + fn), div(tp, tp + fp + fn)
        present = (c.sum(axis=0) + c.sum(axis=1)) > 0
        pt = div(self.pred_hit.sum(0), self.pred_k.sum(0))
        rt = div(self.surf_hit.sum(0), self.surf_k.sum(0))
        f1 = div(2 * pt * rt, pt + rt)
        nan = lambda v: None if (v is None or not np.isfinite(v)) else round(float(v), 4)  # noqa: E731
        objs = [k for k in range(1, K) if self.surf_k[:, k].sum() or self.pred_k[:, k].sum()]
        f1_objs = [0.0 if not np.isfinite(f1[k]) else f1[k] for k in objs]
        classes = {}
        for k in range(K):
            classes[RADAR_CLASSES[k]] = {
                "precision": nan(prec[k]), "recall": nan(rec[k]), "iou": nan(iou[k]),
                "precision_tol": nan(pt[k]) if k else None, "recall_tol": nan(rt[k]) if k else None,
                "f1_tol": nan(f1[k]) if k else None,
                "true_cells": int(c[k].sum()), "pred_cells": int(c[:, k].sum()),
                "true_boundary_cells": int(self.surf_k[:, k].sum())}
        cov_b = div(self.surf_cov, self.surf_k.sum(1))
        acc_b = div(self.lab_correct, self.lab_total)
        return {
            "scans": self.scans,
            "classes": classes,
            "miou": nan(np.nanmean(iou[present])) if present.any() else None,
            "mf1_tol": nan(np.mean(f1_objs)) if f1_objs else None,
            "coverage": nan(self.surf_cov.sum() / max(self.surf_k.sum(), 1)),
            "accuracy_labelled": nan(self.lab_correct.sum() / max(self.lab_total.sum(), 1)),
            "bands": {BAND_NAMES[b]: {"coverage": nan(cov_b[b]), "accuracy_labelled": nan(acc_b[b]),
                                      "labelled_cells": int(self.lab_total[b]),
                                      "true_boundary_cells": int(self.surf_k[b].sum())}
                      for b in range(len(BANDS_M))},
        }


def score_outputs(pairs: Iterable[tuple[Path, Path]]) -> dict[str, Any]:
    """Score (accumulate output .npz, truth .png) pairs."""
    s = LabelScore()
    for pred_path, truth_path in pairs:
        label, count = read_polar_labels(pred_path)
        truth = read_label_png(truth_path)
        if truth.shape != label.shape:
            raise FormatError(truth_path, f"truth {truth.shape} does not match prediction "
                                          f"{label.shape} in {pred_path}")
        s.add(label, count, truth)
    if s.scans == 0:
        raise PipelineError("no accumulated label grid with a simulator truth found "
                            "(run the stages first: python -m pipeline run)")
    return s.summary()


def format_table(summary: Mapping[str, Any]) -> str:
    rows = [f"{'class':<14}{'prec':>8}{'recall':>8}{'IoU':>8}  |{'prec~':>8}{'recall~':>9}{'F1~':>8}"
            f"{'true cells':>12}{'boundary':>10}"]
    f = lambda v: "   -" if v is None else f"{v:.3f}"  # noqa: E731
    for name, m in summary["classes"].items():
        rows.append(f"{name:<14}{f(m['precision']):>8}{f(m['recall']):>8}{f(m['iou']):>8}  |"
                    f"{f(m['precision_tol']):>8}{f(m['recall_tol']):>9}{f(m['f1_tol']):>8}"
                    f"{m['true_cells']:>12}{m['true_boundary_cells']:>10}")
    rows.append(f"strict mIoU {f(summary['miou'])}   tolerant mF1 (objects) {f(summary['mf1_tol'])}   "
                f"coverage {f(summary['coverage'])}   accuracy (labelled cells) "
                f"{f(summary['accuracy_labelled'])}   scans {summary['scans']}")
    rows.append("(~ = within ±1 azimuth, ±3 bins; recall~ over object boundary cells)")
    rows.append(f"{'range band':<14}{'coverage':>10}{'accuracy':>10}{'labelled':>12}")
    for b, m in summary["bands"].items():
        rows.append(f"{b:<14}{f(m['coverage']):>10}{f(m['accuracy_labelled']):>10}{m['labelled_cells']:>12}")
    return "\n".join(rows)


def format_ablations(results: Mapping[str, Mapping[str, Any]]) -> str:
    names = list(RADAR_CLASSES[1:])
    head = f"{'variant':<32}{'mIoU':>7}{'mF1~':>7}" + "".join(f"{n[:6]:>8}" for n in names) + \
        f"{'cover':>7}{'acc':>7}{'acc40+':>7}"
    rows = [head, "-" * len(head)]
    f = lambda v: "  -" if v is None else f"{v:.3f}"  # noqa: E731
    for variant, s in results.items():
        far = [s["bands"][b] for b in ("40-80m", "80m+")]
        n_far = sum(b["labelled_cells"] for b in far)
        acc_far = (sum((b["accuracy_labelled"] or 0) * b["labelled_cells"] for b in far) / n_far) if n_far else None
        rows.append(f"{variant:<32}{f(s['miou']):>7}{f(s['mf1_tol']):>7}"
                    + "".join(f"{f(s['classes'][n]['f1_tol']):>8}" for n in names)
                    + f"{f(s['coverage']):>7}{f(s['accuracy_labelled']):>7}{f(acc_far):>7}")
    rows.append("mIoU: strict per cell; mF1~ and per class: tolerant F1; cover: object boundary "
                "cells with a label; acc: right labels / labelled cells (acc40+: beyond 40 m)")
    return "\n".join(rows)


def plot_summary(summary: Mapping[str, Any], path: Path, ablations: Mapping[str, Any] | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = 3 if ablations else 2
    fig, axes = plt.subplots(1, n, figsize=(6 * n, 4.2))
    names = list(summary["classes"])
    x = np.arange(len(names))
    for i, metric in enumerate(("precision_tol", "recall_tol", "iou")):
        vals = [summary["classes"][c][metric] or 0 for c in names]
        axes[0].bar(x + (i - 1) * 0.27, vals, 0.27, label=metric.replace("iou", "IoU (strict)"))
    axes[0].set_xticks(x, names, rotation=30, ha="right")
    axes[0].set_ylim(0, 1)
    axes[0].set_title("weak labels vs simulator truth")
    axes[0].legend()
    bands = list(summary["bands"])
    xb = np.arange(len(bands))
    axes[1].bar(xb - 0.2, [summary["bands"][b]["coverage"] or 0 for b in bands], 0.4, label="coverage")
    axes[1].bar(xb + 0.2, [summary["bands"][b]["accuracy_labelled"] or 0 for b in bands], 0.4,
                label="accuracy (labelled)")
    axes[1].set_xticks(xb, bands)
    axes[1].set_ylim(0, 1)
    axes[1].set_title("by range band")
    axes[1].legend()
    if ablations:
        v = list(ablations)
        axes[2].barh(np.arange(len(v)), [ablations[k]["mf1_tol"] or 0 for k in v])
        axes[2].set_yticks(np.arange(len(v)), v)
        axes[2].invert_yaxis()
        axes[2].set_title("ablations: tolerant mF1 (object classes)")
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def pairs_in(work: Path, sequences: list[Path]) -> list[tuple[Path, Path]]:
    """(prediction, truth) for every accumulated scan of ``sequences`` in the engine's work dir
    (``<work>/<seq>/accumulate/radar/<ts>.npz``)."""
    out = []
    for seq in sequences:
        for p in sorted((work / seq.name / "accumulate" / "radar").glob("*.npz")):
            t = seq / "sim" / "radar" / f"{p.stem}.png"
            if t.is_file():
                out.append((p, t))
    return out


def run_ablations_engine(config, out: Path, *, variants: Mapping[str, Any] = ABLATIONS,
                         workers: int | None = None, progress: bool = True) -> dict[str, dict[str, Any]]:
    """Each variant through the engine (one Dask graph, its caching) in ONE ablation work dir,
    ``out/ablation-work``: variants run one after the other, so a variant that only changes
    accumulate reruns only accumulate; each is scored right after its run."""
    import copy

    import yaml

    from pipeline.config import load_config
    from pipeline.engine.runner import run_pipeline as engine_run

    results = {}
    for name, over in variants.items():
        raw = copy.deepcopy(config.raw)
        raw["paths"]["work"] = str(out / "ablation-work")
        for stage, kv in over.items():
            raw["stages"][stage].update(kv)
        cfg_path = out / "ablation.yaml"
        cfg_path.write_text(yaml.safe_dump(_plain(raw), sort_keys=False))
        cfg = load_config(cfg_path)
        rc = engine_run(cfg, stages=["segment", "fuse", "accumulate"], workers=workers,
                        progress=progress, remote=False, out=lambda s: print(s, file=sys.stderr))
        if rc != 0:
            print(f"{name}: some items failed (see python -m pipeline status --config {cfg_path})",
                  file=sys.stderr)
        results[name] = score_outputs(pairs_in(cfg.work_dir, [Path(s) for s in cfg.sequences]))
        print(f"{name}: mIoU {results[name]['miou']}", file=sys.stderr)
    return results


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    return v


def run_ablations(config, out: Path, *, every: int = 1, variants: Mapping[str, Any] = ABLATIONS,
                  progress: bool = True) -> dict[str, dict[str, Any]]:
    """Run segment..accumulate for each variant in this process (``local_runner``) into
    ``out/ablation-work-local`` (each stage's outputs keyed by its params, so variants share
    their common upstreams) and score each; ``every`` keeps every k-th radar scan (and only
    the LiDAR scans and images they need)."""
    from .local_runner import run_pipeline

    raw = config.raw
    seqs = list(config.sequences)
    cal = config.calibration()

    def thin(stage, items):
        return items[::every] if (stage == "accumulate" and every > 1) else items

    results = {}
    for name, over in variants.items():
        runs = run_pipeline(seqs, out / "ablation-work-local", raw, seed=config.seed, calibration=cal,
                            stages=("segment", "fuse", "accumulate"), overrides=over,
                            progress=progress, item_filter=thin)
        acc = runs["accumulate"]
        errs = sum(len(r.errors) for r in runs.values())
        if errs:
            print(f"{name}: {errs} items failed (first: {next(e for r in runs.values() for e in r.errors.values())})",
                  file=sys.stderr)
        pairs = []
        for it in acc.items:
            if it.key in acc.errors:
                continue
            seq = Path(it.meta["sequence"])
            t = seq / "sim" / "radar" / f"{it.meta['timestamp']}.png"
            if t.is_file():
                pairs.append((acc.output(it.key, ".npz"), t))
        results[name] = score_outputs(pairs)
        print(f"{name}: mIoU {results[name]['miou']}", file=sys.stderr)
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline evaluate-labels", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="stages.yaml")
    ap.add_argument("--out", default=None, help="where label_eval.json/.png go (default <runs>/label-eval)")
    ap.add_argument("--ablations", action="store_true",
                    help="also run the stages with each design choice switched off and compare")
    ap.add_argument("--every", type=int, default=1,
                    help="ablations in this process (no engine), scoring every k-th radar scan only")
    ap.add_argument("--workers", type=int, default=None, help="engine worker processes for the ablations")
    args = ap.parse_args(argv)

    from pipeline.config import load_config
    config = load_config(args.config)
    out = Path(args.out) if args.out else Path(config.paths.runs) / "label-eval"
    out.mkdir(parents=True, exist_ok=True)
    seqs = list(config.sequences)
    summary = score_outputs(pairs_in(Path(config.work_dir), [Path(s) for s in seqs]))
    print(format_table(summary))
    doc: dict[str, Any] = {"labels": summary}
    abl = None
    if args.ablations:
        if args.every > 1:
            abl = run_ablations(config, out, every=args.every)
        else:
            abl = run_ablations_engine(config, out, workers=args.workers, progress=sys.stderr.isatty())
        print()
        print(format_ablations(abl))
        doc["ablations"] = abl
    (out / "label_eval.json").write_text(json.dumps(doc, indent=2))
    plot_summary(summary, out / "label_eval.png", abl)
    print(f"\nwrote {out / 'label_eval.json'} and {out / 'label_eval.png'}")
    return 0

