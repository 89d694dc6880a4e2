"""The segmenter's data: its simulated drives (made where missing, two at a time), the camera
frames it uses, and the cached training arrays.

A frame's image goes through exactly what stage 1 does before the network: ``segment.load_rgb``
(demosaic + undistort) and ``segmenters.preprocess`` (bilinear resize to the input size,
ImageNet mean/std); its truth is the simulator's trainId image, undistorted like the image
(``segment._undistorted_label``, the oracle backend's own step) and resized with nearest.
The training arrays are cached in ``<run_dir>/cache/train.npz`` (inputs as float16: the
rounding is ~1/10 of an 8-bit level) and rebuilt when anything they are made of changes: the
frames, the drives' ``sim/info.json``, the input size, or the source of this module and of
``preprocess``.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from model.config import SegmenterConfig
from pipeline.errors import PipelineError

CACHE = "cache/train.npz"


@dataclass(frozen=True)
class Frame:
    """One camera image of a drive, with its truth beside it in ``<drive>/sim/``."""

    drive: Path
    camera: str
    timestamp: int

    @property
    def image(self) -> Path:
        return self.drive / self.camera / f"{self.timestamp}.png"

    @property
    def truth(self) -> Path:
        return self.drive / "sim" / self.camera / f"{self.timestamp}.png"

    @property
    def meta(self) -> dict:
        """What stage 1's items carry (``segment.load_rgb`` reads it)."""
        return {"sequence": str(self.drive), "calibration": str(self.drive.parent), "camera": self.camera,
                "timestamp": int(self.timestamp)}


@dataclass
class Arrays:
    """Network inputs ``x`` float16 (N, 3, H, W) and truth ``y`` uint8 (N, H, W), with the key of
    what they were made from."""

    x: np.ndarray
    y: np.ndarray
    key: str


# ---------------------------------------------------------------- drives
def drive_dir(cfg: SegmenterConfig, seed: int) -> Path:
    return Path(cfg.drives_root) / f"seed-{int(seed):03d}"


def check_drive(cfg: SegmenterConfig, seed: int) -> Path:
    """The drive of ``seed``; one made with another length or preset is an error naming it."""
    drive = drive_dir(cfg, seed)
    try:
        info = json.loads((drive / "sim" / "info.json").read_text())
    except (OSError, ValueError) as err:
        raise PipelineError(f"{drive}: not a simulated drive ({err}); delete it to simulate it again") from None
    want = {"seed": int(seed), "preset": cfg.preset, "seconds": float(cfg.seconds)}
    have = {k: info.get(k) for k in want}
    if have != want:
        raise PipelineError(f"{drive}: simulated with {have}, segmenter asks for {want}; delete it "
                            f"(or point segmenter.drives_root elsewhere) to simulate it again")
    return drive


def ensure_drives(cfg: SegmenterConfig, seeds: Sequence[int], *, progress: bool = True) -> list[Path]:
    """The drives of ``seeds``, the missing ones simulated first, ``cfg.workers`` at a time (each
    in its own process, written to ``<drive>.partial`` and renamed when complete)."""
    from pipeline.engine.preflight import work_lock
    from pipeline.engine.simulate import DriveJob, simulate_drive

    todo = [s for s in seeds if not drive_dir(cfg, s).is_dir()]
    if todo:
        root = Path(cfg.drives_root)
        root.mkdir(parents=True, exist_ok=True)
        with work_lock(root, "another process is simulating drives here"):
            todo = [s for s in todo if not drive_dir(cfg, s).is_dir()]
            jobs = [DriveJob(seed=s, out=str(drive_dir(cfg, s)), preset=cfg.preset, seconds=cfg.seconds) for s in todo]
            print(f"simulating {len(jobs)} drive(s) ({cfg.seconds:g} s, preset {cfg.preset}) into {root}", flush=True)
            # spawn: a forked child would inherit torch's thread pools
            with ProcessPoolExecutor(max(1, min(cfg.workers, len(jobs) or 1)),
                                     mp_context=multiprocessing.get_context("spawn")) as ex:
                results = list(tqdm(ex.map(simulate_drive, jobs), total=len(jobs), desc="simulate",
                                    unit="drive", disable=not progress, dynamic_ncols=True))
            failed = [(j, r) for j, r in zip(jobs, results) if r["status"] != "done"]
            if failed:
                raise PipelineError("; ".join(f"simulating {j.out} (seed {j.seed}) failed: {r['error']}"
                                              for j, r in failed))
    return [check_drive(cfg, s) for s in seeds]


