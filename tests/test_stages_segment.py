"""Segment backends on a tiny hand-built sequence: a TorchScript segmenter the test builds and
exports itself, label maps from another tool (precomputed), the oracle's determinism, its
erasure noise and the checks on its settings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.errors import FormatError
from pipeline.robotcar import CameraModel, load_image, save_bayer_image, save_camera_model, write_timestamps
from pipeline.stage_api import Item, PlanContext, RunContext
from pipeline.stages import oracle, segment, segmenters
from pipeline.stages._io import read_label_png, write_label_png

W, H = 64, 64          # 1/16 of the mono cameras' native 1024 x 1024
G = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], float)


@pytest.fixture()
def tiny_seq(tmp_path: Path) -> Path:
    """A sequence with 3 mono_left images and 4 LiDAR timestamps (files not needed to plan)."""
    seq = tmp_path / "tiny"
    (seq / "mono_left").mkdir(parents=True)
    (seq / "velodyne_left").mkdir()
    model = CameraModel("mono_left", 25.0, 25.0, 32.0, 32.0, G, W, H)
    save_camera_model(tmp_path / "models", model)
    rng = np.random.default_rng(0)
    cams = np.array([1_000_000, 1_090_000, 1_180_000], np.int64)
    for t in cams:
        save_bayer_image(seq / "mono_left" / f"{t}.png", rng.integers(0, 255, (H * 16, W * 16, 3), np.uint8)[::16, ::16], "rggb")
    write_timestamps(seq / "mono_left.timestamps", cams)
    write_timestamps(seq / "velodyne_left.timestamps", np.array([1_010_000, 1_020_000, 1_170_000, 1_175_000], np.int64))
    return seq


class TinySegmenter(torch.nn.Module):
    """A randomly initialised conv net with 19 output channels at half resolution."""

    def __init__(self):
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, stride=2, padding=1), torch.nn.ReLU(),
                                        torch.nn.Conv2d(8, 19, 1))

    def forward(self, x):
        return {"out": self.body(x)}


def _ctx(seq: Path, out: Path) -> RunContext:
    return RunContext(output_path=out, seed=0, upstream_output=lambda s, k: Path("/nonexistent"),
                      calibration={seq.name: seq.parent})


def _plan(seq: Path, params) -> list[Item]:
    ctx = PlanContext(sequences=[seq], calibration={seq.name: seq.parent}, poses="ins", seed=0, upstream={})
    return segment.plan(ctx, params)


def test_plan_takes_the_image_nearest_each_lidar_scan_once(tiny_seq):
    items = _plan(tiny_seq, segment.Params(backend="precomputed", cameras=("mono_left", "stereo/centre"),
                                           lidars=("velodyne_left",), precomputed_dir=Path("/x")))
    # scans at 1.01 and 1.02 s -> image 1.00; 1.17 and 1.175 -> 1.18; 1.09 never needed
    assert [it.key for it in items] == ["tiny/mono_left/1000000", "tiny/mono_left/1180000"]
    assert items[0].inputs == ("/x/mono_left/1000000.png",)


def test_torchscript_backend_matches_the_model_run_by_hand(tiny_seq, tmp_path):
    torch.manual_seed(0)
    net = TinySegmenter().eval()
    ckpt = tmp_path / "tiny_seg.pt"
    torch.jit.script(net).save(str(ckpt))
    params = segment.Params(backend="torchscript", cameras=("mono_left",), lidars=("velodyne_left",),
                            checkpoint=ckpt, input_size=(32, 40), batch_size=2)
    items = _plan(tiny_seq, params)
    out = tmp_path / "o.png"
    res = segment.run(items[0], params, _ctx(tiny_seq, out))
    got = read_label_png(out)
    assert got.shape == (H, W) and (res["height"], res["width"]) == (H, W)
    # the same by hand: ImageNet normalisation, resize to input_size, logits resized back, argmax
    rgb = load_image(tiny_seq / "mono_left" / "1000000.png", "rggb")
    x = torch.from_numpy(segmenters.preprocess(rgb, (32, 40)))[None]
    with torch.no_grad():
        logits = torch.nn.functional.interpolate(net(x)["out"], size=(H, W), mode="bilinear", align_corners=False)
    want = logits.argmax(1)[0].numpy().astype(np.uint8)
    assert np.array_equal(got, want)
    assert len(np.unique(got)) > 1
    # batching: a list of images gives the same maps as one at a time
    imgs = [rgb, load_image(tiny_seq / "mono_left" / "1180000.png", "rggb"), rgb]
    batched = segmenters.segment_images(imgs, "torchscript", str(ckpt), input_size=(32, 40), batch_size=2)
    assert np.array_equal(batched[0], want) and np.array_equal(batched[2], want)
    single = segmenters.segment_images(imgs[1:2], "torchscript", str(ckpt), input_size=(32, 40), batch_size=1)
    assert np.array_equal(batched[1], single[0])


def test_torchscript_missing_checkpoint_names_the_file(tiny_seq, tmp_path):
    params = segment.Params(backend="torchscript", cameras=("mono_left",), lidars=("velodyne_left",),
                            checkpoint=tmp_path / "nope.pt")
    item = _plan(tiny_seq, params)[0]
    with pytest.raises(FormatError, match="nope.pt"):
        segment.run(item, params, _ctx(tiny_seq, tmp_path / "o.png"))


def test_precomputed_backend_copies_maps_and_names_a_missing_one(tiny_seq, tmp_path):
    pre = tmp_path / "pre"
    (pre / "mono_left").mkdir(parents=True)
    lab = np.random.default_rng(1).integers(0, 19, (H, W)).astype(np.uint8)
    write_label_png(pre / "mono_left" / "1000000.png", lab)
    params = segment.Params(backend="precomputed", cameras=("mono_left",), lidars=("velodyne_left",),
                            precomputed_dir=pre)
    items = _plan(tiny_seq, params)
    out = tmp_path / "o.png"
    segment.run(items[0], params, _ctx(tiny_seq, out))
    assert np.array_equal(read_label_png(out), lab)
    with pytest.raises(FormatError, match="1180000.png"):
        segment.run(items[1], params, _ctx(tiny_seq, tmp_path / "o2.png"))


def test_oracle_is_deterministic_per_item_and_differs_across_items(tiny_seq, tmp_path):
    truth_dir = tiny_seq / "sim" / "mono_left"
    truth_dir.mkdir(parents=True)
    yy, xx = np.mgrid[:H, :W]
    truth = np.where(xx < 20, 2, np.where(yy > 30, 0, 8)).astype(np.uint8)
    truth[5:40, 30:32] = 5
    for t in (1000000, 1180000):
        write_label_png(truth_dir / f"{t}.png", truth)
    params = segment.Params(backend="oracle", cameras=("mono_left",), lidars=("velodyne_left",),
                            oracle_edge_noise=0.5, oracle_bloat_px=1, oracle_swap_prob=0.0)
    items = _plan(tiny_seq, params)
    outs = []
    for i, it in enumerate([items[0], items[0], items[1]]):
        p = tmp_path / f"o{i}.png"
        segment.run(it, params, _ctx(tiny_seq, p))
        outs.append(p.read_bytes())
    assert outs[0] == outs[1] and outs[0] != outs[2]
    got = read_label_png(tmp_path / "o0.png")
    assert 0 < (got != truth).mean() < 0.3
    clean = segment.Params(backend="oracle", cameras=("mono_left",), lidars=("velodyne_left",),
                           oracle_edge_noise=0.0, oracle_bloat_px=0, oracle_swap_prob=0.0)
    segment.run(items[0], clean, _ctx(tiny_seq, tmp_path / "c.png"))
    assert np.array_equal(read_label_png(tmp_path / "c.png"), truth)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_argmax_channels_equals_torch_argmax_with_ties(seed):
    """The running-maximum argmax of the network backends picks what torch.argmax picks, the
    first channel on ties included (logits drawn from a few values, so ties are common)."""
    from pipeline.stages.segmenters import argmax_channels

    rng = np.random.default_rng(seed)
    c = int(rng.integers(2, 20))
    logits = torch.from_numpy(rng.integers(-3, 3, (c, 37, 53)).astype(np.float32))
    want = torch.argmax(logits, dim=0).to(torch.uint8)
    assert torch.equal(argmax_channels(logits), want)
    smooth = torch.from_numpy(rng.normal(size=(c, 20, 30)).astype(np.float32))
    assert torch.equal(argmax_channels(smooth), torch.argmax(smooth, dim=0).to(torch.uint8))


def test_oracle_erasure_reaches_the_stage_and_is_off_by_default(tiny_seq, tmp_path):
    """oracle_erase_prob 1 takes the pole off the written label (into the building behind it);
    the default (0) writes the same bytes as the oracle before erasure existed."""
    truth_dir = tiny_seq / "sim" / "mono_left"
    truth_dir.mkdir(parents=True)
    truth = np.full((H, W), 2, np.uint8)                     # building
    truth[40:] = 0                                           # road
    truth[5:30, 30:32] = 5                                   # a pole
    write_label_png(truth_dir / "1000000.png", truth)
    base = dict(backend="oracle", cameras=("mono_left",), lidars=("velodyne_left",),
                oracle_edge_noise=0.0, oracle_bloat_px=0, oracle_swap_prob=0.0)
    erase = segment.Params(**base, oracle_erase_prob=1.0, oracle_erase_area_px=0)
    item = _plan(tiny_seq, erase)[0]
    segment.run(item, erase, _ctx(tiny_seq, tmp_path / "e.png"))
    got = read_label_png(tmp_path / "e.png")
    assert (got[5:30, 30:32] == 2).all() and np.array_equal(got[truth != 5], truth[truth != 5])
    assert segment.Params().oracle_erase_prob == 0.0
    noisy = dict(base, oracle_edge_noise=0.4, oracle_bloat_px=1, oracle_swap_prob=0.3)
    rng = np.random.default_rng(3)
    want = oracle.edge_noise(oracle.bloat_thin(oracle.swap_objects(truth, 0.3, rng), 1), 0.4, rng)
    got = segment.oracle_label(truth_dir / "1000000.png", segment.Params(**noisy), np.random.default_rng(3))
    assert np.array_equal(got, want)


@pytest.mark.parametrize("key,value,what", [
    ("oracle_erase_prob", 1.5, r"oracle_erase_prob: must be a fraction in \[0, 1\], got 1.5"),
    ("oracle_erase_prob", -0.1, r"oracle_erase_prob: must be a fraction"),
    ("oracle_erase_area_px", -3, r"oracle_erase_area_px: must be >= 0 pixels, got -3"),
    ("oracle_bloat_px", -1, r"oracle_bloat_px: must be >= 0"),
])
def test_impossible_oracle_settings_are_refused_by_name(key, value, what):
    with pytest.raises(ValueError, match=what):
        segment.validate(segment.Params(**{key: value}))
    segment.validate(segment.Params(oracle_erase_prob=0.5, oracle_erase_area_px=2000))
