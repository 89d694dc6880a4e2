"""model.segmenter: stage 1's DeepLab trained on simulated images. A tiny one trained for a few
seconds on the small drive beats a constant prediction on that drive's later images, its
TorchScript export runs through the torchscript backend, training is deterministic and
resumable, and the segmenter section's errors name the key."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from model.config import SegmenterConfig
from model.metrics import confusion_matrix
from model.segmenter_data import Arrays, build_arrays, drive_frames, load_frame, network_input
from pipeline.config import load_config
from pipeline.errors import ConfigError, PipelineError

REPO = Path(__file__).resolve().parents[1]
SIZE = (96, 128)


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread (as a pipeline worker runs): the numbers are the same on any machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_config(run: Path, **kw) -> SegmenterConfig:
    base = dict(input_size=SIZE, width=0.35, steps=30, batch_size=4, lr=0.02, threads=1, device="cpu",
                run_dir=run, out=run / "deeplab.ts", checkpoint_every=1000)
    return SegmenterConfig(**(base | kw))


@pytest.fixture(scope="module")
def split(small_drive):
    """The small drive's frames of each camera: the first 70 % in time to train on, every
    second one of the rest to score."""
    train, test = [], []
    for cam in ("stereo/centre", "mono_left", "mono_right", "mono_rear"):
        frames = drive_frames(small_drive, [cam], 1)
        k = int(0.7 * len(frames))
        train += frames[:k]
        test += frames[k::2]
    return train, test


@pytest.fixture(scope="module")
def tiny(split, tmp_path_factory):
    """A tiny segmenter trained for 30 steps of 4 images on the train frames (no augmentation nor
    class weights: a few seconds), exported."""
    from model.segmenter_train import export, train

    torch.set_num_threads(1)
    cfg = tiny_config(tmp_path_factory.mktemp("segmenter"), scale_range=(1.0, 1.0), color_jitter=0.0,
                      class_weighting="none")
    arrays = build_arrays(split[0], SIZE, progress=False)
    summary = train(cfg, arrays, fresh=True, progress=False)
    return cfg, arrays, summary, export(cfg)


def test_network_input_is_the_torchscript_backends_preprocessing(split):
    from pipeline.stages.segmenters import preprocess

    rgb, truth = load_frame(split[0][0])
    x, y = network_input(rgb, truth, SIZE)
    assert np.array_equal(x, preprocess(rgb, SIZE)) and x.shape == (3, *SIZE) and y.shape == SIZE
    assert set(np.unique(y)) <= set(np.unique(truth))          # nearest: no invented classes


def test_exported_model_segments_the_small_drive_through_the_backend(tiny, split):
    from pipeline.stages.segmenters import load_torchscript, segment_images_torchscript

    cfg, _, _, out = tiny
    assert out == cfg.out and out.is_file() and out.with_suffix(".json").is_file()
    assert isinstance(load_torchscript(str(out), "cpu", False), torch.jit.ScriptModule)
    images = [load_frame(f)[0] for f in split[1][::6]]
    labels = segment_images_torchscript(images, str(out), input_size=SIZE, batch_size=2)
    assert [lab.shape for lab in labels] == [im.shape[:2] for im in images]
    assert all(lab.dtype == np.uint8 and lab.max() < 19 for lab in labels)


def test_tiny_segmenter_beats_a_constant_prediction_on_held_out_images(tiny, split):
    from pipeline.stages.segmenters import segment_images_torchscript

    cfg, arrays, _, out = tiny
    majority = int(np.bincount(arrays.y.ravel(), minlength=256)[:19].argmax())
    images, truths = zip(*(load_frame(f) for f in split[1]))
    preds = segment_images_torchscript(list(images), str(out), input_size=SIZE)
    net = sum(confusion_matrix(t, p, 19) for t, p in zip(truths, preds))
    const = sum(confusion_matrix(t, np.full_like(t, majority), 19) for t in truths)

    def acc_miou(c):
        present = c.sum(1) > 0
        iou = np.diag(c) / np.maximum(1, c.sum(0) + c.sum(1) - np.diag(c))
        return np.trace(c) / c.sum(), iou[present].mean()

    (acc, miou), (acc0, miou0) = acc_miou(net), acc_miou(const)
    assert acc > acc0 + 0.15, (acc, acc0)         # measured: 0.76 vs 0.48
    assert miou > miou0 + 0.05, (miou, miou0)     # measured: 0.136 vs 0.028


def _weights(model_path: Path) -> dict:
    return torch.load(model_path, weights_only=True)["model"]


def test_training_is_deterministic_for_a_seed_and_resumes_exactly(split, tmp_path, monkeypatch):
    from model import segmenter_train

    arrays = build_arrays(split[0][:12], (48, 64), progress=False)
    runs = {}
    for name in ("a", "b"):
        cfg = tiny_config(tmp_path / name, input_size=(48, 64), steps=4, checkpoint_every=2)
        segmenter_train.train(cfg, arrays, fresh=True, progress=False)
        runs[name] = _weights(cfg.run_dir / "last.pt")
    assert all(torch.equal(runs["a"][k], runs["b"][k]) for k in runs["a"])

    real = segmenter_train.batch_at                 # stop a third run after step 3 (checkpoint at 2)
    def stop_at_3(a, step, cfg):
        if step == 3:
            raise KeyboardInterrupt
        return real(a, step, cfg)
    cfg = tiny_config(tmp_path / "c", input_size=(48, 64), steps=4, checkpoint_every=2)
    monkeypatch.setattr(segmenter_train, "batch_at", stop_at_3)
    with pytest.raises(KeyboardInterrupt):
        segmenter_train.train(cfg, arrays, fresh=True, progress=False)
    monkeypatch.setattr(segmenter_train, "batch_at", real)
    assert torch.load(cfg.run_dir / "last.pt", weights_only=True)["step"] == 2
    segmenter_train.train(cfg, arrays, progress=False)          # resumes at step 2
    resumed = _weights(cfg.run_dir / "last.pt")
    assert all(torch.equal(runs["a"][k], resumed[k]) for k in resumed)

    other = tiny_config(tmp_path / "c", input_size=(48, 64), steps=4, checkpoint_every=2, lr=0.03)
    with pytest.raises(PipelineError, match="trained with lr 0.02, config says 0.03; use --fresh"):
        segmenter_train.train(other, arrays, progress=False)


def test_class_weights_favour_rare_classes_within_the_cap():
    from model.segmenter_train import class_weights

    pixels = np.zeros(19, np.int64)
    pixels[[0, 5, 10]] = [900_000, 100, 99_900]
    w = class_weights(pixels, SegmenterConfig())
    assert w[5] == SegmenterConfig().max_class_weight and 0 < w[0] < w[10] < w[5] and w[1] == 0
    assert np.all(class_weights(pixels, SegmenterConfig(class_weighting="none")) == 1)


def test_augmentation_keeps_shapes_and_pads_with_ignore():
    from model.segmenter_train import augment
    from pipeline.seeding import rng_for

    cfg = SegmenterConfig(scale_range=(0.5, 0.5), flips=False, color_jitter=0.0)
    x, y = torch.randn(3, 32, 40), torch.zeros(32, 40, dtype=torch.int64)
    xa, ya = augment(x, y, rng_for(0, "t"), cfg)
    assert xa.shape == x.shape and ya.shape == y.shape
    assert (ya == 255).sum() == 32 * 40 - 16 * 20 and (xa[:, ya == 255] == 0).all()


def write_config(tmp_path: Path, segmenter: str, extra: str = "") -> Path:
    (tmp_path / "data" / "raw" / "sim-default").mkdir(parents=True, exist_ok=True)
    (tmp_path / "stages.yaml").write_text((REPO / "stages.yaml").read_text())
    p = tmp_path / "deeplab.yaml"
    p.write_text((REPO / "stages.deeplab.yaml").read_text().split("\nsegmenter:")[0]
                 + "\nsegmenter:\n" + segmenter + extra)
    return p


def test_deeplab_config_extends_stages_yaml_with_a_segmenter_section():
    cfg = load_config(REPO / "stages.deeplab.yaml", check_paths=False)
    seg, stage = cfg.segmenter, cfg.stage_params("segment")
    assert stage.backend == "torchscript" and stage.checkpoint == seg.out and stage.input_size == seg.input_size
    assert cfg.dataset.name == "sim-default-deeplab" and cfg.stage_params("fuse") == load_config(
        REPO / "stages.yaml", check_paths=False).stage_params("fuse")
    assert not set(seg.train_seeds + seg.heldout_seeds) & set(range(0, 17))   # default drive and town
    assert cfg.raw["segmenter"]["input_size"] == [240, 320]


@pytest.mark.parametrize("body, key, fragment", [
    ("  steps: 0\n", "segmenter.steps", "must be >= 1"),
    ("  stepz: 10\n", "segmenter.stepz", "unknown key (did you mean 'steps'?)"),
    ("  heldout_seeds: [901, 960]\n", "segmenter.heldout_seeds", "[901] also in train_seeds"),
    ("  cameras: [stereo/centre, mono_front]\n", "segmenter.cameras[1]", "unknown camera 'mono_front'"),
    ("  input_size: [240, 300]\n", "stages.segment.input_size", "trained at segmenter.input_size [240, 300]"),
    ("  width: wide\n", "segmenter.width", "expected a number, got 'wide'"),
])
def test_segmenter_errors_name_file_line_and_key(tmp_path, body, key, fragment):
    p = write_config(tmp_path, body)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert re.match(rf"{re.escape(str(p))}:\d+: {re.escape(key)}: ", msg) and fragment in msg, msg


def test_segmenter_seeds_may_not_be_the_datasets(tmp_path):
    p = write_config(tmp_path, "  train_seeds: [3, 901]\n")
    p.write_text(p.read_text().replace("  name: sim-default-deeplab", "  name: t\n  simulate: {root: d, seeds: [3]}"))
    with pytest.raises(ConfigError, match=r"segmenter.train_seeds: seeds \[3\] are also the dataset's"):
        load_config(p)


def test_command_line_overrides_are_checked(tmp_path):
    from model.segmenter import load_segmenter_config

    cfg, segment = load_segmenter_config(REPO / "stages.deeplab.yaml", ["--steps", "7", "--drives-root", "x/y"])
    assert cfg.steps == 7 and cfg.drives_root == Path.cwd() / "x/y" and segment.backend == "torchscript"
    with pytest.raises(ConfigError, match=r"command line: segmenter.steps: must be >= 1"):
        load_segmenter_config(REPO / "stages.deeplab.yaml", ["--steps", "0"])
    with pytest.raises(ConfigError, match=r"unknown training option --stepz"):
        load_segmenter_config(REPO / "stages.deeplab.yaml", ["--stepz", "1"])


def test_cached_arrays_are_rebuilt_when_their_inputs_change(split, tmp_path):
    from model.segmenter_data import cached_arrays

    cfg = tiny_config(tmp_path, input_size=(32, 48))
    a = cached_arrays(cfg, split[0][:3])
    b = cached_arrays(cfg, split[0][:3])
    assert a.key == b.key and np.array_equal(a.x, b.x) and (tmp_path / "cache" / "train.npz").is_file()
    c = cached_arrays(cfg, split[0][:4])
    assert c.key != a.key and len(c.y) == 4
    assert isinstance(c, Arrays)
