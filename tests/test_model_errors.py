"""Damaged inputs to model.train / model.evaluate (issue 14 item 5): every error names the file
and is one line, a corrupt shard is caught against the manifest before training (and, if it
slips through, is still named from inside a DataLoader worker), and a broken checkpoint never
brings torch's advice to load with weights_only=False; a broken last.pt points at --fresh."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest

from model import evaluate as evaluate_mod
from model import train as train_mod
from model.config import TrainConfig
from model.data import ShardDataset, make_loader
from pipeline.errors import FormatError, PipelineError
from pipeline.shards import sha256_of
from test_model_support import make_dataset

SHARD = "train-00000-of-00002.h5"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("shards"), {"train": 8, "test": 4}, size=32, per_shard=4)


def cfg(**kw) -> TrainConfig:
    base = dict(width=0.125, epochs=1, batch_size=4, num_workers=0, device="cpu", eval_figures=0,
                foreshortened_radius_m=5.0, threads=1, unlabelled_weight=0.0)
    return TrainConfig(**{**base, **kw})


def corrupt_copy(src, dst, *, fix_manifest: bool):
    """A copy of the dataset whose first train shard has damaged radar chunk bytes (the file
    still opens); ``fix_manifest`` also rewrites its size and sha256 in the manifest."""
    shutil.copytree(src, dst)
    path = dst / SHARD
    with h5py.File(path) as f:
        offset = f["radar"].id.get_chunk_info(1).byte_offset
    data = bytearray(path.read_bytes())
    for i in range(offset + 10, offset + 40):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    if fix_manifest:
        manifest = json.loads((dst / "manifest.json").read_text())
        entry = next(s for s in manifest["shards"] if s["file"] == SHARD)
        entry.update(sha256=sha256_of(path), bytes=path.stat().st_size)
        (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


def test_a_corrupt_shard_is_caught_against_the_manifest_before_training(tiny, tmp_path):
    bad = corrupt_copy(tiny, tmp_path / "bad", fix_manifest=False)
    with pytest.raises(FormatError, match=rf"{SHARD}: sha256 differs .*corrupt"):
        train_mod.train(cfg(), bad, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "last.pt").exists()
    (bad / SHARD).write_bytes((bad / SHARD).read_bytes()[:1000])
    with pytest.raises(FormatError, match=rf"{SHARD}: 1000 bytes, the manifest says"):
        train_mod.train(cfg(), bad, tmp_path / "run", progress=False)


@pytest.mark.parametrize("workers", [0, 1])
def test_a_corrupt_shard_read_in_a_worker_is_named(tiny, tmp_path, workers):
    bad = corrupt_copy(tiny, tmp_path / "bad", fix_manifest=True)
    with pytest.raises(FormatError) as err:
        for _ in make_loader(ShardDataset(bad, "train", shuffle=False), 2, workers):
            pass
    msg = str(err.value)
    assert msg.startswith(str(bad / SHARD) + ": cannot read samples") and "\n" not in msg
    assert err.value.path == str(bad / SHARD)


def test_command_line_names_the_corrupt_shard_in_one_line(tiny, tmp_path, capsys):
    import yaml

    from pipeline.errors import run_verb
    from test_learning_curve import REPO
    bad = corrupt_copy(tiny, tmp_path / "shards" / "bad", fix_manifest=True)
    doc = yaml.safe_load((REPO / "stages.yaml").read_text())
    doc["dataset"]["name"] = "bad"
    doc["paths"] = {**doc["paths"], "shards": str(tmp_path / "shards"), "runs": str(tmp_path / "runs")}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    argv = ["--config", str(tmp_path / "s.yaml"), "--width", "0.125", "--epochs", "1", "--device", "cpu",
            "--num-workers", "1", "--no-progress", "--crop-px", "16"]
    assert run_verb(train_mod.main, argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {bad / SHARD}: cannot read samples"), err


@pytest.mark.parametrize("damage", ["random", "truncated", "not_ours"])
def test_a_broken_checkpoint_is_named_without_weights_only_advice(tiny, tmp_path, damage):
    run = tmp_path / "run"
    train_mod.train(cfg(), tiny, run, progress=False)
    last = run / "last.pt"
    if damage == "random":
        last.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    elif damage == "truncated":
        last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    else:
        import torch
        torch.save({"weights": torch.zeros(2)}, last)
    for call in (lambda: evaluate_mod.evaluate(cfg(), tiny, run, checkpoint=last, progress=False, figures=False),
                 lambda: train_mod.load_checkpoint(last)):
        with pytest.raises(PipelineError) as err:
            call()
        msg = str(err.value)
        assert msg.startswith(f"{last}: not a") and "weights_only" not in msg and "\n" not in msg
    # Resuming from it says what to do; --fresh does it.
    with pytest.raises(PipelineError, match=r"last\.pt: not a .*use --fresh to start over"):
        train_mod.train(cfg(epochs=2), tiny, run, progress=False)
    train_mod.train(cfg(), tiny, run, fresh=True, progress=False)
    assert train_mod.load_checkpoint(last)["epoch"] == 1


def test_crops_train_and_a_changed_crop_is_not_resumed(tiny, tmp_path):
    run = tmp_path / "run"
    metrics = train_mod.train(cfg(crop_px=16), tiny, run, progress=False)
    assert len(metrics["epochs"]) == 1 and (run / "last.pt").exists()
    with pytest.raises(PipelineError, match=r"last\.pt: was trained with crop_px 16, config says None; use --fresh"):
        train_mod.train(cfg(epochs=2), tiny, run, progress=False)
    with pytest.raises(PipelineError, match=r"train\.crop_px = 48 but the samples are 32x32 px"):
        train_mod.train(cfg(crop_px=48), tiny, tmp_path / "other", progress=False)
    with pytest.raises(ValueError, match="crop_px: must be a multiple of 16"):
        cfg(crop_px=24).validate()
