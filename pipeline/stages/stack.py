"""Stage 4, stack: a radar scan and its ``scans - 1`` predecessors -> one Cartesian sample.

The scans are motion-compensated into the frame of the newest scan at its timestamp t_ref
(``T_target_radar(t_a) = inv(T_world_radar(t_ref)) @ T_world_radar(t_a)`` per azimuth, so
stationary objects line up across channels; ``motion_compensation: false`` uses one pose per
scan, at its mid time), converted to Cartesian (channel 0 newest), and the newest scan's polar
label grid is sampled with the same poses: ``label_sampling: footprint`` (default) gives each
pixel the label of every polar cell whose moved centre lies in it (any object cell wins, then
Empty, then ignore; several object classes: ``label_resolve`` vote (the most cells) or random
in proportion to their cells, seeded per item; pixels with no cell centre, beyond ~30 m, take the nearest
cell: ``geometry.footprint``), ``nearest`` the one cell each pixel centre falls in (an
ablation: it loses half or more of the pixels that hold an object cell). Where the simulator
wrote the newest scan's visible truth (``<sequence>/sim/radar_visible/<ts>.png``, found at plan
time and listed in the item's inputs, so it enters the fingerprint) it is sampled by footprint
with vote (deterministic) into ``truth``, whatever ``label_sampling`` says.

The split is assigned by location at plan time, jointly over every sequence of the dataset
(``splits.py``), and carried in the item's meta; the squares start at ``split_offset_m`` so
that a street grid on round coordinates (the simulator's streets every 100 m) does not run
along their edges, where every sample would fall in the padding. Preset ``paper``: 1000 px across the full sensing horizon in both directions,
resolution = 3768 * 0.0432 * 2 / 1000 = 0.3255 m/px (162.8 m radius).

Speed (same outputs): each worker keeps its last six decoded scans and their azimuth poses
(a scan serves ``scans`` items); radar and truth PNGs with None / Sub rows are inflated here
(libdeflate where present) instead of by cv2; ``object_pixels_held`` / ``_kept`` are read off
the footprint label (one footprint pass instead of two); the geometry's numba kernels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import struct
import zlib
from collections import OrderedDict
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.classes import IGNORE, RADAR_CLASSES
from pipeline.errors import ConfigError, FormatError, PipelineError
from pipeline.geometry.polar import N_BINS, RADAR_RESOLUTION_M, PolarResampler
from pipeline.geometry.scratch import scratch
from pipeline.geometry.se3 import se3_inverse
from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext

from . import _seq
from ._io import FileCache, peak_rss_mb, read_label_png, write_npz
from pipeline.numba_kernels import jit, use_kernels

from .accumulate import item_key as accumulate_key
from ._inflate import inflate
from .polar_labels import read_polar_labels
from .radar_poses import radar_poses_at, scan_mid_time
from .splits import assign_splits

NAME = "stack"
OUTPUT_EXT = ".npz"
UPSTREAM: tuple[str, ...] = ("accumulate",)

PRESETS = {"paper": (N_BINS * RADAR_RESOLUTION_M * 2 / 1000, 1000)}
LABEL_SAMPLING = ("footprint", "nearest")
LABEL_RESOLVE = ("random", "vote")


@dataclass(frozen=True)
class Params:
    scans: int = 3
    motion_compensation: bool = True
    preset: Literal["paper"] | None = None
    resolution_m: float = 0.5
    width_px: int = 320
    split_region_m: float = 50.0
    split_fractions: dict[str, float] = field(default_factory=lambda: {"train": 0.7, "val": 0.15, "test": 0.15})
    split_padding_m: float = 10.0
    split_offset_m: float = 25.0   # square edges at 25 + k*50 m: off a street grid on round numbers
    label_sampling: Literal["footprint", "nearest"] = "footprint"
    label_resolve: Literal["random", "vote"] = "vote"


def validate(params: Params) -> None:
    """Impossible values, caught when stages.yaml is loaded (the engine reports the line)."""
    if int(params.scans) < 1:
        raise ValueError(f"scans: must be at least 1, got {params.scans}")
    if params.resolution_m <= 0 or params.width_px < 1:
        raise ValueError("resolution_m: the grid needs resolution_m > 0 and width_px >= 1")
    if params.split_region_m <= 0:
        raise ValueError(f"split_region_m: must be > 0, got {params.split_region_m:g}")
    if params.label_sampling not in LABEL_SAMPLING:
        raise ValueError(f"label_sampling: {params.label_sampling!r} is not footprint | nearest")
    if params.label_resolve not in LABEL_RESOLVE:
        raise ValueError(f"label_resolve: {params.label_resolve!r} is not random | vote")
    if params.split_padding_m < 0:
        raise ValueError(f"split_padding_m: must not be negative, got {params.split_padding_m:g}")
    unknown = sorted(set(params.split_fractions) - {"train", "val", "test"})
    if unknown:
        raise ValueError(f"split_fractions: unknown split {unknown[0]!r} (train, val, test)")
    values = list(params.split_fractions.values())
    if any(v < 0 for v in values) or abs(sum(values) - 1.0) > 1e-6:
        raise ValueError(f"split_fractions: must be non-negative and sum to 1, got {sum(values):g}")


def grid(params: Params) -> tuple[float, int]:
    """(resolution_m, width_px) after the preset."""
    if params.preset is None:
        return float(params.resolution_m), int(params.width_px)
    if params.preset not in PRESETS:
        raise ConfigError(f"stages.stack.preset: {params.preset!r} is not one of {sorted(PRESETS)} or null")
    return PRESETS[params.preset]


def item_key(seq_name: str, ts: int) -> str:
    return f"{seq_name}/radar/{int(ts)}"


def truth_path(sequence: str | Path, ts: int) -> Path:
    """The simulator's visible radar truth of scan ``ts`` (uint8 (400, 3768), 255 = hidden)."""
    return Path(sequence) / "sim" / "radar_visible" / f"{int(ts)}.png"


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    grid(params)
    acc = {it.key for it in ctx.upstream.get("accumulate", [])}
    items: list[Item] = []
    xy: list[tuple[float, float] | None] = []
    n = int(params.scans)
    for root in _seq.sequences_of(ctx):
        cal = _seq.calibration_dir(ctx.calibration, root)
        seq = _seq.open_sequence(str(root), cal)
        ts = seq.timestamps("radar")
        where = _newest_positions(root, cal, ctx, ts)
        for i in range(n - 1, len(ts)):
            newest = int(ts[i])
            key = accumulate_key(root.name, newest)
            if key not in acc:
                continue
            group = [int(t) for t in ts[i - n + 1:i + 1][::-1]]      # newest first
            truth = truth_path(root, newest)
            truth = str(truth) if truth.is_file() else None
            items.append(Item(
                key=item_key(root.name, newest),
                inputs=tuple(str(seq.path("radar", t)) for t in group) + ((truth,) if truth else ()),
                deps=(("accumulate", key),),
                meta={"sequence": str(root), "calibration": cal, "timestamps": group,
                      "pose_source": ctx.poses, "truth": truth}))
            xy.append(where.get(newest))
    located = [i for i, p in enumerate(xy) if p is not None]
    splits = assign_splits(np.array([xy[i] for i in located]).reshape(-1, 2), ctx.seed,
                           float(params.split_region_m), dict(params.split_fractions),
                           float(params.split_padding_m), float(params.split_offset_m))
    split_of = dict(zip(located, splits))
    # A scan with no pose coverage gets "none" here and fails with a clear message in run().
    return [Item(key=it.key, inputs=it.inputs, deps=it.deps, meta={**it.meta, "split": split_of.get(i, "none")})
            for i, it in enumerate(items)]


