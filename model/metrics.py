"""Confusion matrices and IoU (shared by the trainer's validation and the evaluation)."""

from __future__ import annotations

import numpy as np
import torch

from pipeline.classes import EMPTY, IGNORE


def confusion_matrix(target: torch.Tensor | np.ndarray, pred: torch.Tensor | np.ndarray,
                     n_classes: int = 7, mask: torch.Tensor | np.ndarray | None = None) -> np.ndarray:
    """int64 (n, n) counts, rows = true class, columns = predicted; label 255 (and pixels outside
    ``mask``, if given) are left out."""
    t = torch.as_tensor(target).reshape(-1).to(torch.int64)
    p = torch.as_tensor(pred).reshape(-1).to(torch.int64)
    keep = t != IGNORE
    if mask is not None:
        keep &= torch.as_tensor(mask, device=t.device).expand_as(torch.as_tensor(target)).reshape(-1)
    idx = t[keep] * n_classes + p[keep]
    return torch.bincount(idx, minlength=n_classes * n_classes).reshape(n_classes, n_classes).cpu().numpy()


def iou_per_class(confusion: np.ndarray) -> np.ndarray:
    """IoU per class (float64); NaN for a class neither present nor predicted."""
    c = np.asarray(confusion, dtype=np.float64)
    tp = np.diag(c)
    union = c.sum(0) + c.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / np.where(union > 0, union, 1), np.nan)


def mean_iou(confusion: np.ndarray, skip_empty: bool = False) -> float:
    """Mean IoU over classes with a defined IoU (all, or all but Empty); NaN if none."""
    iou = iou_per_class(confusion)
    if skip_empty:
        iou = np.delete(iou, EMPTY)
    return float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")


def row_normalised(confusion: np.ndarray) -> np.ndarray:
    """Each row (true class) divided by its sum; rows with no pixels stay 0."""
    c = np.asarray(confusion, dtype=np.float64)
    rows = c.sum(1, keepdims=True)
    return np.divide(c, rows, out=np.zeros_like(c), where=rows > 0)


def json_float(x: float) -> float | None:
    """NaN -> None so metrics stay valid JSON."""
    return None if x is None or not np.isfinite(x) else float(x)
