"""RSS-Net training speed beside the shard loader's, at the default input size and width
(stages.yaml ``stack.width_px``, ``train.width`` / ``train.batch_size``).

Rows:
- the training step in the trainer's CPU layout (channels-last) beside the default contiguous one;
- training updates per second on ``train.crop_px`` crops beside whole samples (the crops' gain);
- loader samples/s with 0, 1, 2 DataLoader workers; baseline = the model's training samples/s
  (forward + backward + AdamW step) - the ratio must stay well above 1: the loader is never
  the bottleneck;
- loader decode MB/s (h5py + gzip, one-sample chunks, as the pipeline writes them) beside
  reading the same bytes from an uncompressed copy with np.fromfile.

Run: ``.venv/bin/python tests/bench/run.py model``.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import yaml

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(HERE.parent))

from common import Row, median_time  # noqa: E402
from test_model_support import make_dataset  # noqa: E402

from model.data import ShardDataset, make_loader  # noqa: E402
from pipeline.config import load_config  # noqa: E402
from model.losses import weighted_cross_entropy  # noqa: E402
from model.rssnet import RSSNet  # noqa: E402

SAMPLES = 48          # 3 shards of 16: enough for 2 workers


def defaults() -> tuple[int, object]:
    raw = yaml.safe_load((HERE.parents[1] / "stages.yaml").read_text())
    size = int(((raw.get("stages") or {}).get("stack") or {}).get("width_px", 320))
    return size, load_config(HERE.parents[1] / "stages.yaml", check_paths=False).train


def loader_rate(ds: ShardDataset, workers: int, batch_size: int, repeat: int = 3) -> float:
    rates = []
    for epoch in range(repeat):
        ds.set_epoch(epoch)
        t0 = time.perf_counter()
        n = sum(len(x) for x, _ in make_loader(ds, batch_size, workers))
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def train_rates(variants: dict[str, tuple[int, torch.memory_format]], width: float, batch_size: int,
                steps: int = 7) -> dict[str, float]:
    """Training steps/s (forward + backward + AdamW) of each variant ``name -> (input side px,
    memory format)``; steps alternated between the variants so all see the same machine load."""
    loss_fn = weighted_cross_entropy(np.ones(7))
    runs = {}
    for name, (side, fmt) in variants.items():
        torch.manual_seed(0)
        model = RSSNet(width=width).to(memory_format=fmt)
        x = torch.rand(batch_size, 3, side, side).to(memory_format=fmt)
        runs[name] = (model, torch.optim.AdamW(model.parameters(), lr=1e-3), x,
                      torch.randint(0, 7, (batch_size, side, side)))
    times: dict[str, list[float]] = {name: [] for name in runs}
    for i in range(steps + 1):                      # the first step of each is a warm-up
        for name, (model, opt, x, y) in runs.items():
            t0 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss_fn(model(x), y).backward()
            opt.step()
            if i:
                times[name].append(time.perf_counter() - t0)
    return {name: 1.0 / statistics.median(ts) for name, ts in times.items()}


def run() -> list[Row]:
    size, cfg = defaults()
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(tmp), {"train": SAMPLES}, size=size, per_shard=16, blobby=True, name="bench")
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        crop = cfg.crop_px or size
        steps = train_rates({"channels-last": (size, torch.channels_last), "contiguous": (size, torch.contiguous_format),
                             "crop": (crop, torch.channels_last)}, cfg.width, cfg.batch_size)
        rates = {name: rate * cfg.batch_size for name, rate in steps.items()}      # samples/s
        model_rate = rates["channels-last"]
        rows.append(Row("model", f"train step w={cfg.width} b={cfg.batch_size} t={cfg.threads}, channels-last (the trainer's CPU layout)",
                        model_rate, "samples/s", "contiguous", rates["contiguous"], "ratio > 1"))
        rows.append(Row("model", f"train updates on {crop}px crops (train.crop_px), channels-last", steps["crop"],
                        "steps/s", f"whole {size}px samples", steps["channels-last"], "ratio > 1: more updates per CPU-s"))
        target = "ratio >> 1 (never the bottleneck)"
        for workers in (0, 1, 2):
            ds = ShardDataset(root, "train", seed=0)
            rows.append(Row("model", f"loader {workers} workers, {size}px", loader_rate(ds, workers, cfg.batch_size),
                            "samples/s", f"train step w={cfg.width} b={cfg.batch_size} t={cfg.threads}", model_rate, target))

        # Decode: the bytes a sample carries (radar + label), through h5py/gzip vs np.fromfile.
        sample_bytes = 4 * size * size
        raw = Path(tmp) / "uncompressed.bin"
        ds = ShardDataset(root, "train", shuffle=False, flips=False)
        with open(raw, "wb") as f:
            for shard in ds.shards:
                for radar, label in ds.iter_shard(shard):
                    f.write(radar.tobytes())
                    f.write(label.tobytes())

        def decode():
            for shard in ds.shards:
                for _ in ds.iter_shard(shard):
                    pass

        t_decode = median_time(decode, repeat=5)
        t_raw = median_time(lambda: np.fromfile(raw, dtype=np.uint8), repeat=5)
        mb = SAMPLES * sample_bytes / 1e6
        rows.append(Row("model", f"shard decode gzip-4 ({SAMPLES} x {size}px)", mb / t_decode, "MB/s",
                        "np.fromfile uncompressed", mb / t_raw, ""))
    return rows


if __name__ == "__main__":
    for r in run():
        print(r)
