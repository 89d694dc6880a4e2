"""The oracle calibration (model/oracle_fit.py): its distance, that the shared-work grid gives
oracle.corrupt's confusions, that a grid search finds the setting that made a set of
predictions (erasure included), the level-matched choice and the written report."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from model import oracle_fit
from model.oracle_fit import (OracleSetting, Scored, clean_confusion, compared_classes, confusion19,
                              confusion_distance, fit_oracle, grid_confusions, grid_settings, level_matched,
                              miou_present, noisy_confusion, oracle_confusion)
from pipeline.classes import TRAIN_ID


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


def _network(truths, setting: OracleSetting) -> np.ndarray:
    """The "network": the oracle at ``setting``, with other random streams than the fit's."""
    return sum(confusion19(t, oracle_fit.corrupt(t, setting, np.random.default_rng([99, i])))
               for i, t in enumerate(truths))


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


@pytest.mark.parametrize("seed", range(4))
def test_the_changed_pixels_confusion_is_confusion19(seed):
    rng = np.random.default_rng(seed)
    values = np.array([0, 1, 2, 5, 8, 10, 13, 18, 19, 40, 255], np.uint8)
    for shape in ((1, 1), (3, 7), (50, 61), (16, 16)):
        truth = rng.choice(values, size=shape)
        noisy = np.where(rng.random(shape) < rng.random(), rng.choice(values, size=shape), truth).astype(np.uint8)
        assert np.array_equal(noisy_confusion(truth, noisy, clean_confusion(truth)), confusion19(truth, noisy))


@pytest.mark.parametrize("seed", range(3))
def test_the_shared_work_grid_gives_each_settings_own_confusion(seed):
    rng = np.random.default_rng(seed)
    truths = [_street(rng) for _ in range(3)]
    settings = [OracleSetting(int(rng.integers(0, 3)), float(rng.choice([0, 0.3, 1])), float(rng.choice([0, 0.2])),
                              float(rng.choice([0, 0.5, 1])), int(rng.choice([0, 60])))
                for _ in range(10)]
    for got, s in zip(grid_confusions(truths, settings, seed=seed), settings):
        assert np.array_equal(got, oracle_confusion(truths, s, seed)), s


@pytest.mark.parametrize("true_setting", [OracleSetting(3, 0.5, 0.0), OracleSetting(1, 0.15, 0.2),
                                          OracleSetting(0, 0.15, 0.0, 0.5, 0), OracleSetting(1, 0.0, 0.0, 1.0, 60)])
def test_grid_search_finds_the_setting_that_made_the_predictions(true_setting):
    rng = np.random.default_rng(7)
    truths = [_street(rng) for _ in range(12)]
    network = _network(truths, true_setting)
    grid = {"bloat_px": (0, 1, 3), "edge_noise": (0.0, 0.15, 0.5), "swap_prob": (0.0, 0.2),
            "erase_prob": (0.0, 0.5, 1.0), "erase_area_px": (0, 60)}
    scored = fit_oracle(truths, network, grid_settings(grid), seed=0)
    assert scored[0].setting == true_setting
    assert scored[0].distance < scored[-1].distance / 3
    # the same truths at the setting itself come out nearer than the clean truth does
    clean = sum(confusion19(t, t) for t in truths)
    classes = compared_classes(network, min_pixels=100)
    assert confusion_distance(oracle_confusion(truths, true_setting, 5), network, classes) < \
        confusion_distance(clean, network, classes)


def test_grid_settings_without_erase_keys_and_one_setting_for_erasure_off():
    old = grid_settings({"bloat_px": (0, 2), "edge_noise": (0.3,), "swap_prob": (0.0, 0.1)})
    assert len(old) == 4 and all(s.erase_prob == 0 and s.erase_area_px == 0 for s in old)
    g = grid_settings({"bloat_px": (1,), "edge_noise": (0.3,), "swap_prob": (0.0,),
                       "erase_prob": (0.0, 0.5), "erase_area_px": (0, 100, 1000)})
    assert g == [OracleSetting(1, 0.3, 0.0), OracleSetting(1, 0.3, 0.0, 0.5, 0),
                 OracleSetting(1, 0.3, 0.0, 0.5, 100), OracleSetting(1, 0.3, 0.0, 0.5, 1000)]
    assert len(grid_settings()) == len(set(grid_settings()))


