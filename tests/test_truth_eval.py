"""Evaluation against the simulator's visible truth, end to end: stack-format samples with
``truth`` -> write_dataset -> evaluate, on hand-made labels whose scores against the truth are
known, and a model / baselines recomputed here pixel by pixel."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model import evaluate as evaluate_mod
from model import train as train_mod
from model.config import TrainConfig
from model.rssnet import RSSNet
from pipeline.classes import CONSTRUCTION, EMPTY, IGNORE, VEGETATION, VEHICLE
from pipeline.shards import open_dataset, read_shard, verify_dataset, write_dataset

SIZE, RESOLUTION, RADIUS, WIDTH = 32, 0.5, 5.0, 0.125


def hand_truth() -> np.ndarray:
    """Columns 0..3 hidden (255); rows 0..7 Construction, 8..15 Vehicle, 16..31 Empty."""
    truth = np.zeros((SIZE, SIZE), np.uint8)
    truth[:8] = CONSTRUCTION
    truth[8:16] = VEHICLE
    truth[:, :4] = IGNORE
    return truth


def hand_label() -> np.ndarray:
    """The truth, but 64 Vehicle pixels labelled Construction, 56 Construction pixels 255, and
    Vegetation where the truth is hidden (which must never be scored)."""
    label = hand_truth()
    label[8:16, 4:12] = CONSTRUCTION
    label[0:2, 4:] = IGNORE
    label[:, :4] = VEGETATION
    return label


def write_samples(folder: Path, test_label: np.ndarray, test_truth: np.ndarray, seed: int = 0) -> list[Path]:
    """2 train samples (random classes) and 2 test samples with the given label and truth."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    paths = []
    for i, split in enumerate(("train", "train", "test", "test")):
        if split == "train":
            label, truth = (rng.integers(0, 7, (SIZE, SIZE), dtype=np.uint8) for _ in range(2))
        else:
            label, truth = test_label, test_truth
        paths.append(folder / f"{i}.npz")
        np.savez(paths[-1], radar=rng.integers(0, 256, (3, SIZE, SIZE), dtype=np.uint8), label=label, truth=truth,
                 timestamp=np.int64(1_000 + i), pose=np.eye(4), sequence=np.array("sim"), split=np.array(split),
                 resolution_m=np.float64(RESOLUTION))
    return paths


def make_truth_dataset(tmp: Path, label: np.ndarray, truth: np.ndarray) -> Path:
    out = tmp / "shards" / "ds"
    manifest = write_dataset(write_samples(tmp / "samples", label, truth), out, name="ds", fingerprint="fptruth",
                             config={}, samples_per_shard=2, progress=False)
    assert manifest["has_truth"] and verify_dataset(out) == []
    return out


def make_checkpoint(run: Path) -> None:
    """An untrained RSS-Net in the trainer's checkpoint format (evaluate only needs these keys)."""
    torch.manual_seed(0)
    model = RSSNet(width=WIDTH)
    train_mod.save_checkpoint(run / train_mod.LAST, {"model": model.state_dict(), "config": {"width": WIDTH},
                                                     "epoch": 0})


def cfg() -> TrainConfig:
    return TrainConfig(width=WIDTH, batch_size=4, num_workers=0, device="cpu", eval_figures=1,
                       foreshortened_radius_m=RADIUS, threads=1, unlabelled_weight=0.0)


