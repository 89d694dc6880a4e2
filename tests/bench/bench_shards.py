"""Shard write/read throughput (MB/s of uncompressed radar + label bytes) for gzip and lzf,
beside np.save / np.load of the same arrays, and the compression ratio each filter reaches.

Samples are the default size (3 x 320 x 320 radar + 320 x 320 label) with radar-like content:
zero outside the sensing circle and in ~35% of cells overall, speckle (exponential power)
in 0..136 elsewhere; labels mostly Empty with blocky objects and 255 outside the circle.
Reads come from the page cache (the files were just written), so they measure decompression
and HDF5 overhead, not the disk. ``python tests/bench/run.py shards``.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np

from common import Row, median_time
from pipeline.shards import ShardReader, open_dataset, read_shard, write_dataset

N_SAMPLES = 64
WIDTH = 320
SAMPLES_PER_SHARD = 16
MB = 1e6


def radar_like(rng: np.random.Generator, n: int, w: int = WIDTH) -> tuple[np.ndarray, np.ndarray]:
    """(radar (n,3,w,w) uint8, label (n,w,w) uint8) with the statistics of real Cartesian scans."""
    yy, xx = np.mgrid[:w, :w] - (w - 1) / 2
    outside = np.hypot(yy, xx) > w / 2                     # ~21.5% of the square
    power = np.minimum(rng.exponential(18.0, (n, 3, w, w)), 136).astype(np.uint8)
    zero = rng.random((n, 3, w, w)) < 0.17                 # + dropouts: ~35% zeros in all
    power[zero | outside] = 0
    block = 8                                              # objects: 8 px blocks of a class
    coarse = rng.choice(7, size=(n, w // block, w // block), p=[0.8, 0.08, 0.02, 0.01, 0.05, 0.01, 0.03])
    label = np.kron(coarse, np.ones((block, block), dtype=np.int64)).astype(np.uint8)
    label[:, outside] = 255
    return power, label


def _write_samples(folder: Path, radar: np.ndarray, label: np.ndarray, rng) -> list[Path]:
    paths = []
    for i in range(len(radar)):
        p = folder / f"{i:03d}.npz"
        np.savez(p, radar=radar[i], label=label[i], timestamp=np.int64(i), pose=np.eye(4),
                 sequence=np.array("bench"), split=np.array("train"), resolution_m=np.float64(0.5))
        paths.append(p)
    return paths


def run() -> list[Row]:
    rng = np.random.default_rng(0)
    radar, label = radar_like(rng, N_SAMPLES)
    raw_mb = (radar.nbytes + label.nbytes) / MB
    rows: list[Row] = []
    tmp = Path(tempfile.mkdtemp(prefix="bench-shards-"))
    try:
        samples = _write_samples(tmp, radar, label, rng)
        npy = tmp / "npy"
        npy.mkdir()

        def np_save():
            np.save(npy / "radar.npy", radar)
            np.save(npy / "label.npy", label)

        def np_load():
            return np.load(npy / "radar.npy"), np.load(npy / "label.npy")

        t_save = median_time(np_save, repeat=5)
        t_load = median_time(np_load, repeat=5)
        for comp, level in (("gzip", 4), ("gzip", 1), ("lzf", 0)):
            case = f"{comp}-{level}" if comp == "gzip" else comp
            out = tmp / f"ds-{case}"

            def write():
                write_dataset(samples, out, name="bench", fingerprint="bench", config={}, compression=comp,
                              compression_level=level, samples_per_shard=SAMPLES_PER_SHARD, progress=False)

            t_write = median_time(write, repeat=3)
            m = open_dataset(out)
            paths = [e.path for e in m.shards("train")]

            def read_all():
                for p in paths:
                    read_shard(p)

            def read_lazy():
                for p in paths:
                    with ShardReader(p) as r:
                        for i in range(len(r)):
                            r[i]

            t_read = median_time(read_all, repeat=5)
            t_lazy = median_time(read_lazy, repeat=3)
            ratio = raw_mb * MB / m.total_bytes
            rows += [
                Row("shards", f"write_dataset {case} (npz in, hash, manifest)", raw_mb / t_write, "MB/s",
                    "np.save", raw_mb / t_save),
                Row("shards", f"read_shard {case}", raw_mb / t_read, "MB/s", "np.load", raw_mb / t_load),
                Row("shards", f"ShardReader per sample {case}", raw_mb / t_lazy, "MB/s", "np.load", raw_mb / t_load),
                Row("shards", f"compression ratio {case}", ratio, "x raw/file"),
            ]
        # Does the shuffle filter help uint8? (Its element size is 1 byte: it cannot reorder anything.)
        for shuffle in (False, True):
            p = tmp / f"shuffle-{shuffle}.h5"
            with h5py.File(p, "w") as f:
                f.create_dataset("radar", data=radar, chunks=(1, 3, WIDTH, WIDTH), compression="gzip",
                                 compression_opts=4, shuffle=shuffle)
                f.create_dataset("label", data=label, chunks=(1, WIDTH, WIDTH), compression="gzip",
                                 compression_opts=4, shuffle=shuffle)
            rows.append(Row("shards", f"h5py gzip-4 {'+shuffle' if shuffle else 'no shuffle'} ratio",
                            raw_mb * MB / p.stat().st_size, "x raw/file"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows
