"""``python -m pipeline evaluate-labels``: score the weak radar labels against the simulator's
truth, and (``--ablations``) show what each design choice is worth.

Three truths, per polar cell (400 x 3768 per radar scan), the first two on the beam-centre ray
at each azimuth's own time and pose:
- *visible* (``<seq>/sim/radar_visible/<ts>.png``, the main table): what the radar can see.
  Empty in front of the first object surface the beam meets, that object's class from its
  surface to ~1 m behind it, 255 (hidden) beyond. Hidden cells are never scored.
- *occupancy* (``<seq>/sim/radar/<ts>.png``, the second table): every cell whose centre lies
  inside an object's footprint (a building's interior too), so LiDAR-derived labels, which
  sit on surfaces, can never fill it.
- *visible over the beam* (``<seq>/sim/radar_visible_beam/<ts>.png``, its own table, where the
  drive has it): the visible rule on each of the 5 sub-rays the simulated 1.8° beam sums, then
  per cell the class a sub-ray sees there (the highest-weight one), else Empty if a sub-ray
  is Empty there, else hidden: a wall at grazing incidence echoes over metres in front of
  where the beam centre meets it, which the beam-centre truth calls Empty.

What counts, against either truth:
- strict (per cell): over cells with prediction != 255 and truth != 255: precision
  TP/(TP+FP), recall TP/(TP+FN), IoU TP/(TP+FP+FN); mIoU over the classes present.
- tolerant (what a weak label can be judged on): labelled cells are those with ``count > 0``.
  A label of class k is right where the truth has k within ±1 azimuth and ±3 range bins
  (0.9°, ±0.13 m: a surface point and the footprint's first cell centre differ by up to one
  bin, a thin pole can fall between beam-centre rays); a label on a hidden cell with no k
  within tolerance is not judged. Object boundary cells are where a ray enters an object
  (truth non-Empty, inner neighbour Empty). precision_tol = right labels k / judged labels k;
  recall_tol = boundary cells of k with a label k within tolerance / boundary cells of k;
  f1_tol; mF1 = mean f1_tol over the object classes.
- coverage = boundary cells with any label within tolerance / boundary cells.
- accuracy = judged labelled cells whose label is right (Empty: strict; objects: tolerant).
- Empty precision = cells labelled Empty that are truly Empty / cells labelled Empty (truth
  seen); Empty recall = truly Empty cells labelled Empty / truly Empty cells.
- the strong-return audit (``audit``): strong object returns labelled Empty, and the
  precision of Empty on strong returns.
- all of it also by range band: 0-20, 20-40, 40-80, 80+ m (bin centre range).
- Cartesian (the stacked samples, where stack wrote a ``truth``): the samples' labels
  against their visible truth, per pixel, 255 labels counted as Empty and only where
  labelled; mIoU over 7 and over the 6 non-Empty classes.

Ablations (each switches one design choice off, same drive, same seed, through the engine
in one shared work dir so only what changed reruns): nearest Cartesian sampling; unobserved
cells Empty / ignore instead of LiDAR free space; no beam gate; no shadow behind objects;
beam-centre support switched on (off by default); the height band [-1, 1] m; no
class-boundary doubt, no depth doubt in fuse; no per-azimuth motion compensation; no
accumulation (only the nearest LiDAR scan of each LiDAR); moving classes from the whole
window; no z-buffer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, NamedTuple

import numpy as np

from pipeline.classes import EMPTY, IGNORE, RADAR_CLASSES
from pipeline.errors import FormatError, PipelineError
from pipeline.geometry.polar import N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M

from pipeline.label_eval.audit import BAND_NAMES, BANDS_M, StrongReturnAudit, score_stacked
from pipeline.stages._io import read_label_png
from pipeline.stages.polar_labels import read_polar_labels

K = len(RADAR_CLASSES)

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
        self.empty_pred = np.zeros(nb, np.int64)         # cells labelled Empty (truth seen)
        self.empty_hit = np.zeros(nb, np.int64)          # ... truly Empty
        self.empty_true = np.zeros(nb, np.int64)         # truly Empty cells
        self.obj_labelled = np.zeros(nb, np.int64)       # cells with an object label (count > 0)
        self.audit = StrongReturnAudit()
        self.scans = 0
        self._band = np.broadcast_to(_band_of_bins(), (N_AZIMUTHS, N_BINS))

    def _by_band(self, mask: np.ndarray, band: np.ndarray) -> np.ndarray:
        return np.bincount(band[mask], minlength=len(BANDS_M))

    def add(self, pred: np.ndarray, count: np.ndarray, truth: np.ndarray,
            power: np.ndarray | None = None) -> None:
        """Score one scan. ``truth`` 255 (hidden, in the visible truth) is never scored: a
        label there counts only where its class lies within tolerance. ``power`` (the radar
        scan, uint8) adds the strong-return audit."""
        band = self._band if pred.shape == (N_AZIMUTHS, N_BINS) else \
            np.broadcast_to(_band_of_bins()[:pred.shape[1]], pred.shape)
        scored = (pred != IGNORE) & (truth != IGNORE) & (truth < K) & (pred < K)
        idx = (band * K + truth.astype(np.int64)) * K + pred.astype(np.int64)
        self.conf += np.bincount(idx[scored], minlength=len(BANDS_M) * K * K).reshape(self.conf.shape)
        seen = truth != IGNORE
        labelled = (count > 0) & (pred < K)
        surf = surface_cells(truth)
        correct = labelled & (pred == truth)
        judged = labelled & seen
        for k in range(1, K):
            pk = labelled & (pred == k)
            tk_near = _dilate(truth == k)
            hit = pk & tk_near
            correct |= hit
            judged |= hit
            self.pred_k[:, k] += self._by_band(pk & (seen | tk_near), band)
            self.pred_hit[:, k] += self._by_band(hit, band)
            sk = surf & (truth == k)
            self.surf_k[:, k] += self._by_band(sk, band)
            self.surf_hit[:, k] += self._by_band(sk & _dilate(pk), band)
        self.surf_cov += self._by_band(surf & _dilate(labelled), band)
        self.lab_total += self._by_band(judged, band)
        self.lab_correct += self._by_band(correct & judged, band)
        said_empty = (pred == EMPTY) & seen
        self.empty_pred += self._by_band(said_empty, band)
        self.empty_hit += self._by_band(said_empty & (truth == EMPTY), band)
        self.empty_true += self._by_band(truth == EMPTY, band)
        self.obj_labelled += self._by_band(labelled & (pred != EMPTY), band)
        if power is not None:
            self.audit.add(pred, truth, power, band)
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
            "empty_precision": nan(self.empty_hit.sum() / max(self.empty_pred.sum(), 1)),
            "empty_recall": nan(self.empty_hit.sum() / max(self.empty_true.sum(), 1)),
            "audit": self.audit.summary(),
            "bands": {BAND_NAMES[b]: {"coverage": nan(cov_b[b]), "accuracy_labelled": nan(acc_b[b]),
                                      "labelled_cells": int(self.lab_total[b]),
                                      "object_labelled_cells": int(self.obj_labelled[b]),
                                      "empty_precision": nan(div(self.empty_hit[b], self.empty_pred[b])),
                                      "empty_recall": nan(div(self.empty_hit[b], self.empty_true[b])),
                                      "true_boundary_cells": int(self.surf_k[b].sum())}
                      for b in range(len(BANDS_M))},
        }


class ScanFiles(NamedTuple):
    """One radar scan's files to score: the accumulate output, a truth PNG (visible or
    occupancy) and, for the strong-return audit, the radar scan PNG."""

    pred: Path
    truth: Path
    radar: Path | None = None


def score_outputs(scans: Iterable[tuple[Path, ...]]) -> dict[str, Any]:
    """Score ``ScanFiles`` (or (prediction .npz, truth .png[, radar .png]) tuples)."""
    from pipeline.robotcar import load_radar

    s = LabelScore()
    for f in map(lambda t: ScanFiles(*t), scans):
        label, count = read_polar_labels(f.pred)
        truth = read_label_png(f.truth)
        if truth.shape != label.shape:
            raise FormatError(f.truth, f"truth {truth.shape} does not match prediction "
                                       f"{label.shape} in {f.pred}")
        power = None if f.radar is None else load_radar(f.radar).power
        s.add(label, count, truth, power)
    if s.scans == 0:
        raise PipelineError("no accumulated label grid with a simulator truth found "
                            "(run the stages first: python -m pipeline run)")
    return s.summary()


TRUTHS = {"visible": "radar_visible", "occupancy": "radar", "visible_beam": "radar_visible_beam"}


def pairs_in(work: Path, sequences: list[Path], truth: str = "occupancy") -> list[ScanFiles]:
    """ScanFiles for every accumulated scan of ``sequences`` in the engine's work dir
    (``<work>/<seq>/accumulate/radar/<ts>.npz``) that has a ``truth`` (visible | occupancy |
    visible_beam) PNG under ``<seq>/sim/``."""
    out = []
    for seq in sequences:
        for p in sorted((work / seq.name / "accumulate" / "radar").glob("*.npz")):
            t = seq / "sim" / TRUTHS[truth] / f"{p.stem}.png"
            if t.is_file():
                out.append(ScanFiles(p, t, seq / "radar" / f"{p.stem}.png"))
    return out


def score_work(work: Path, sequences: list[Path]) -> dict[str, Any]:
    """The tables for a work dir: ``visible`` (None on a drive simulated before the visible
    truth existed), ``occupancy`` and ``visible_beam`` (None on a drive without it)."""
    vis = pairs_in(work, sequences, "visible")
    beam = pairs_in(work, sequences, "visible_beam")
    return {"visible": score_outputs(vis) if vis else None,
            "occupancy": score_outputs(pairs_in(work, sequences, "occupancy")),
            "visible_beam": score_outputs(beam) if beam else None}


def stacked_in(work: Path, sequences: list[Path]) -> list[Path]:
    """The stack outputs of ``sequences`` in the engine's work dir."""
    return [p for seq in sequences for p in sorted((work / seq.name / "stack" / "radar").glob("*.npz"))]


def score_all(work: Path, sequences: list[Path]) -> dict[str, Any]:
    """Polar tables (visible, occupancy, visible_beam) and the Cartesian one (stacked labels vs stacked
    visible truth) of one work dir."""
    doc = score_work(work, sequences)
    doc["cartesian"] = score_stacked(stacked_in(work, sequences))
    return doc
