"""Class-weighted cross-entropy (the paper's weighting), from the manifest's pixel counts.

For class pixel counts t (N classes, Empty = class 0) the paper's weight is
``w[i] ∝ (1 + log(Σt / (N·t[i])))²`` with Empty fixed at 0.1. Σt and N run over all classes
(Empty included), so a class holding exactly its fair share 1/N of the pixels gets 1. Decisions
for the cases the formula leaves open:

- **Negative inner term** (a class holding more than e/N of all pixels): the inner term
  ``1 + log(...)`` is clamped at 0 before squaring. Unclamped, squaring would give the *most*
  common classes a large weight again, reversing the ordering.
- **Normalisation**: the non-Empty weights are scaled to mean 1 over the classes seen in
  training; then every weight is floored at the Empty weight (0.1), so the clamp above never
  drops a class from the loss and no class counts less than Empty.
- **Unseen class** (t[i] = 0): gets the largest non-Empty weight. No training pixel carries it,
  so it cannot change the loss on the training set, and the largest weight is the natural limit
  of the formula as t[i] -> 0 (were the counts from another set, it is treated as the rarest).
- Empty's weight is 0.1 whatever its count; with no pixel seen at all every non-Empty weight is 1.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from pipeline.classes import EMPTY, IGNORE

EMPTY_WEIGHT = 0.1


def class_weights(class_pixels: Sequence[int] | np.ndarray, empty_weight: float = EMPTY_WEIGHT
                  ) -> np.ndarray:
    """Per-class loss weights (float64, one per class) from training pixel counts."""
    t = np.asarray(class_pixels, dtype=np.float64)
    if t.ndim != 1 or t.size < 2 or np.any(t < 0):
        raise ValueError(f"class_pixels must be a 1-D list of >= 2 non-negative counts, got {class_pixels!r}")
    n = t.size
    weights = np.ones(n)
    non_empty = np.arange(n) != EMPTY
    seen = (t > 0) & non_empty
    total = t.sum()
    if total > 0 and seen.any():
        inner = np.maximum(1.0 + np.log(total / (n * t[seen])), 0.0)
        raw = inner ** 2
        mean = raw.mean()
        weights[seen] = raw / mean if mean > 0 else 1.0
        weights[non_empty & ~seen] = weights[seen].max()
    weights = np.maximum(weights, empty_weight)
    weights[EMPTY] = empty_weight
    return weights


def weighted_cross_entropy(weights: Sequence[float] | np.ndarray, device: torch.device | str = "cpu",
                           unlabelled_weight: float = 0.0) -> nn.Module:
    """Cross-entropy with these class weights; label 255 is ignored, or, with
    ``unlabelled_weight`` > 0, counted as Empty with that weight (see UnlabelledAsEmpty)."""
    w = torch.as_tensor(np.asarray(weights, dtype=np.float32), device=device)
    if unlabelled_weight > 0:
        return UnlabelledAsEmpty(w, unlabelled_weight)
    return nn.CrossEntropyLoss(weight=w, ignore_index=IGNORE)


class UnlabelledAsEmpty(nn.Module):
    """Class-weighted cross-entropy in which a 255 (unlabelled) pixel is an Empty target of
    weight ``unlabelled_weight``: sum(w_i * nll_i) / sum(w_i) over every pixel, like
    nn.CrossEntropyLoss's weighted mean. Why: a network never told anything about the pixels no
    LiDAR ray observed paints objects over them (on the town's test split, 62 % of the truly
    Empty unlabelled pixels, against 6 % where labelled), while the simulator's truth says about
    95 % of those pixels are Empty; a small weight states that prior without outvoting evidence."""

    def __init__(self, class_weights: torch.Tensor, unlabelled_weight: float) -> None:
        super().__init__()
        self.register_buffer("class_weights", class_weights)
        self.unlabelled_weight = float(unlabelled_weight)

    def forward(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        unlabelled = target == IGNORE
        target = torch.where(unlabelled, torch.full_like(target, EMPTY), target)
        pixel_w = torch.where(unlabelled, torch.full_like(target, self.unlabelled_weight, dtype=logits.dtype),
                              self.class_weights.to(logits.dtype)[target])
        nll = nn.functional.cross_entropy(logits, target, reduction="none")
        return (nll * pixel_w).sum() / pixel_w.sum().clamp_min(torch.finfo(logits.dtype).tiny)