def _newest_positions(root: Path, cal, ctx: PlanContext, ts: np.ndarray) -> dict[int, tuple[float, float]]:
    """World (x, y) of the radar at each scan's timestamp, for the scans the pose chain covers."""
    try:
        chain = _seq.pose_chain(str(root), cal, ctx.poses)
    except (PipelineError, OSError):   # no usable poses: every item fails in run() with the reason
        return {}
    T_vr = _seq.extrinsics(str(root), cal, "radar")
    ts = np.asarray(ts, dtype=np.int64)
    ok = ts[chain.covers(ts)]
    if ok.size == 0:
        return {}
    T = radar_poses_at(chain, T_vr, ok, root)
    return {int(t): (float(p[0, 3]), float(p[1, 3])) for t, p in zip(ok, T)}


def _load_radar(path: str):
    """The scan as ``robotcar.load_radar`` reads it; its PNG decoded by ``_decode_grey_png``
    where that can (a third of cv2's time with libdeflate, two thirds with zlib), else
    by ``load_radar`` itself (which also names the file of a malformed one)."""
    from pipeline.robotcar import load_radar
    from pipeline.robotcar.radar import decode_radar

    img = _decode_grey_png_file(path)
    return load_radar(path) if img is None else decode_radar(img, path)


def _read_label(path: str) -> np.ndarray:
    """``read_label_png``, its PNG decoded by ``_decode_grey_png`` where that can."""
    img = _decode_grey_png_file(path)
    return read_label_png(path) if img is None else img