def test_miou_is_the_segmenter_evaluations():
    from model.segmenter_eval import scores

    rng = np.random.default_rng(2)
    conf = rng.integers(0, 1000, (19, 19))
    conf[4] = 0                                          # a class absent from the truth
    conf[:, 7] = 0                                       # one never predicted
    assert miou_present(conf) == pytest.approx(scores(conf)["miou"])


def test_level_matched_is_the_nearest_in_the_band_or_none():
    s = [OracleSetting(k, 0.0, 0.0) for k in range(4)]
    scored = [Scored(s[0], 0.2, 0.40), Scored(s[1], 0.3, 0.78), Scored(s[2], 0.25, 0.95), Scored(s[3], 0.5, 0.80)]
    assert level_matched(scored, 0.79, 0.02).setting == s[1]
    assert level_matched(scored, 0.95, 0.001).setting == s[2]
    assert level_matched(scored, 0.60, 0.05) is None


def test_main_writes_the_three_settings_and_their_classes(tmp_path, monkeypatch):
    """The CLI on a stand-in config: street images, a "network" that erases, a small grid."""
    import model.segmenter

    rng = np.random.default_rng(3)
    truths = [_street(rng) for _ in range(6)]
    network = _network(truths, OracleSetting(0, 0.3, 0.0, 1.0, 0))
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "segmenter_eval.json").write_text(json.dumps({"network": {"confusion": network.tolist()}}))
    params = SimpleNamespace(oracle_bloat_px=2, oracle_edge_noise=0.3, oracle_swap_prob=0.02,
                             oracle_erase_prob=0.0, oracle_erase_area_px=0)
    monkeypatch.setattr(model.segmenter, "load_segmenter_config",
                        lambda path: (SimpleNamespace(run_dir=str(run_dir)), params))
    monkeypatch.setattr(oracle_fit, "heldout_truths", lambda cfg: truths)
    monkeypatch.setattr(oracle_fit, "DEFAULT_GRID", {"bloat_px": (0, 2), "edge_noise": (0.3,), "swap_prob": (0.0,),
                                                     "erase_prob": (0.0, 1.0), "erase_area_px": (0,)})
    out = tmp_path / "out"
    assert oracle_fit.main(["--out-dir", str(out), "--level", "0.5", "--level-tol", "0.5"]) == 0
    fit = json.loads((out / "oracle_fit.json").read_text())
    assert fit["best"]["erase_prob"] == 1.0 and fit["best"]["bloat_px"] == 0
    assert fit["current"] == dict(bloat_px=2, edge_noise=0.3, swap_prob=0.02, erase_prob=0.0, erase_area_px=0,
                                  distance=fit["current_distance"], miou=fit["current"]["miou"])
    assert fit["current_distance"] > fit["best_distance"]
    assert fit["level"]["best"] == fit["best"] and fit["level"]["settings_at_level"] == 4
    md = (out / "oracle_fit.md").read_text()
    for row in ("| current (stages.yaml) | 2 | 0.3 | 0.02 | 0 | 0 |", "| nearest of the grid | 0 | 0.3 | 0 | 1 | 0 |",
                "oracle level-matched IoU / recall", "| car |"):
        assert row in md, row
    assert not (run_dir / "oracle_fit.md").exists()
    # no setting at an unreachable level: said so, and no column for it
    assert oracle_fit.main(["--out-dir", str(out), "--level", "0.01", "--level-tol", "0.001"]) == 0
    md = (out / "oracle_fit.md").read_text()
    assert "(no setting of the grid)" in md and "level-matched IoU" not in md
    assert json.loads((out / "oracle_fit.json").read_text())["level"]["best"] is None
