"""Stage 1's DeepLab beside the oracle backend it replaces: images per second, 1 torch thread
(as a pipeline worker runs it), medians.

Rows (baseline of each: the oracle backend, ``segment.oracle_label`` on a full-size stereo
truth image, 1280 x 960, PNG read included):
- the scripted network alone at stages.deeplab.yaml's ``segmenter.input_size``, batch 1 and 4
  (inputs already preprocessed);
- stage 1's whole torchscript path on full-size stereo images (``segment_images_torchscript``:
  resize + normalise, the network, logits resized back to 1280 x 960, argmax), batch 1 and 4.

The network is the exported ``segmenter.out`` (data/models/deeplab_sim.ts) when it exists, else
a randomly initialised one of the configured width (the case names say which: the speed is the
same, the labels are not). The truth image comes from RSS_BENCH_DRIVE (default
data/raw/sim-default), else a 0.6 s default-preset drive simulated into a temporary folder.

Run: ``.venv/bin/python tests/bench/run.py segmenter``.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO))

from common import Row, median_time  # noqa: E402

DRIVE = Path(os.environ.get("RSS_BENCH_DRIVE", REPO / "data" / "raw" / "sim-default"))
CAMERA = "stereo/centre"


def _drive(tmp: Path) -> Path:
    if (DRIVE / "sim" / CAMERA).is_dir():
        return DRIVE
    from pipeline.sim.drive import simulate
    return simulate(tmp / "sim-bench", preset="default", seconds=0.6, seed=0, progress=False)


def _model(tmp: Path, cfg) -> tuple[str, str]:
    """(TorchScript file, what it is)."""
    if Path(cfg.out).is_file():
        return str(cfg.out), "exported"
    from model.deeplab import DeepLabV3Plus
    torch.manual_seed(0)
    path = tmp / "random.ts"
    torch.jit.save(torch.jit.script(DeepLabV3Plus(width=cfg.width).eval()), str(path))
    return str(path), "random init"


def _oracle_rate(drive: Path) -> float:
    from pipeline.seeding import rng_for
    from pipeline.stages import segment

    truth = sorted((drive / "sim" / CAMERA).glob("*.png"))[len(list((drive / "sim" / CAMERA).glob("*.png"))) // 2]
    params = segment.Params()
    return 1.0 / median_time(lambda: segment.oracle_label(truth, params, rng_for(0, "bench")), repeat=9)


def run() -> list[Row]:
    from model.segmenter import load_segmenter_config
    from model.segmenter_data import drive_frames, load_frame
    from pipeline.stages.segmenters import load_torchscript, preprocess, segment_images_torchscript

    cfg, _ = load_segmenter_config(REPO / "stages.deeplab.yaml")
    h, w = cfg.input_size
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows: list[Row] = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            drive = _drive(Path(tmp))
            oracle = _oracle_rate(drive)
            path, what = _model(Path(tmp), cfg)
            net = load_torchscript(path, "cpu", False)
            rgb = load_frame(drive_frames(drive, [CAMERA], 1)[0])[0]
            x = torch.from_numpy(preprocess(rgb, (h, w)))
            oracle_case = f"oracle_label {rgb.shape[1]}x{rgb.shape[0]} truth"
            rows.append(Row("segmenter", oracle_case, oracle, "img/s"))
            for b in (1, 4):
                xb = x[None].repeat(b, 1, 1, 1)
                with torch.inference_mode():
                    t = median_time(lambda: net(xb), repeat=7, warmup=2)
                rows.append(Row("segmenter", f"deeplab w{cfg.width:g} net {h}x{w} batch {b} ({what})", b / t,
                                "img/s", oracle_case, oracle))
            for b in (1, 4):
                t = median_time(lambda: segment_images_torchscript([rgb] * b, path, input_size=(h, w), batch_size=b),
                                repeat=5, warmup=1)
                rows.append(Row("segmenter", f"stage-1 torchscript path {rgb.shape[1]}x{rgb.shape[0]} batch {b} "
                                f"({what})", b / t, "img/s", oracle_case, oracle))
    finally:
        torch.set_num_threads(threads)
    return rows


if __name__ == "__main__":
    for r in run():
        print(r)
