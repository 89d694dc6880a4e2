"""The audit of weak labels against what the radar sees: on strong radar returns, how often
the label says Empty where an object echoes, and how often an Empty label is right.

A strong return is a polar cell whose power exceeds ``STRONG_POWER`` (60 of 255: above the
simulated and real noise floors' p99 beyond the near field, see the README's radar
statistics). Scored against the simulator's visible truth (Empty in front of the first
surface the beam meets, that object's class for ~1 m behind it, 255 hidden beyond): hidden
cells are never counted.
- ``object_as_empty``: strong returns whose truth is an object (1..6) and whose label is
  Empty / strong returns whose truth is an object. What the network is taught to call
  empty space although it echoes.
- ``empty_precision``: strong returns labelled Empty whose truth is Empty / strong returns
  labelled Empty (truth seen).
Both per range band (``BANDS_M``, by bin centre range).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.classes import EMPTY, IGNORE

STRONG_POWER = 60
BANDS_M: tuple[tuple[float, float], ...] = ((0, 20), (20, 40), (40, 80), (80, np.inf))
BAND_NAMES = ("0-20m", "20-40m", "40-80m", "80m+")
N_BANDS = len(BANDS_M)


def _ratio(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.where(b > 0, a / np.maximum(b, 1), np.nan)


def _round(v) -> float | None:
    return None if v is None or not np.isfinite(v) else round(float(v), 4)


class StrongReturnAudit:
    """Counts, per range band, over scans: strong returns that are truly objects, of them
    labelled Empty; strong returns labelled Empty (truth seen), of them truly Empty."""

    def __init__(self):
        self.obj = np.zeros(N_BANDS, np.int64)
        self.obj_empty = np.zeros(N_BANDS, np.int64)
        self.said_empty = np.zeros(N_BANDS, np.int64)
        self.said_empty_ok = np.zeros(N_BANDS, np.int64)
        self.strong = np.zeros(N_BANDS, np.int64)
        self.strong_labelled_empty = np.zeros(N_BANDS, np.int64)
        self.scans = 0

    def add(self, pred: np.ndarray, truth: np.ndarray, power: np.ndarray, band: np.ndarray) -> None:
        """pred, truth uint8 (A, B) polar; power uint8 (A, B) radar scan; band int (A, B)."""
        if power.shape != pred.shape:
            raise ValueError(f"radar power {power.shape} does not match the label grid {pred.shape}")
        strong = power > STRONG_POWER
        seen = truth != IGNORE
        is_obj = seen & (truth != EMPTY)
        said_empty = pred == EMPTY

        def count(mask):
            return np.bincount(band[mask], minlength=N_BANDS)

        self.strong += count(strong)
        self.strong_labelled_empty += count(strong & said_empty)
        self.obj += count(strong & is_obj)
        self.obj_empty += count(strong & is_obj & said_empty)
        self.said_empty += count(strong & said_empty & seen)
        self.said_empty_ok += count(strong & said_empty & (truth == EMPTY))
        self.scans += 1

    def summary(self) -> dict[str, Any] | None:
        if self.scans == 0:
            return None
        oe = _ratio(self.obj_empty, self.obj)
        ep = _ratio(self.said_empty_ok, self.said_empty)
        se = _ratio(self.strong_labelled_empty, self.strong)
        return {
            "strong_power": STRONG_POWER,
            "object_as_empty": _round(self.obj_empty.sum() / max(self.obj.sum(), 1)),
            "empty_precision": _round(self.said_empty_ok.sum() / max(self.said_empty.sum(), 1)),
            "strong_labelled_empty": _round(self.strong_labelled_empty.sum() / max(self.strong.sum(), 1)),
            "strong_object_cells": int(self.obj.sum()),
            "bands": {BAND_NAMES[b]: {"object_as_empty": _round(oe[b]), "empty_precision": _round(ep[b]),
                                      "strong_labelled_empty": _round(se[b]),
                                      "strong_object_cells": int(self.obj[b])}
                      for b in range(N_BANDS)},
        }


def _iou_summary(conf: np.ndarray) -> dict[str, Any]:
    """Per-class IoU and mIoU over the classes present (all 7 / the 6 non-Empty) of a
    [truth, pred] confusion matrix."""
    tp = np.diag(conf).astype(float)
    union = conf.sum(0) + conf.sum(1) - tp
    iou = _ratio(tp, union)
    present = conf.sum(1) > 0
    non_empty = present.copy()
    non_empty[EMPTY] = False
    mean = lambda m: _round(np.nanmean(iou[m])) if m.any() else None  # noqa: E731
    return {"iou": [_round(v) for v in iou], "miou": mean(present), "miou_non_empty": mean(non_empty)}


class CartesianScore:
    """Stacked samples' labels against their Cartesian visible truth (both sampled the same
    way by stack): per pixel where truth is seen, with 255 labels counted as Empty (what a
    network is taught when ignore means nothing) and, separately, only where labelled."""

    def __init__(self, n_classes: int = 7):
        self.n = n_classes
        self.conf_all = np.zeros((n_classes, n_classes), np.int64)
        self.conf_labelled = np.zeros((n_classes, n_classes), np.int64)
        self.pixels = self.labelled = self.samples = 0
        self.held = self.kept = 0

    def add(self, label: np.ndarray, truth: np.ndarray) -> None:
        seen = truth != IGNORE
        t = truth[seen].astype(np.int64)
        p = label[seen].astype(np.int64)
        lab = p != IGNORE
        self.conf_all += np.bincount(t * self.n + np.where(lab, p, EMPTY),
                                     minlength=self.n ** 2).reshape(self.n, self.n)
        self.conf_labelled += np.bincount(t[lab] * self.n + p[lab],
                                          minlength=self.n ** 2).reshape(self.n, self.n)
        self.pixels += int(seen.sum())
        self.labelled += int(lab.sum())
        self.samples += 1

    def add_kept(self, held: int, kept: int) -> None:
        """Stack's count of pixels holding an object-labelled polar cell, and of those that
        came out as an object (``stack._object_pixels``)."""
        self.held += int(held)
        self.kept += int(kept)

    def summary(self) -> dict[str, Any] | None:
        if self.samples == 0:
            return None
        return {"samples": self.samples, "labelled_fraction": _round(self.labelled / max(self.pixels, 1)),
                "object_pixels_kept": _round(self.kept / self.held) if self.held else None,
                "ignore_as_empty": _iou_summary(self.conf_all),
                "where_labelled": _iou_summary(self.conf_labelled)}


def score_stacked(paths) -> dict[str, Any] | None:
    """CartesianScore over stack outputs (npz with ``label`` and ``truth``); None when no
    sample carries a truth (a real drive, or one simulated before the visible truth)."""
    s = CartesianScore()
    for p in paths:
        with np.load(p, allow_pickle=False) as z:
            if "truth" not in z.files:
                continue
            s.add(z["label"], z["truth"])
            if "object_pixels_held" in z.files:
                s.add_kept(z["object_pixels_held"], z["object_pixels_kept"])
    return s.summary()
