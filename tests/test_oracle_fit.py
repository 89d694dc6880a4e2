"""The oracle calibration (model/oracle_fit.py): its distance and that a grid search finds the
setting that made a set of predictions."""

from __future__ import annotations

import numpy as np
import pytest

from model.oracle_fit import (OracleSetting, compared_classes, confusion19, confusion_distance, fit_oracle,
                              grid_settings, oracle_confusion)
from pipeline.classes import TRAIN_ID
from pipeline.stages import oracle


def _street(rng: np.random.Generator, h: int = 120, w: int = 160) -> np.ndarray:
    """A random street-like trainId image: sky over buildings over road, with cars, poles and
    people of random size and place."""
    img = np.full((h, w), TRAIN_ID["road"], np.uint8)
    horizon = int(rng.integers(h // 4, h // 2))
    img[:horizon] = TRAIN_ID["sky"]
    img[horizon // 2:horizon + 10, :] = TRAIN_ID["building"]
    img[horizon + 10:horizon + 18, :] = TRAIN_ID["sidewalk"]
    for name, n, (hh, ww) in (("car", 3, (14, 30)), ("pole", 5, (40, 2)), ("person", 4, (16, 5)),
                              ("vegetation", 2, (25, 25))):
        for _ in range(n):
            y = int(rng.integers(horizon, h - hh))
            x = int(rng.integers(0, w - ww))
            img[y:y + hh, x:x + ww] = TRAIN_ID[name]
    return img


def test_distance_is_zero_for_equal_and_one_for_disjoint_rows():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 100, (19, 19))
    assert confusion_distance(a, a * 3, range(19)) == pytest.approx(0.0)
    eye = np.eye(19, dtype=np.int64) * 50
    shifted = np.roll(eye, 1, axis=1)
    assert confusion_distance(eye, shifted, range(19)) == pytest.approx(1.0)


def test_confusion19_leaves_out_void():
    truth = np.array([[0, 255], [13, 13]], np.uint8)
    pred = np.array([[1, 0], [13, 255]], np.uint8)
    c = confusion19(truth, pred)
    assert c.sum() == 2 and c[0, 1] == 1 and c[13, 13] == 1


@pytest.mark.parametrize("true_setting", [OracleSetting(3, 0.5, 0.0), OracleSetting(1, 0.15, 0.2)])
def test_grid_search_finds_the_setting_that_made_the_predictions(true_setting):
    rng = np.random.default_rng(7)
    truths = [_street(rng) for _ in range(12)]
    # the "network": the oracle at true_setting, with other random streams than the fit's
    preds = [oracle.corrupt(t, bloat_px=true_setting.bloat_px, edge_fraction=true_setting.edge_noise,
                            swap_prob=true_setting.swap_prob, rng=np.random.default_rng([99, i]))
             for i, t in enumerate(truths)]
    network = sum(confusion19(t, p) for t, p in zip(truths, preds))
    grid = {"bloat_px": (0, 1, 3, 6), "edge_noise": (0.0, 0.15, 0.5, 1.0), "swap_prob": (0.0, 0.2)}
    scored = fit_oracle(truths, network, grid_settings(grid), seed=0)
    best, dist = scored[0]
    assert best == true_setting
    assert dist < scored[-1][1] / 3
    # the same truths at the setting itself come out nearer than the clean truth does
    clean = sum(confusion19(t, t) for t in truths)
    classes = compared_classes(network, min_pixels=100)
    assert confusion_distance(oracle_confusion(truths, true_setting, 5), network, classes) < \
        confusion_distance(clean, network, classes)