def _decode_grey_png_file(path: str) -> np.ndarray | None:
    """``_decode_grey_png`` of the file's bytes; None where it cannot (or the file cannot be
    read: the caller's reader then names the file in its error)."""
    try:
        with open(path, "rb") as f:
            return _decode_grey_png(f.read())
    except OSError:
        return None


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _decode_grey_png(data: bytes) -> np.ndarray | None:
    """An 8-bit greyscale, non-interlaced PNG decoded as cv2.imdecode does (tested), when every
    row is filtered None or Sub and every chunk's CRC holds; None for anything else (other
    formats or filters, a damaged file: the caller's decoder handles or reports it)."""
    chunks = _png_chunks(data)
    if chunks is None or not chunks[0][0] == b"IHDR" or len(chunks[0][1]) != 13:
        return None
    width, height, depth, colour, method, filt, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    if (depth, colour, method, filt, interlace) != (8, 0, 0, 0, 0) or width * height == 0:
        return None
    size = height * (width + 1)
    try:                                            # libdeflate where present: 3x zlib
        # on this thread's scratch: the rows are unfiltered into a new image below
        raw = inflate(b"".join(body for kind, body in chunks if kind == b"IDAT"), size,
                      scratch("png_rows", size, np.uint8))
    except zlib.error:
        return None
    if raw is None or len(raw) != size:
        return None
    rows = np.frombuffer(raw, np.uint8).reshape(height, width + 1)
    if np.any(rows[:, 0] > 1):                      # Up, Average, Paeth: leave them to cv2
        return None
    return _unfilter_sub(rows)


def _png_chunks(data: bytes) -> list[tuple[bytes, bytes]] | None:
    """(type, body) of every chunk up to IEND, None unless the signature, lengths and CRCs
    hold and IEND ends the file."""
    if not data.startswith(_PNG_SIGNATURE):
        return None
    chunks, at = [], len(_PNG_SIGNATURE)
    while at + 12 <= len(data):
        (n,) = struct.unpack_from(">I", data, at)
        end = at + 12 + n
        if end > len(data):
            return None
        kind, body = data[at + 4:at + 8], data[at + 8:at + 8 + n]
        if zlib.crc32(body, zlib.crc32(kind)) != struct.unpack_from(">I", data, end - 4)[0]:
            return None
        chunks.append((kind, body))
        if kind == b"IEND":
            return chunks if data[end:].rstrip(b"\x00") == b"" else None
        at = end
    return None


def _unfilter_sub(rows: np.ndarray) -> np.ndarray:
    """The image of PNG rows (filter byte first) filtered None (0) or Sub (1): a Sub row is the
    running sum of its bytes modulo 256 (one byte per pixel)."""
    if use_kernels(None):
        out = np.empty((rows.shape[0], rows.shape[1] - 1), np.uint8)
        _unfilter_sub_kernel(rows, out)
        return out
    out = rows[:, 1:].copy()
    sub = rows[:, 0] == 1
    out[sub] = np.cumsum(out[sub], axis=1, dtype=np.uint8)
    return out


@jit
def _unfilter_sub_kernel(rows, out):
    """``_unfilter_sub`` row by row."""
    for r in range(rows.shape[0]):
        acc = np.uint8(0)
        sub = rows[r, 0] == 1
        for c in range(out.shape[1]):
            v = rows[r, c + 1]
            if sub:
                acc = np.uint8(acc + v)
                v = acc
            out[r, c] = v


# Consecutive stack items share scans (each scan is in ``scans`` items).
_RADAR_CACHE = FileCache(6, _load_radar)


def _load_radar_cached(path: str):
    return _RADAR_CACHE.get(path)


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    m = item.meta
    res, width = grid(params)
    radar_paths = item.inputs[:len(m["timestamps"])]
    scans = [_load_radar_cached(p) for p in radar_paths]
    t_ref = int(m["timestamps"][0])
    radar, newest, T_w_ref = _stack_radar(m, scans, radar_paths, res, width,
                                          bool(params.motion_compensation))
    acc_path = ctx.upstream_output(*item.deps[0])
    polar_label, _ = read_polar_labels(acc_path)
    _check_grid(polar_label, scans[0].power, acc_path, "label grid")
    if params.label_sampling == "nearest":
        label = newest.nearest(polar_label, fill=IGNORE)
    else:
        label = newest.footprint(polar_label, resolve=params.label_resolve,
                                 rng=rng_for(ctx.seed, NAME, item.key), fill=IGNORE)
    extra = _object_pixel_counts(label, params.label_sampling == "footprint",
                                 lambda: _object_pixels(newest, polar_label, label))
    if m.get("truth"):
        visible = _read_label(m["truth"])
        _check_grid(visible, scans[0].power, m["truth"], "visible truth")
        extra["truth"] = newest.footprint(visible, resolve="vote", fill=IGNORE)
    split = str(m["split"])
    write_npz(ctx.output_path, radar=radar, label=label.astype(np.uint8),
              timestamp=np.int64(t_ref), pose=T_w_ref, sequence=np.array(Path(m["sequence"]).name),
              split=np.array(split), resolution_m=np.float64(res), **extra)
    return {"split": split, "peak_rss_mb": peak_rss_mb()}


