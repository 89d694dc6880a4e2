"""Class weights (hand-computed), the loss's ignore label, and the IoU metrics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.losses import class_weights, weighted_cross_entropy
from model.metrics import confusion_matrix, iou_per_class, mean_iou, row_normalised


def test_class_weights_match_hand_computation():
    # Σt = 1000, N = 7. By hand: (1 + ln(1000 / (7 t)))² = 0.44027, 1.84056, 4.20177, 4.20177
    # for t = 200, 100, 50, 50; mean 2.67109 -> 0.16483, 0.68907, 1.57306, 1.57306.
    w = class_weights([600, 200, 100, 50, 50, 0, 0])
    expected = [0.1, 0.16483, 0.68907, 1.57306, 1.57306, 1.57306, 1.57306]   # unseen = the max
    assert w == pytest.approx(expected, abs=2e-5)


def test_negative_inner_term_is_clamped_then_floored_at_empty_weight():
    # t = 800 of 1000: 1 + ln(1000/5600) = -0.7228 < 0 -> clamped to 0 (not squared up to 0.52);
    # t = 100: 1.84056; mean of (0, 1.84056) -> 0 and 2.0; the 0 is floored to Empty's 0.1.
    w = class_weights([100, 800, 100, 0, 0, 0, 0])
    assert w == pytest.approx([0.1, 0.1, 2.0, 2.0, 2.0, 2.0, 2.0], abs=1e-6)


def test_class_weights_properties_on_random_counts():
    rng = np.random.default_rng(0)
    for _ in range(50):
        t = rng.integers(0, 10**6, 7) * (rng.random(7) < 0.8)
        w = class_weights(t)
        assert w[0] == 0.1 and np.all(w >= 0.1) and np.all(np.isfinite(w))
        seen = np.flatnonzero(t[1:] > 0) + 1
        # Rarer classes never weigh less than more common ones.
        for a in seen:
            for b in seen:
                if t[a] < t[b]:
                    assert w[a] >= w[b] - 1e-12
    assert class_weights([0] * 7) == pytest.approx([0.1] + [1.0] * 6)
    with pytest.raises(ValueError):
        class_weights([1, -1, 2])


def test_loss_ignores_label_255():
    torch.manual_seed(0)
    logits = torch.randn(2, 7, 4, 4)
    target = torch.randint(0, 7, (2, 4, 4))
    loss_fn = weighted_cross_entropy(np.ones(7))
    masked = target.clone()
    masked[:, :2] = 255
    garbage = logits.clone()
    garbage[:, :, :2] = 1e4 * torch.randn(2, 7, 2, 4)         # anything at ignored pixels
    expected = torch.nn.functional.cross_entropy(logits[:, :, 2:], target[:, 2:])
    assert float(loss_fn(garbage, masked)) == pytest.approx(float(expected), rel=1e-5)


def test_confusion_and_iou_by_hand():
    target = np.array([[0, 0, 1, 1], [2, 2, 255, 3]])
    pred = np.array([[0, 1, 1, 1], [2, 0, 5, 4]])
    c = confusion_matrix(target, pred)
    assert c.sum() == 7 and c[0, 0] == 1 and c[0, 1] == 1 and c[1, 1] == 2 and c[2, 0] == 1 and c[3, 4] == 1
    iou = iou_per_class(c)
    # class 0: tp 1, union 2 + 2 - 1 = 3; class 1: 2 / 3; class 2: 1 / 2; 3, 4: 0; 5, 6: NaN.
    assert iou[:5] == pytest.approx([1 / 3, 2 / 3, 1 / 2, 0, 0])
    assert np.isnan(iou[5]) and np.isnan(iou[6])
    assert mean_iou(c) == pytest.approx((1 / 3 + 2 / 3 + 1 / 2) / 5)
    assert mean_iou(c, skip_empty=True) == pytest.approx((2 / 3 + 1 / 2) / 4)
    assert row_normalised(c)[0, :2] == pytest.approx([0.5, 0.5])
    mask = np.array([[True, True, False, False], [False, False, False, False]])
    assert confusion_matrix(target, pred, mask=mask).sum() == 2


def test_unlabelled_as_empty_counts_255_as_a_weak_empty_target():
    """unlabelled_weight > 0: a 255 pixel is an Empty target of that weight (in the sum and the
    normaliser); -> 0 it tends to the ignoring loss; 0 keeps torch's own loss (same training)."""
    import torch
    from torch import nn

    from model.losses import UnlabelledAsEmpty, weighted_cross_entropy
    rng = np.random.default_rng(3)
    w = rng.uniform(0.1, 2.0, 7)
    logits = torch.from_numpy(rng.normal(size=(2, 7, 6, 5)).astype(np.float32))
    target = torch.from_numpy(rng.integers(0, 7, (2, 6, 5)))
    target[0, :3] = 255
    assert isinstance(weighted_cross_entropy(w), nn.CrossEntropyLoss)
    ignoring = weighted_cross_entropy(w)(logits, target)
    tiny = weighted_cross_entropy(w, unlabelled_weight=1e-9)(logits, target)
    assert isinstance(weighted_cross_entropy(w, unlabelled_weight=1e-9), UnlabelledAsEmpty)
    assert torch.allclose(ignoring, tiny, rtol=1e-5)
    # by hand: every pixel, 255 -> Empty with weight u
    u = 0.3
    t = torch.where(target == 255, 0, target)
    pw = torch.where(target == 255, torch.tensor(u), torch.tensor(w, dtype=torch.float32)[t])
    nll = -torch.log_softmax(logits, 1).gather(1, t[:, None])[:, 0]
    expected = (pw * nll).sum() / pw.sum()
    assert torch.allclose(weighted_cross_entropy(w, unlabelled_weight=u)(logits, target), expected, rtol=1e-5)
    # predicting Empty on the unlabelled pixels lowers this loss, and leaves the ignoring one alone
    towards_empty = logits.clone()
    towards_empty[0, 0, :3] += 5.0
    assert weighted_cross_entropy(w, unlabelled_weight=u)(towards_empty, target) < \
        weighted_cross_entropy(w, unlabelled_weight=u)(logits, target)
    assert torch.equal(weighted_cross_entropy(w)(towards_empty, target), ignoring)
