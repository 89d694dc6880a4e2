"""The trainer's measurement options (issue 12) and model.learning_curve, on two tiny drives
written by pipeline.shards.write_dataset (so they have truth and index.parquet): ``drives``
trains on the first sequence's samples only, ``target: truth`` fits the truth, ``input_scans: 1``
makes (and evaluates) a 1-channel model, ``max_steps`` is a fixed budget, and the learning-curve
script writes its table (its numbers are not checked: a few steps on random data)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from model import evaluate as evaluate_mod
from model import learning_curve as lc
from model import train as train_mod
from model.config import TrainConfig
from model.data import ShardDataset, drive_rows, make_loader
from pipeline.errors import PipelineError
from pipeline.shards import verify_dataset, write_dataset
from test_model_support import label_bands, make_dataset, make_radar, truth_shifted

REPO = Path(__file__).resolve().parents[1]
SIZE, DRIVES = 32, ("drive-a", "drive-b")
PER_DRIVE = {"train": 4, "val": 2, "test": 2}


def write_drives(folder: Path) -> tuple[list[Path], dict[int, str]]:
    """Stack-format samples of two drives (each: 4 train, 2 val, 2 test); radar channel 2 holds
    the sample id. Returns the paths and id -> sequence."""
    rng = np.random.default_rng(3)
    folder.mkdir(parents=True)
    paths, seq_of, sid = [], {}, 0
    for d, seq in enumerate(DRIVES):
        for split, n in PER_DRIVE.items():
            for _ in range(n):
                radar = make_radar(rng, sid, SIZE, False, block_px=8)
                paths.append(folder / f"{sid}.npz")
                np.savez(paths[-1], radar=radar, label=label_bands(radar[0]), truth=truth_shifted(radar[0]),
                         timestamp=np.int64(10**15 + 1000 * sid), pose=np.eye(4), sequence=np.array(seq),
                         split=np.array(split), resolution_m=np.float64(0.5))
                seq_of[sid] = seq
                sid += 1
    return paths, seq_of


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    """(dataset dir, id -> sequence): shards of 3 samples, so shards mix the two drives."""
    tmp = tmp_path_factory.mktemp("town")
    paths, seq_of = write_drives(tmp / "samples")
    out = tmp / "shards" / "town-tiny"
    manifest = write_dataset(paths, out, name="town-tiny", fingerprint="fptown", config={}, samples_per_shard=3,
                             progress=False)
    assert manifest["has_truth"] and verify_dataset(out) == []
    return out, seq_of


def cfg(**kw) -> TrainConfig:
    base = dict(width=0.125, epochs=1, batch_size=4, lr=0.01, num_workers=0, device="cpu", seed=0,
                eval_figures=0, foreshortened_radius_m=5.0, threads=1,
                unlabelled_weight=0.0)
    return TrainConfig(**{**base, **kw})


def ids_of(ds: ShardDataset) -> list[int]:
    return [int(round(float(x[i, 2, 0, 0]) * 255)) for x, *_ in make_loader(ds, 4, 0) for i in range(len(x))]


def test_drives_picks_the_first_sequences_from_the_index(town, tmp_path):
    data, seq_of = town
    sel = drive_rows(data, 1)
    assert sel.sequences == ("drive-a",) and sel.samples("train") == 4 and sel.samples("test") == 2
    ds = ShardDataset(data, "train", rows=sel.rows["train"])
    assert len(ds) == 4 and {seq_of[i] for i in ids_of(ds)} == {"drive-a"}
    # Choosing every row is exactly the unrestricted stream (order and flips).
    full = drive_rows(data, 2)
    for epoch in (0, 1):
        a, b = ShardDataset(data, "train", rows=full.rows["train"]), ShardDataset(data, "train")
        a.set_epoch(epoch), b.set_epoch(epoch)
        for (xa, ya), (xb, yb) in zip(make_loader(a, 4, 0), make_loader(b, 4, 0)):
            assert torch.equal(xa, xb) and torch.equal(ya, yb)
    with pytest.raises(Exception, match="holds 2 sequence"):
        drive_rows(data, 3)

    metrics = train_mod.train(cfg(drives=1), data, tmp_path / "run", progress=False)
    assert metrics["train_samples"] == 4 and metrics["val_samples"] == 2 and metrics["sequences"] == ["drive-a"]
    assert metrics["class_pixels_train"] == sel.class_pixels["train"].tolist()


def test_target_truth_fits_the_truth(town, tmp_path):
    data, _ = town
    labels = train_mod.train(cfg(max_steps=1), data, tmp_path / "labels", progress=False)
    truth = train_mod.train(cfg(max_steps=1, target="truth"), data, tmp_path / "truth", progress=False)
    # Same model, same first batch; labels and truth differ, so the first loss does too.
    assert truth["epochs"][0]["train_loss"] != pytest.approx(labels["epochs"][0]["train_loss"])
    manifest = json.loads((data / "manifest.json").read_text())
    want = np.sum([s["truth_class_pixels"] for s in manifest["shards"] if s["split"] == "train"], axis=0)
    assert truth["class_pixels_train"] == want.tolist() and truth["target"] == "truth"
    batch = next(iter(make_loader(ShardDataset(data, "train", shuffle=False, flips=False, with_truth=True), 4, 0)))
    x, y = train_mod.batch_xy(batch, cfg(target="truth"))
    assert torch.equal(y, batch[2]) and not torch.equal(y, batch[1])
    # A dataset without truth: one clear error naming it.
    plain = make_dataset(tmp_path / "plain", {"train": 4}, size=32, per_shard=4)
    with pytest.raises(PipelineError, match=rf"{plain}.*no truth"):
        train_mod.train(cfg(target="truth"), plain, tmp_path / "x", progress=False)


def test_input_scans_one_builds_and_evaluates_a_one_channel_model(town, tmp_path, monkeypatch):
    data, _ = town
    run = tmp_path / "run"
    train_mod.train(cfg(max_steps=2, input_scans=1), data, run, progress=False)
    ckpt = train_mod.load_checkpoint(run / "last.pt")
    assert ckpt["config"]["input_scans"] == 1
    first = next(v for k, v in ckpt["model"].items() if v.ndim == 4)
    assert first.shape[1] == 1                                  # the first conv takes one channel
    seen = []
    forward = evaluate_mod.RSSNet.forward
    monkeypatch.setattr(evaluate_mod.RSSNet, "forward", lambda self, x: seen.append(x.shape[1]) or forward(self, x))
    res = evaluate_mod.evaluate(cfg(), data, run, progress=False, figures=False)  # the checkpoint says 1, not cfg
    assert res["input_channels"] == 1 and set(seen) == {1}
    x = torch.rand(2, 3, SIZE, SIZE)
    assert torch.equal(train_mod.select_scans(x, 1), x[:, :1]) and train_mod.select_scans(x, None) is x
    with pytest.raises(PipelineError, match="input_scans is 4"):
        train_mod.select_scans(x, 4)


def test_max_steps_is_a_fixed_budget(town, tmp_path):
    data, _ = town
    # 8 train samples, batch 4: 2 steps per epoch; 3 steps = 2 epochs, the second cut short.
    metrics = train_mod.train(cfg(max_steps=3, epochs=50), data, tmp_path / "run", progress=False)
    assert [e["steps_end"] for e in metrics["epochs"]] == [2, 3] and metrics["total_steps"] == 3
    assert metrics["epochs"][-1]["lr_end"] == pytest.approx(train_mod.lr_at(2, 3, 0.01))


def write_config(tmp: Path, data: Path) -> Path:
    """The shipped stages.yaml with this dataset's name and paths."""
    doc = yaml.safe_load((REPO / "stages.yaml").read_text())
    doc["dataset"]["name"] = data.name
    doc["paths"] = {**doc["paths"], "shards": str(data.parent), "runs": str(tmp / "runs")}
    path = tmp / "stages.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_learning_curve_writes_its_table_and_resumes(town, tmp_path, capsys):
    data, _ = town
    config = write_config(tmp_path, data)
    argv = ["--config", str(config), "--drives", "1,2", "--steps", "2", "--upper-bound", "--one-scan",
            "--no-progress", "--no-figures", "--width", "0.125", "--device", "cpu", "--num-workers", "0", "--eval-figures", "0",
            "--foreshortened-radius-m", "5", "--crop-px", "16"]       # the shipped crop is wider than these samples
    assert lc.main(argv) == 0
    out = tmp_path / "runs" / "learning_curve"
    table = (out / "learning_curve.md").read_text()
    header = "| " + " | ".join(lc.COLUMNS) + " |"
    assert header in table
    rows = list(csv.DictReader((out / "learning_curve.csv").open()))
    assert [r["variant"] for r in rows][:4] == ["d1", "d2", "truth", "1scan"]
    assert [r["variant"] for r in rows][4:] == ["majority (Empty)", rows[5]["variant"], "weak labels (255 = Empty)",
                                                "weak labels (labelled only)"]
    assert rows[5]["variant"].startswith("threshold (")
    assert [r["train samples"] for r in rows[:4]] == ["4", "8", "8", "8"]
    assert all(r["steps"] == "2" for r in rows[:4])
    assert all(r["labels full"] and r["truth full"] for r in rows[:4])
    saved = json.loads((out / "learning_curve.json").read_text())
    assert saved["steps"] == 2 and saved["rows"][3]["details"]["input_channels"] == 1
    assert (tmp_path / "runs" / "default-lc-truth" / "eval.json").exists()
    # A second run retrains and re-evaluates nothing.
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "runs").glob("default-lc-*/*.pt")}
    capsys.readouterr()
    assert lc.main(argv) == 0
    assert capsys.readouterr().out.count("not retrained") == 4
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert list(csv.DictReader((out / "learning_curve.csv").open())) == rows
    # A run recorded before a TrainConfig field existed is read with that field's default: the
    # same run where the config asks for the default (target: labels), another run where it
    # asks for something else (the command line's foreshortened_radius_m 5 against the default 40).
    metrics = tmp_path / "runs" / "default-lc-d1" / "metrics.json"
    record = json.loads(metrics.read_text())
    assert record["config"]["target"] == TrainConfig().target
    record["config"].pop("target")
    metrics.write_text(json.dumps(record))
    assert lc.main(argv) == 0
    assert capsys.readouterr().out.count("not retrained") == 4
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert record["config"]["foreshortened_radius_m"] != TrainConfig().foreshortened_radius_m
    record["config"].pop("foreshortened_radius_m")
    metrics.write_text(json.dumps(record))
    assert lc.main(argv) == 0
    assert capsys.readouterr().out.count("not retrained") == 3
    record = json.loads(metrics.read_text())                  # d1 retrained: recorded afresh
    record["config"]["unlabelled_weight"] = 0.5
    metrics.write_text(json.dumps(record))
    assert lc.main(argv) == 0
    assert capsys.readouterr().out.count("not retrained") == 3

def test_learning_curve_refuses_impossible_drive_counts(town):
    with pytest.raises(PipelineError, match="1..2"):
        lc.plan_variants(2, [1, 3], False, False)
    assert [v.name for v in lc.plan_variants(16, None, True, True)] == ["d1", "d2", "d4", "d16", "truth", "1scan"]
    assert [v.name for v in lc.plan_variants(2, None, False, False)] == ["d1", "d2"]