def _object_pixel_counts(label: np.ndarray, footprint: bool, reference) -> dict:
    """``_object_pixels`` (``reference()``) without its second footprint pass where the label
    was sampled by footprint: a pixel holds an object cell exactly where the footprint label
    is an object (the rule: any object cell wins; the uncovered pixels take the same nearest
    cell in both), so ``held`` is the label's object mask and every held pixel is kept
    (tested)."""
    if not footprint:
        return reference()
    held = np.int64(np.count_nonzero((label >= 1) & (label < len(RADAR_CLASSES))))
    return {"object_pixels_held": held, "object_pixels_kept": held}


def _object_pixels(sampler: PolarResampler, polar_label: np.ndarray, label: np.ndarray) -> dict:
    """What the Cartesian sampling keeps of the objects, for evaluate-labels' audit:
    ``object_pixels_held``, pixels holding at least one object-labelled polar cell (by their
    footprint), and ``object_pixels_kept``, those of them that came out as an object."""
    is_obj = (polar_label >= 1) & (polar_label < IGNORE) & (polar_label < len(RADAR_CLASSES))
    held = sampler.footprint(np.where(is_obj, 1, IGNORE).astype(np.uint8), fill=IGNORE) == 1
    kept = held & (label >= 1) & (label < len(RADAR_CLASSES))
    return {"object_pixels_held": np.int64(held.sum()), "object_pixels_kept": np.int64(kept.sum())}


def _stack_radar(m: dict, scans: list, paths: tuple[str, ...], res: float, width: int,
                 motion_compensation: bool) -> tuple[np.ndarray, PolarResampler, np.ndarray]:
    """(radar (scans, W, W) uint8, the newest scan's resampler, T_world_radar at t_ref): every
    scan moved into the newest scan's frame at t_ref, per azimuth or at its mid time."""
    chain = _seq.pose_chain(m["sequence"], m["calibration"], m["pose_source"])
    T_vr = _seq.extrinsics(m["sequence"], m["calibration"], "radar")
    t_ref = int(m["timestamps"][0])
    T_w_ref = radar_poses_at(chain, T_vr, np.array([t_ref]), Path(paths[0]))[0]
    T_ref_w = se3_inverse(T_w_ref)
    radar = np.empty((len(scans), width, width), np.uint8)
    newest = None
    for c, (scan, path) in enumerate(zip(scans, paths)):
        az_ts = scan.timestamps.astype(np.int64)
        if motion_compensation:
            T = T_ref_w @ _azimuth_poses(chain, T_vr, scan, path)
        else:
            T_one = T_ref_w @ radar_poses_at(chain, T_vr, np.array([scan_mid_time(az_ts)]), Path(path))[0]
            T = np.broadcast_to(T_one, (az_ts.size, 4, 4))
        sampler = PolarResampler(scan.azimuths, res, width, azimuth_poses=T)
        radar[c] = sampler.linear_uint8(scan.power)
        if c == 0:
            newest = sampler
    return radar, newest, T_w_ref


# T_world_radar per azimuth of the last scans (each serves ``scans`` items): path -> (chain,
# extrinsics, scan, poses), used only while all three are the same objects
_POSES: "OrderedDict[str, tuple]" = OrderedDict()


def _azimuth_poses(chain, T_vr: np.ndarray, scan, path: str) -> np.ndarray:
    """``radar_poses_at`` at the scan's azimuth times, kept for the scan's other items."""
    hit = _POSES.get(path)
    if hit is not None and hit[0] is chain and hit[1] is T_vr and hit[2] is scan:
        _POSES.move_to_end(path)
        return hit[3]
    T = radar_poses_at(chain, T_vr, scan.timestamps.astype(np.int64), Path(path))
    T.setflags(write=False)
    _POSES[path] = (chain, T_vr, scan, T)
    while len(_POSES) > _RADAR_CACHE.size:
        _POSES.popitem(last=False)
    return T


def _check_grid(grid: np.ndarray, power: np.ndarray, path, what: str) -> None:
    """FormatError naming ``path`` unless the polar grid has the radar scan's shape."""
    if grid.shape != power.shape:
        raise FormatError(path, f"{what} {grid.shape} does not match the radar scan {power.shape}")
