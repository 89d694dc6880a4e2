"""The trainer: loss goes down, resume continues where it stopped (and matches an
uninterrupted run), checkpoints load with weights_only=True; evaluate writes its report."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from model import evaluate as evaluate_mod
from model import train as train_mod
from model.config import TrainConfig
from model.train import load_train_config
from pipeline.errors import ConfigError
from test_model_support import label_bands, make_dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("shards"), {"train": 16, "val": 4, "test": 4}, size=32,
                        per_shard=4, label_fn=label_bands, seed=1, block_px=8)


def cfg(**kw) -> TrainConfig:
    base = dict(width=0.125, epochs=1, batch_size=4, lr=0.01, num_workers=0, device="cpu", seed=0,
                eval_figures=2, foreshortened_radius_m=5.0, threads=1, unlabelled_weight=0.0)
    return TrainConfig(**{**base, **kw})


def test_short_run_lowers_the_loss(tiny, tmp_path):
    # No flips: the fastest-learning setting for so few steps (48); deterministic on CPU.
    metrics = train_mod.train(cfg(epochs=12, flips=False), tiny, tmp_path / "run", progress=False)
    losses = [e["train_loss"] for e in metrics["epochs"]]
    assert len(losses) == 12 and all(np.isfinite(losses))
    assert losses[-1] < 0.9 * losses[0], losses
    assert all(e["val_miou"] is not None and "val_iou" in e for e in metrics["epochs"])
    assert (tmp_path / "run" / "best.pt").exists()


def test_resume_continues_from_the_saved_epoch(tiny, tmp_path, capsys):
    run = tmp_path / "run"
    train_mod.train(cfg(epochs=1), tiny, run, progress=False)
    assert json.loads((run / "metrics.json").read_text())["epochs"][0]["epoch"] == 0
    capsys.readouterr()
    train_mod.train(cfg(epochs=2), tiny, run, progress=False)
    assert "resuming" in capsys.readouterr().out
    metrics = json.loads((run / "metrics.json").read_text())
    assert [e["epoch"] for e in metrics["epochs"]] == [0, 1]
    ckpt = torch.load(run / "last.pt", weights_only=True)
    assert ckpt["epoch"] == 2 and ckpt["data_state"]["next_epoch"] == 2
    # A finished run is not trained again; --fresh starts over.
    train_mod.train(cfg(epochs=2), tiny, run, progress=False)
    assert "nothing to do" in capsys.readouterr().out
    assert (run / "best.pt").exists()
    train_mod.train(cfg(epochs=1, seed=1), tiny, run, fresh=True, progress=False)
    assert torch.load(run / "last.pt", weights_only=True)["epoch"] == 1
    assert torch.load(run / "best.pt", weights_only=True)["config"]["seed"] == 1   # not the old one
    assert len(json.loads((run / "metrics.json").read_text())["epochs"]) == 1


def test_a_run_of_another_dataset_is_moved_aside_and_training_starts_over(tiny, tmp_path, capsys):
    """make labels changed the labels: make train must not call the old run finished."""
    run = tmp_path / "run"
    train_mod.train(cfg(epochs=1), tiny, run, progress=False)
    old = torch.load(run / "last.pt", weights_only=True)
    other = make_dataset(tmp_path / "other", {"train": 16, "val": 4, "test": 4}, size=32, per_shard=4,
                         label_fn=label_bands, seed=2, block_px=8, fingerprint="e" * 16)
    capsys.readouterr()
    metrics = train_mod.train(cfg(epochs=1), other, run, progress=False)
    out = capsys.readouterr().out
    aside = run / f"previous-{str(old['dataset_fingerprint'])[:12]}"
    assert "training from scratch" in out and "nothing to do" not in out and "resuming" not in out
    assert len(metrics["epochs"]) == 1
    new = torch.load(run / "last.pt", weights_only=True)
    assert new["dataset_fingerprint"] != old["dataset_fingerprint"]
    kept = torch.load(aside / "last.pt", weights_only=True)                  # nothing deleted
    assert kept["dataset_fingerprint"] == old["dataset_fingerprint"] and (aside / "metrics.json").exists()
    capsys.readouterr()
    train_mod.train(cfg(epochs=1), other, run, progress=False)              # same dataset: finished
    assert "nothing to do" in capsys.readouterr().out


def test_resume_after_a_crash_matches_an_uninterrupted_run(tiny, tmp_path, monkeypatch):
    straight = tmp_path / "straight"
    train_mod.train(cfg(epochs=2), tiny, straight, progress=False)
    ref = torch.load(straight / "last.pt", weights_only=True)

    crashed = tmp_path / "crashed"
    real_save_json = train_mod.save_json

    def save_then_crash(path, obj):
        real_save_json(path, obj)
        raise KeyboardInterrupt("simulated crash after epoch 1")

    monkeypatch.setattr(train_mod, "save_json", save_then_crash)
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(cfg(epochs=2), tiny, crashed, progress=False)
    assert torch.load(crashed / "last.pt", weights_only=True)["epoch"] == 1
    monkeypatch.setattr(train_mod, "save_json", real_save_json)
    train_mod.train(cfg(epochs=2), tiny, crashed, progress=False)
    resumed = torch.load(crashed / "last.pt", weights_only=True)
    assert resumed["epoch"] == 2
    for k, v in ref["model"].items():
        assert torch.equal(v, resumed["model"][k]), k          # deterministic on CPU, resume exact
    assert not list(crashed.glob(".*tmp*"))                    # no half-written files left


def test_checkpoint_loads_with_weights_only(tiny, tmp_path):
    train_mod.train(cfg(), tiny, tmp_path / "run", progress=False)
    ckpt = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert {"model", "optimizer", "epoch", "config", "data_state", "class_weights"} <= set(ckpt)
    assert ckpt["config"]["width"] == 0.125
    with pytest.raises(Exception, match="width"):
        train_mod.train(cfg(width=0.25), tiny, tmp_path / "run", progress=False)


def test_evaluate_writes_report_and_figures(tiny, tmp_path):
    run = tmp_path / "run"
    train_mod.train(cfg(epochs=2), tiny, run, progress=False)
    res = evaluate_mod.evaluate(cfg(), tiny, run, progress=False)
    saved = json.loads((run / "eval.json").read_text())
    assert saved["samples"] == 4 and saved["split"] == "test"
    for key in ("full", "foreshortened"):
        norm = np.array(saved[key]["confusion_normalised"])
        counts = np.array(saved[key]["confusion_counts"])
        present = counts.sum(1) > 0
        assert np.allclose(norm[present].sum(1), 1.0)
    # Radius 5 m at 0.5 m/px: pixels within 10 px of the centre of a 32 px image.
    mask = evaluate_mod.radius_mask(32, 0.5, 5.0)
    assert saved["foreshortened"]["pixels"] <= 4 * mask.sum() < saved["full"]["pixels"]
    assert set(saved["baselines"]) == {"majority", "threshold"}
    assert saved["has_truth"] is False and "truth" not in saved     # no truth: today's report only
    for f in saved["figures"]:
        assert (run / f).stat().st_size > 1000
    assert len(saved["figures"]) == 2 + 2
    assert res["full"]["miou"] == saved["full"]["miou"]
    # Baselines score the same pixels as the model; the threshold baseline equals a direct
    # per-pixel prediction from the shard files (read here with h5py, no loader).
    radar, label = [], []
    for f in sorted(tiny.glob("test-*.h5")):
        with h5py.File(f) as h:
            radar.append(h["radar"][:, 0])
            label.append(h["label"][:])
    radar, label = np.concatenate(radar), np.concatenate(label)
    thr = saved["baselines"]["threshold"]
    cls = saved["class_names"].index(thr["class"])
    pred = np.where(radar > thr["tau"], cls, 0)
    near = np.broadcast_to(mask, label.shape)
    for key, keep in (("full", label != 255), ("foreshortened", (label != 255) & near)):
        direct = np.zeros((7, 7), np.int64)
        np.add.at(direct, (label[keep].astype(int), pred[keep]), 1)
        assert np.array_equal(np.array(thr[key]["confusion_counts"]), direct)
        model_rows = np.array(saved[key]["confusion_counts"]).sum(1)
        assert np.array_equal(np.array(saved["baselines"]["majority"][key]["confusion_counts"]).sum(1), model_rows)


def test_threshold_baseline_fit_by_hand():
    hist = np.zeros((7, 256), np.int64)
    hist[0, :100] = 10          # Empty: dark
    hist[0, 150] = 5            # a few bright Empty pixels
    hist[2, 120:130] = 4        # Pole-like: 40 pixels at 120..129
    hist[2, 90] = 2             # ...and 2 dark ones
    # tau = 119: TP 40, FP 5, FN 2 -> IoU 40/47; tau = 89 would add 100 FP; tau = 150 loses all.
    tau = evaluate_mod.fit_threshold(hist, 2)
    assert tau in range(99, 120)             # any tau in 99..119 separates the same pixels
    assert tau == 99                         # the smallest on ties
    conf = evaluate_mod.threshold_confusions(hist, 2)[tau + 1]
    assert conf[2, 2] == 40 and conf[0, 2] == 5 and conf[2, 0] == 2 and conf[0, 0] == 1000


def test_radius_mask_uses_the_sdk_grid():
    m = evaluate_mod.radius_mask(4, 1.0, 0.75)   # pixel centres at -1.5, -0.5, 0.5, 1.5
    assert m.sum() == 4 and m[1:3, 1:3].all()


def _train_yaml(tmp_path: Path, train: str) -> Path:
    """A minimal stages.yaml (one stage; the drive need not exist) with this ``train:`` body."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    p = tmp_path / "stages.yaml"
    p.write_text("dataset:\n  name: ds\n  sequences: [raw/drive]\npaths:\n  shards: sh\n  runs: runs\n"
                 "stages:\n  segment: {}\ntrain:\n" + "".join(f"  {line}\n" for line in train.splitlines()))
    return p


