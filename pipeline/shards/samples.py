"""The stack stage's samples (``.npz``) as the shard writer reads them: checked by their array
headers first (no image loaded), their images loaded one sample at a time while a shard is written.

A sample is untrusted input: wrong keys, dtypes or shapes are ``FormatError``s naming the file.
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError
from pipeline.shards.format import LEFT_OUT_SPLIT, SPLITS


@dataclass(frozen=True)
class SampleMeta:
    """What ordering and validation need of a sample, read without loading its images."""

    path: Path
    split: str
    sequence: str
    timestamp: int
    resolution_m: float
    radar_shape: tuple[int, ...]
    has_truth: bool = False


_SAMPLE_SPEC: dict[str, tuple[str, int | None]] = {
    # key: (dtype kind or exact dtype, ndim)
    "radar": ("uint8", 3),
    "label": ("uint8", 2),
    "pose": ("float64", 2),
    "timestamp": ("int64", 0),
    "resolution_m": ("float64", 0),
    "sequence": ("U", 0),
    "split": ("U", 0),
}
# Arrays a sample may hold: the simulator's visible radar truth (synthetic drives only).
_OPTIONAL_SPEC: dict[str, tuple[str, int | None]] = {
    "truth": ("uint8", 2),
}


def _npy_header(zf: zipfile.ZipFile, key: str, path: Path) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of one member of an .npz without reading its data."""
    try:
        with zf.open(key + ".npy") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    except KeyError:
        raise FormatError(path, f"sample has no {key!r} array") from None
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise FormatError(path, f"sample array {key!r} is unreadable: {err}") from None
    return tuple(shape), np.dtype(dtype)


def _check_dtype(path: Path, key: str, shape: tuple[int, ...], dtype: np.dtype) -> None:
    want, ndim = {**_SAMPLE_SPEC, **_OPTIONAL_SPEC}[key]
    ok = dtype.kind == "U" if want == "U" else dtype == np.dtype(want)
    if not ok:
        raise FormatError(path, f"sample array {key!r} has dtype {dtype}, expected {want if want != 'U' else 'str'}")
    if ndim is not None and len(shape) != ndim:
        raise FormatError(path, f"sample array {key!r} has shape {shape}, expected {ndim} dimensions")


def read_sample_meta(path: Path) -> SampleMeta:
    """Validate a sample's arrays by their headers and read its small fields."""
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise FormatError(path, "sample file does not exist") from None
    except (zipfile.BadZipFile, OSError) as err:
        raise FormatError(path, f"not a readable .npz sample: {err}") from None
    with zf:
        members = set(zf.namelist())
        keys = list(_SAMPLE_SPEC) + [k for k in _OPTIONAL_SPEC if k + ".npy" in members]
        headers = {key: _npy_header(zf, key, path) for key in keys}
    for key, (shape, dtype) in headers.items():
        _check_dtype(path, key, shape, dtype)
    radar_shape = headers["radar"][0]
    if radar_shape[0] != 3 or min(radar_shape) < 1:
        raise FormatError(path, f"sample radar has shape {radar_shape}, expected (3, H, W)")
    for key in ("label", "truth"):
        if key in headers and headers[key][0] != radar_shape[1:]:
            raise FormatError(path, f"sample {key} has shape {headers[key][0]}, expected {radar_shape[1:]} (radar's H, W)")
    if headers["pose"][0] != (4, 4):
        raise FormatError(path, f"sample pose has shape {headers['pose'][0]}, expected (4, 4)")
    with _load_npz(path) as npz:
        split = str(npz["split"])
        sequence = str(npz["sequence"])
        timestamp = int(npz["timestamp"])
        resolution_m = float(npz["resolution_m"])
    if split not in SPLITS and split != LEFT_OUT_SPLIT:
        raise FormatError(path, f"sample split {split!r} is not one of {SPLITS + (LEFT_OUT_SPLIT,)}")
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise FormatError(path, f"sample resolution_m {resolution_m!r} is not a positive number")
    return SampleMeta(path, split, sequence, timestamp, resolution_m, radar_shape, "truth" in headers)


def _load_npz(path: Path):
    """The opened .npz (no pickles); FormatError naming it when unreadable."""
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise FormatError(path, f"not a readable .npz sample: {err}") from None


def load_images(meta: SampleMeta, with_truth: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """radar, label, pose and (when ``with_truth``) truth of one sample, re-checked against what
    the first pass saw."""
    try:
        with _load_npz(meta.path) as npz:
            radar, label, pose = npz["radar"], npz["label"], npz["pose"]
            truth = npz["truth"] if with_truth and "truth" in npz.files else None
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise FormatError(meta.path, f"sample arrays are unreadable: {err}") from None
    image = meta.radar_shape[1:]
    if radar.shape != meta.radar_shape or radar.dtype != np.uint8 or label.shape != image \
            or label.dtype != np.uint8 or pose.shape != (4, 4) or pose.dtype != np.float64 \
            or (with_truth and (truth is None or truth.shape != image or truth.dtype != np.uint8)):
        raise FormatError(meta.path, "sample changed while the dataset was being written")
    return radar, label, pose, truth