def direct_confusion(truth: np.ndarray, pred: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Counts (rows = truth) over the pixels in ``keep`` where the truth is not hidden."""
    keep = keep & (truth != IGNORE)
    conf = np.zeros((7, 7), np.int64)
    np.add.at(conf, (truth[keep].astype(int), pred[keep].astype(int)), 1)
    return conf


def direct_iou(conf: np.ndarray) -> list[float | None]:
    """IoU per class straight from the definition, None for a class neither present nor predicted."""
    out = []
    for c in range(7):
        tp, fp, fn = conf[c, c], conf[:, c].sum() - conf[c, c], conf[c, :].sum() - conf[c, c]
        out.append(None if tp + fp + fn == 0 else tp / (tp + fp + fn))
    return out


def iou_list(section: dict) -> list[float | None]:
    return list(section["iou"].values())


def test_labels_vs_truth_on_a_known_confusion(tmp_path, capsys):
    data = make_truth_dataset(tmp_path, hand_label(), hand_truth())
    run = tmp_path / "run"
    make_checkpoint(run)
    res = evaluate_mod.evaluate(cfg(), data, run, progress=False)
    saved = json.loads((run / "eval.json").read_text())
    assert saved == json.loads(json.dumps(res)) and saved["has_truth"] is True
    truth = saved["truth"]
    assert set(truth) == {"note", "model", "labels_ignore_as_empty", "labels_where_labelled", "baselines"}

    # Two test samples, each: truth Construction 224 px, Vehicle 224, Empty 448 (hidden left out).
    # 255 as Empty: Construction TP 168, 56 -> Empty, 64 Vehicle -> Construction.
    full = truth["labels_ignore_as_empty"]["full"]
    want = np.zeros((7, 7), np.int64)
    want[EMPTY, EMPTY], want[CONSTRUCTION, CONSTRUCTION], want[CONSTRUCTION, EMPTY] = 896, 336, 112
    want[VEHICLE, CONSTRUCTION], want[VEHICLE, VEHICLE] = 128, 320
    assert np.array_equal(full["confusion_counts"], want)
    assert iou_list(full) == pytest.approx([8 / 9, 7 / 12, None, None, 5 / 7, None, None])
    assert full["miou"] == pytest.approx((8 / 9 + 7 / 12 + 5 / 7) / 3)
    assert full["miou_non_empty"] == pytest.approx((7 / 12 + 5 / 7) / 2)
    assert full["confusion_normalised"][CONSTRUCTION][EMPTY] == pytest.approx(0.25)
    # Only where labelled: the 112 unlabelled Construction pixels are not scored.
    lab = truth["labels_where_labelled"]["full"]
    want[CONSTRUCTION, EMPTY] = 0
    assert np.array_equal(lab["confusion_counts"], want)
    assert iou_list(lab) == pytest.approx([1.0, 21 / 29, None, None, 5 / 7, None, None])
    assert lab["miou_non_empty"] == pytest.approx((21 / 29 + 5 / 7) / 2)
    assert lab["labelled_fraction"] == pytest.approx(1680 / 1792)

    # Within 5 m: the same comparisons, recounted here pixel by pixel.
    near = np.broadcast_to(evaluate_mod.radius_mask(SIZE, RESOLUTION, RADIUS), (SIZE, SIZE))
    label, t = hand_label(), hand_truth()
    as_empty = np.where(label == IGNORE, EMPTY, label)
    for name, pred, keep in (("labels_ignore_as_empty", as_empty, near),
                             ("labels_where_labelled", label, near & (label != IGNORE))):
        section = truth[name]["foreshortened"]
        conf = 2 * direct_confusion(t, pred, keep)
        assert section["radius_m"] == RADIUS and np.array_equal(section["confusion_counts"], conf)
        assert iou_list(section) == pytest.approx(direct_iou(conf))
        assert 0 < section["pixels"] < truth[name]["full"]["pixels"]

    # The model and the baselines against the truth, recomputed from the shards.
    shards = [read_shard(e.path) for e in open_dataset(data).shards("test")]
    radar = np.concatenate([s["radar"] for s in shards])
    t_all = np.concatenate([s["truth"] for s in shards])
    ckpt = train_mod.load_checkpoint(run / train_mod.LAST)
    model = RSSNet(width=WIDTH)
    model.load_state_dict(ckpt["model"])
    with torch.no_grad():
        pred = model.eval()(torch.from_numpy(radar.astype(np.float32) / np.float32(255.0))).argmax(1).numpy()
    thr = truth["baselines"]["threshold"]
    assert thr["tau"] == saved["baselines"]["threshold"]["tau"]
    thr_pred = np.where(radar[:, 0] > thr["tau"], saved["class_names"].index(thr["class"]), EMPTY)
    for horizon, keep in (("full", np.ones_like(t_all, bool)), ("foreshortened", np.broadcast_to(near, t_all.shape))):
        assert np.array_equal(truth["model"][horizon]["confusion_counts"], direct_confusion(t_all, pred, keep))
        assert np.array_equal(thr[horizon]["confusion_counts"], direct_confusion(t_all, thr_pred, keep))
        rows = np.array(truth["baselines"]["majority"][horizon]["confusion_counts"]).sum(1)
        assert np.array_equal(rows, direct_confusion(t_all, t_all, keep).sum(1))
    # The label scores are today's protocol: against the weak labels, label 255 not scored.
    l_all = np.concatenate([s["label"] for s in shards])
    model_vs_labels = direct_confusion(l_all, pred, np.ones_like(l_all, bool))
    assert np.array_equal(saved["full"]["confusion_counts"], model_vs_labels)

    figures = saved["figures"]
    assert {"figures/confusion_truth_full.png", "figures/confusion_truth_foreshortened.png",
            "figures/confusion_labels_vs_truth_full.png"} <= set(figures) and len(figures) == 5 + 1
    assert all((run / f).stat().st_size > 1000 for f in figures)
    out = capsys.readouterr().out
    for row in ("RSS-Net vs labels", "RSS-Net vs truth", "labels vs truth (255 = Empty)",
                "labels vs truth (labelled only)", "majority vs truth", "threshold vs truth"):
        assert row in out
    assert f"  {'labels vs truth (255 = Empty)':<34} {(7 / 12 + 5 / 7) / 2:.3f} / " in out


def test_labels_equal_to_truth_score_one(tmp_path):
    truth = hand_truth()
    data = make_truth_dataset(tmp_path, truth, truth)
    run = tmp_path / "run"
    make_checkpoint(run)
    saved = evaluate_mod.evaluate(cfg(), data, run, progress=False)
    for name in ("labels_ignore_as_empty", "labels_where_labelled"):
        for horizon in ("full", "foreshortened"):
            section = saved["truth"][name][horizon]
            assert section["miou"] == 1.0 and section["miou_non_empty"] == 1.0
            assert [v for v in section["iou"].values() if v is not None] == [1.0, 1.0, 1.0]
    assert saved["truth"]["labels_where_labelled"]["full"]["labelled_fraction"] == 1.0
    # Labels = truth (hidden where the labels ignore): the model scores the same against both.
    for horizon in ("full", "foreshortened"):
        assert saved["truth"]["model"][horizon]["confusion_counts"] == saved[horizon]["confusion_counts"]
        assert saved["truth"]["baselines"]["threshold"][horizon]["confusion_counts"] == \
               saved["baselines"]["threshold"][horizon]["confusion_counts"]