def test_config_overrides_and_errors(tmp_path):
    # A train: section and command-line overrides, both checked by pipeline.config's checker.
    yaml_path = _train_yaml(tmp_path, "epochs: 3\nwidth: 0.5")
    c, _, _ = load_train_config(yaml_path, ["--epochs", "2", "--device", "cpu", "--amp", "false"])
    assert (c.epochs, c.width, c.device, c.amp) == (2, 0.5, "cpu", False)
    for body, key in (("width: -1", "train.width"), ("device: tpu", "train.device"), ("epoch: 3", "unknown")):
        with pytest.raises(ConfigError, match=key):
            load_train_config(_train_yaml(tmp_path / "bad", body))
    with pytest.raises(ConfigError, match="command line: train.epochs: expected an integer, got 'two'"):
        load_train_config(yaml_path, ["--epochs", "two"])
    with pytest.raises(ConfigError, match="command line: train.width: must be > 0"):
        load_train_config(yaml_path, ["--width=-1"])
    # Paths relative to the yaml file, and the CLI end to end.
    yaml_path = _train_yaml(tmp_path, "epochs: 5\nwidth: 0.125")
    c, ds_dir, runs = load_train_config(yaml_path, ["--epochs", "1", "--batch-size=2"])
    assert (c.epochs, c.batch_size, c.width) == (1, 2, 0.125)
    assert ds_dir == tmp_path / "sh" / "ds" and runs == tmp_path / "runs"
    with pytest.raises(ConfigError, match="unknown training option --bogus"):
        load_train_config(yaml_path, ["--bogus", "1"])
    make_dataset(tmp_path / "sh", {"train": 4, "test": 4}, size=32, per_shard=4, name="ds")
    argv = ["--config", str(yaml_path), "--epochs", "1", "--device", "cpu", "--num-workers", "0", "--no-progress"]
    assert train_mod.main(argv) == 0          # an empty val split is skipped with a message
    assert (tmp_path / "runs" / "default" / "last.pt").exists()
    assert not (tmp_path / "runs" / "default" / "best.pt").exists()
    assert evaluate_mod.main(argv[:2] + ["--device", "cpu", "--no-progress"]) == 0
    assert (tmp_path / "runs" / "default" / "eval.json").exists()


def test_model_command_lines_share_the_pipeline_error_policy(tmp_path, capsys):
    """A bad config is one 'error:' line and exit code 1, as for every python -m pipeline verb."""
    from model import evaluate as evaluate_mod, train as train_mod
    from pipeline.errors import run_verb
    missing = str(tmp_path / "missing.yaml")
    for main in (train_mod.main, evaluate_mod.main):
        assert run_verb(main, ["--config", missing]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and "missing.yaml" in err[0]


def test_empty_weight_reaches_the_loss_and_is_validated(tiny, tmp_path):
    metrics = train_mod.train(cfg(epochs=1, empty_weight=0.4), tiny, tmp_path / "run", progress=False)
    assert metrics["class_weights"][0] == pytest.approx(0.4)
    with pytest.raises(ValueError, match="empty_weight"):
        TrainConfig(empty_weight=0.0).validate()