# ---------------------------------------------------------------- frames
def drive_frames(drive: Path, cameras: Sequence[str], stride: int) -> list[Frame]:
    """Every ``stride``-th image of each camera of ``drive`` (that has one), camera by camera."""
    from pipeline.robotcar import Sequence as RobotCarSequence

    seq = RobotCarSequence(drive)
    return [Frame(Path(drive), cam, int(ts)) for cam in cameras if cam in seq.sensors
            for ts in seq.timestamps(cam)[::stride]]


def train_frames(cfg: SegmenterConfig, drives: Sequence[Path]) -> list[Frame]:
    return [f for d in drives for f in drive_frames(d, cfg.cameras, cfg.frame_stride)]


def heldout_frame_list(cfg: SegmenterConfig, drives: Sequence[Path]) -> list[Frame]:
    return [f for d in drives for f in drive_frames(d, cfg.cameras, cfg.heldout_frame_stride)]


def load_frame(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8 as stage 1 reads it, the truth trainIds for that image), at full size."""
    from pipeline.stages import segment

    rgb = segment.load_rgb(frame.image, frame.meta)
    truth = segment._undistorted_label(segment.read_truth(frame.truth), frame.meta)
    if truth.shape != rgb.shape[:2]:
        raise PipelineError(f"{frame.truth}: truth {truth.shape} is not the image's size {rgb.shape[:2]}")
    return rgb, truth


def heldout_frames(cfg: SegmenterConfig,
                   drives: Sequence[Path] | None = None) -> Iterator[tuple[np.ndarray, np.ndarray, dict]]:
    """(rgb, truth, meta) of every held-out frame at full size: what evaluation scores, for any
    tool that wants the same images (an oracle calibration). ``drives`` default: the held-out
    seeds' drives (simulated where missing). ``meta`` also names the ``image`` and ``truth`` files."""
    if drives is None:
        drives = ensure_drives(cfg, cfg.heldout_seeds)
    for frame in heldout_frame_list(cfg, drives):
        rgb, truth = load_frame(frame)
        yield rgb, truth, dict(frame.meta, image=str(frame.image), truth=str(frame.truth))


def network_input(rgb: np.ndarray, truth: np.ndarray, input_size: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(float32 (3, H, W) exactly as the torchscript backend feeds the network, truth (H, W)
    resized with nearest)."""
    from pipeline.stages.segmenters import preprocess

    h, w = int(input_size[0]), int(input_size[1])
    y = truth if truth.shape == (h, w) else cv2.resize(truth, (w, h), interpolation=cv2.INTER_NEAREST)
    return preprocess(rgb, (h, w)), y


# ---------------------------------------------------------------- arrays and their cache
def arrays_key(frames: Sequence[Frame], input_size: Sequence[int]) -> str:
    """Hash of everything the arrays are made of (see the module docstring)."""
    from pipeline.stages.segmenters import preprocess

    h = hashlib.blake2b(digest_size=12)
    h.update(json.dumps([list(input_size), [(str(f.drive), f.camera, f.timestamp) for f in frames]]).encode())
    for drive in sorted({f.drive for f in frames}):
        h.update((drive / "sim" / "info.json").read_bytes())
    for fn in (preprocess, network_input, load_frame):
        h.update(inspect.getsource(fn).encode())
    return h.hexdigest()


def build_arrays(frames: Sequence[Frame], input_size: Sequence[int], *, progress: bool = True) -> Arrays:
    """The network inputs and truths of ``frames``, in order."""
    if not frames:
        raise PipelineError("no camera frames to train on (segmenter.cameras / frame_stride?)")
    h, w = int(input_size[0]), int(input_size[1])
    x = np.empty((len(frames), 3, h, w), np.float16)
    y = np.empty((len(frames), h, w), np.uint8)
    for i, frame in enumerate(tqdm(frames, desc="images", unit="img", disable=not progress, dynamic_ncols=True)):
        x[i], y[i] = network_input(*load_frame(frame), (h, w))
    return Arrays(x, y, arrays_key(frames, input_size))


def cached_arrays(cfg: SegmenterConfig, frames: Sequence[Frame], *, progress: bool = True) -> Arrays:
    """``build_arrays`` through ``<run_dir>/cache/train.npz`` (rebuilt when its key differs)."""
    path = Path(cfg.run_dir) / CACHE
    key = arrays_key(frames, cfg.input_size)
    if path.is_file():
        try:
            with np.load(path) as z:
                if str(z["key"]) == key:
                    print(f"training images: {len(z['y'])} from the cache {path}", flush=True)
                    return Arrays(z["x"], z["y"], key)
        except (OSError, ValueError, KeyError) as err:
            print(f"warning: {path} is unreadable ({err}); building it again")
    print(f"training images: building {len(frames)} into {path}", flush=True)
    arrays = build_arrays(frames, cfg.input_size, progress=progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.npz")
    try:
        np.savez(tmp, x=arrays.x, y=arrays.y, key=np.array(key))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return arrays
