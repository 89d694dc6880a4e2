"""Stage 1, segment: one camera image that some LiDAR scan needs -> Cityscapes trainId map.

Items: per sequence and camera (``params.cameras``), the image nearest in time to each scan of
``params.lidars`` that accumulation uses (every ``accumulate.lidar_stride``-th), deduplicated. Output: uint8 PNG, the size of the undistorted image.
Backends: torchscript | onnx (a Cityscapes network, ``checkpoint``), precomputed (label PNGs
at ``<precomputed_dir>/<camera dir>/<ts>.png``), oracle (synthetic drives: the simulator's
``<seq>/sim/<camera dir>/<ts>.png`` with seeded noise, see ``oracle.py``).

Oracle noise (``oracle_*``): ``swap_prob`` (a whole object takes a confusable class),
``erase_prob`` / ``erase_area_px`` (an object of a small or thin class is lost into its
surroundings: chance erase_prob up to erase_area_px pixels, falling as 1 / area above; area 0:
any size alike; 0 = off, the default, and then the other noise draws exactly what it drew
before erasure existed), ``bloat_px`` (thin classes grow into their surroundings),
``edge_noise`` (that fraction of boundary pixels takes a neighbour's label).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.errors import ConfigError, FormatError
from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext

from . import _seq, oracle
from ._io import peak_rss_mb, read_label_png, write_label_png

NAME = "segment"
OUTPUT_EXT = ".png"
UPSTREAM: tuple[str, ...] = ()
# plan([one sequence]) is that sequence's items of plan(all), in order (engine/plan.py's Planner)
PLAN_PER_SEQUENCE = True
BACKENDS = ("torchscript", "onnx", "precomputed", "oracle")


@dataclass(frozen=True)
class Params:
    backend: Literal["torchscript", "onnx", "precomputed", "oracle"] = "oracle"
    cameras: tuple[str, ...] = ("stereo/centre", "mono_left", "mono_right", "mono_rear")
    lidars: tuple[str, ...] = ("velodyne_left", "velodyne_right")
    checkpoint: Path | None = None
    precomputed_dir: Path | None = None
    device: str = "cpu"
    batch_size: int = 4
    input_size: tuple[int, int] | None = None
    half: bool = False
    oracle_bloat_px: int = 2
    oracle_edge_noise: float = 0.3
    oracle_swap_prob: float = 0.02
    oracle_erase_prob: float = 0.0
    oracle_erase_area_px: int = 0


LIDARS = ("velodyne_left", "velodyne_right")


def validate(params: Params) -> None:
    """Impossible values, caught when stages.yaml is loaded (the config loader names the file
    and line of the key each message starts with)."""
    from pipeline.robotcar import CAMERAS

    for name, known in (("cameras", tuple(CAMERAS)), ("lidars", LIDARS)):
        values = tuple(getattr(params, name))
        for i, v in enumerate(values):
            if v not in known:
                raise ValueError(f"{name}: unknown {name[:-1]} {v!r} (entry {i}; one of {', '.join(known)})")
            if v in values[:i]:
                raise ValueError(f"{name}: {v!r} is listed twice")
    for name in ("oracle_edge_noise", "oracle_swap_prob", "oracle_erase_prob"):
        v = float(getattr(params, name))
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{name}: must be a fraction in [0, 1], got {v:g}")
    for name in ("oracle_bloat_px", "oracle_erase_area_px"):
        if int(getattr(params, name)) < 0:
            raise ValueError(f"{name}: must be >= 0 pixels, got {getattr(params, name)}")
    if int(params.batch_size) < 1:
        raise ValueError(f"batch_size: must be at least 1, got {params.batch_size}")
    if params.input_size is not None and min(params.input_size) < 1:
        raise ValueError(f"input_size: must be [height, width] >= 1, got {list(params.input_size)}")


def item_key(seq_name: str, camera: str, ts: int) -> str:
    return f"{seq_name}/{camera}/{int(ts)}"


def needed_images(seq, camera: str, lidars, lidar_stride: int) -> np.ndarray:
    """Sorted unique timestamps of the ``camera`` images nearest to every used scan of ``lidars``
    (every ``lidar_stride``-th scan: accumulate.lidar_stride)."""
    cam_ts = seq.timestamps(camera)
    if len(cam_ts) == 0:
        return np.zeros(0, np.int64)
    want = [_seq.nearest_times(cam_ts, _seq.used_lidar_timestamps(seq, l, lidar_stride)) for l in lidars]
    return np.unique(np.concatenate(want)) if want else np.zeros(0, np.int64)


def _source_path(seq_root: Path, camera: str, ts: int, params: Params) -> Path:
    if params.backend == "oracle":
        return seq_root / "sim" / camera / f"{ts}.png"
    if params.backend == "precomputed":
        if not params.precomputed_dir:
            raise ConfigError("stages.segment.precomputed_dir: the precomputed backend needs a directory")
        return Path(params.precomputed_dir) / camera / f"{ts}.png"
    return seq_root / camera / f"{ts}.png"


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    if params.backend not in BACKENDS:
        raise ConfigError(f"stages.segment.backend: {params.backend!r} is not one of {BACKENDS}")
    items: list[Item] = []
    stride = _seq.lidar_stride(ctx)
    for root in _seq.sequences_of(ctx):
        cal = _seq.calibration_dir(ctx.calibration, root)
        seq = _seq.open_sequence(str(root), cal)
        first = len(items)
        lidars = [l for l in params.lidars if l in seq.sensors]
        for camera in params.cameras:
            if camera not in seq.sensors:
                continue
            for ts in needed_images(seq, camera, lidars, stride):
                src = _source_path(root, camera, int(ts), params)
                items.append(Item(
                    key=item_key(root.name, camera, int(ts)),
                    inputs=(str(src),),
                    meta={"sequence": str(root), "calibration": cal, "camera": camera,
                          "timestamp": int(ts)}))
        # in time order across the cameras, so the LiDAR scans that need all four cameras'
        # images can start (fuse) while later images are still being segmented
        items[first:] = sorted(items[first:], key=lambda it: (it.meta["timestamp"], it.meta["camera"]))
    return items


def _undistorted_label(label: np.ndarray, meta) -> np.ndarray:
    """Truth label images follow the raw image: undistort them (nearest) when the model has a LUT."""
    h, w = label.shape
    model = _seq.camera_model(meta["sequence"], meta["calibration"], meta["camera"], w, h)
    return model.undistort(label, interpolation="nearest") if model.lut is not None else label


def load_rgb(path: Path, meta) -> np.ndarray:
    """The camera image, demosaiced and undistorted (what the network sees)."""
    from pipeline.robotcar import CAMERAS, load_image

    rgb = load_image(path, CAMERAS[meta["camera"]][1])
    h, w = rgb.shape[:2]
    model = _seq.camera_model(meta["sequence"], meta["calibration"], meta["camera"], w, h)
    return model.undistort(rgb)


def read_truth(path: Path) -> np.ndarray:
    """The simulator's label image: unfiltered 8-bit PNGs (all it writes) inflated directly
    (libdeflate where the system has it: ~0.3 ms instead of cv2's ~1.3 for 1024 x 1024), any
    other PNG, or an unreadable file, by read_label_png (same pixels, its errors)."""
    from ._inflate import read_plain_png
    truth = read_plain_png(path)
    return read_label_png(path) if truth is None else truth


def oracle_label(path: Path, params: Params, rng: np.random.Generator) -> np.ndarray:
    """The simulator's truth with the configured corruption."""
    truth = read_truth(path)
    return oracle.corrupt(truth, bloat_px=int(params.oracle_bloat_px),
                          edge_fraction=float(params.oracle_edge_noise),
                          swap_prob=float(params.oracle_swap_prob), rng=rng,
                          erase_prob=float(params.oracle_erase_prob),
                          erase_area_px=int(params.oracle_erase_area_px))


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    src = Path(item.inputs[0])
    meta = item.meta
    if params.backend == "oracle":
        if not src.is_file():
            raise FormatError(src, "oracle backend: no simulator label image here (the oracle "
                                   "works on synthetic drives only)")
        label = _undistorted_label(oracle_label(src, params, rng_for(ctx.seed, NAME, item.key)), meta)
    elif params.backend == "precomputed":
        if not src.is_file():
            raise FormatError(src, f"precomputed label map missing for camera {meta['camera']} "
                                   f"at {meta['timestamp']}")
        label = read_label_png(src)
    else:
        from .segmenters import segment_images
        rgb = load_rgb(src, meta)
        label = segment_images([rgb], params.backend, params.checkpoint, device=params.device,
                               half=params.half, input_size=params.input_size,
                               batch_size=params.batch_size)[0]
    write_label_png(ctx.output_path, label)
    return {"height": int(label.shape[0]), "width": int(label.shape[1]), "peak_rss_mb": peak_rss_mb()}
