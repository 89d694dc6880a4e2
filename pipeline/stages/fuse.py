"""Stage 2, fuse: one LiDAR scan -> its points with a Cityscapes trainId each.

Items: every ``accumulate.lidar_stride``-th scan of each LiDAR in ``segment.lidars`` (the
ones accumulation uses).

For each camera, the segment output of the image nearest in time; points go from the LiDAR
frame at the scan time into that camera at the image's time through the pose chain,
``T_cam(t_img)_lidar(t_scan) = inv(T_world_vehicle(t_img) @ T_vehicle_cam) @
T_world_vehicle(t_scan) @ T_vehicle_lidar``, are projected, z-buffered (``projection.py``) and
read their pixel's label. A point seen by several cameras takes one label (random: the paper;
or vote), seeded by (seed, "fuse", key).

Doubt (``boundary_px``, ``depth_doubt_px``; 0 = off, today's labels exactly): a camera gives no
label where it is likely wrong rather than a guess, and the point keeps whatever the other
cameras say. Thin classes suffer most: the segmentation bloats them and edges blur, so a wall
point just beside a pole reads "pole". Near a class boundary (``boundary_px``) the pixel is
not trusted; and a point behind a nearer point of the same pixel label a few pixels away
(``depth_doubt_px``, across the gap between LiDAR rings that the z-buffer's splat does not
span) has borrowed that nearer surface's label.

Point times (``point_times``): the ``.bin`` files carry no per-point time, but the HDL-32E
fires in azimuth order over one revolution and the files keep that order, so ``firing`` gives
each point the time of its azimuth: t = t_scan + (frac - 1/2) * period, frac = the azimuth
swept since the first point / 2π, period = the median spacing of the scan timestamps, the
file time being the middle firing (the simulator's documented convention). ``scan`` uses the
file's timestamp for every point (the SDK's behaviour). The world points use these times.

Output (``write_fused`` / ``read_fused``, the one reader): ``points`` (sensor frame, float32),
``world`` (the world points minus the sequence ``origin``, float32: the float64 difference
rounded, exactly what accumulate bins; a millimetre within 10 km), ``origin`` (float64 (3,)),
``label`` (trainId), ``camera``, ``timestamp``: 26 bytes a point (float64 world points made it
38). Files of the earlier layout (float64 ``points_world``) still read, to the same bits.

Kernels (``RSS_NUMBA=0``: the numpy reference): after each BLAS transform, the projection,
z-buffer, doubt and label lookup of a camera run as one numba pass (``projection.camera_labels``,
for models that only permute axes: all in use), and the firing-time blend as another; they
repeat the reference's float operations in order, so the labels are the same bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from pipeline.errors import FormatError, PoseCoverageError
from pipeline.geometry.se3 import se3_inverse
from pipeline.geometry.transform_fast import transform_points_fast
from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext

from . import _seq, segment
from ._inflate import read_plain_png
from ._io import FileCache, peak_rss_mb, read_label_png, read_npz, write_npz
from pipeline.numba_kernels import jit, use_kernels
from .projection import (NO_LABEL, borrowed_label, camera_labels, choose_labels, near_other_class,
                         pixel_indices, signed_permutation, zbuffer_visible)

NAME = "fuse"
OUTPUT_EXT = ".npz"
UPSTREAM: tuple[str, ...] = ("segment",)
# plan([one sequence]) is that sequence's items of plan(all) given its segment items (engine/plan.py)
PLAN_PER_SEQUENCE = True


@dataclass(frozen=True)
class Params:
    zbuffer: bool = True
    zbuffer_tolerance_m: float = 0.5
    zbuffer_splat_px: int = 2
    boundary_px: int = 1              # no label from a camera within this of another class (px)
    depth_doubt_px: int = 8           # ...nor behind a nearer point of its label this close (px)
    depth_doubt_rel: float = 0.1      # "behind": by > max(zbuffer_tolerance_m, this * depth)
    multi_view: Literal["random", "vote"] = "random"
    point_times: Literal["firing", "scan"] = "firing"


def validate(params: Params) -> None:
    """Impossible values, caught when stages.yaml is loaded (the config loader names the file
    and line of the key each message starts with)."""
    for name in ("zbuffer_tolerance_m", "zbuffer_splat_px", "boundary_px", "depth_doubt_px", "depth_doubt_rel"):
        v = float(getattr(params, name))
        if not v >= 0:
            raise ValueError(f"{name}: must be >= 0, got {v:g}")


def item_key(seq_name: str, lidar: str, ts: int) -> str:
    return f"{seq_name}/{lidar}/{int(ts)}"


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    if params.multi_view not in ("random", "vote"):
        from pipeline.errors import ConfigError
        raise ConfigError(f"stages.fuse.multi_view: {params.multi_view!r} is not random | vote")
    seg = ctx.stage_params["segment"]          # the cameras and LiDARs are segment's settings
    stride = _seq.lidar_stride(ctx)
    planned = {it.key for it in ctx.upstream.get("segment", [])}
    items: list[Item] = []
    for root in _seq.sequences_of(ctx):
        cal = _seq.calibration_dir(ctx.calibration, root)
        seq = _seq.open_sequence(str(root), cal)
        cameras = [c for c in seg.cameras if c in seq.sensors and len(seq.timestamps(c))]
        first = len(items)
        for lidar in seg.lidars:
            if lidar not in seq.sensors:
                continue
            lts = _seq.used_lidar_timestamps(seq, lidar, stride)
            img_ts = {c: _seq.nearest_times(seq.timestamps(c), lts) for c in cameras}
            for i, ts in enumerate(lts):
                cams = [c for c in cameras if segment.item_key(root.name, c, img_ts[c][i]) in planned]
                items.append(Item(
                    key=item_key(root.name, lidar, int(ts)),
                    inputs=(str(seq.path(lidar, int(ts))),),
                    deps=tuple(("segment", segment.item_key(root.name, c, img_ts[c][i])) for c in cams),
                    meta={"sequence": str(root), "calibration": cal, "lidar": lidar,
                          "timestamp": int(ts), "cameras": list(cams),
                          "image_timestamps": [int(img_ts[c][i]) for c in cams],
                          "all_cameras": list(seg.cameras), "pose_source": ctx.poses,
                          "period_us": _scan_period_us(seq, lidar)}))
        # in time order across the LiDARs: neighbouring items (packed into one task) then
        # share camera images, which the label-map cache decodes once
        items[first:] = sorted(items[first:], key=lambda it: (it.meta["timestamp"], it.meta["lidar"]))
    return items


def _scan_period_us(seq, lidar: str) -> int:
    """One revolution: the median spacing of the LiDAR's scans (all of them, not the used ones)."""
    t = seq.timestamps(lidar)
    return int(np.median(np.diff(t))) if t.size > 1 else 0


def firing_fraction(points_sensor: np.ndarray) -> np.ndarray:
    """Fraction of the revolution (0..1) at which each point was fired: its azimuth
    (x = sin(az)·r, y = -cos(az)·r in the Velodyne frame) swept since the first point's."""
    az = np.arctan2(points_sensor[:, 0].astype(np.float64), -points_sensor[:, 1].astype(np.float64))
    return np.mod(az - az[0], 2 * np.pi) / (2 * np.pi) if az.size else az


def point_world_poses(chain, T_vl: np.ndarray, points: np.ndarray, t_scan: int, period_us: int,
                      mode: str) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_lidar per point (N,4,4) or (4,4), point times int64 (N,))."""
    if mode == "scan" or period_us <= 0 or points.shape[0] == 0:
        return chain.at(np.array([t_scan]))[0] @ T_vl, np.full(points.shape[0], t_scan, np.int64)
    # quantise to 1/2048 of a revolution: ~24 µs, far below a firing's effect; few pose queries
    q = np.rint(firing_fraction(points) * 2048).astype(np.int64)
    uq, inv = np.unique(q, return_inverse=True)
    t_u = t_scan + np.rint((uq / 2048.0 - 0.5) * period_us).astype(np.int64)
    T_u = chain.at(t_u) @ T_vl
    return T_u[inv], t_u[inv]


def points_to_world(chain, T_vl: np.ndarray, points: np.ndarray, t_scan: int, period_us: int,
                    mode: str, kernel: bool | None = None) -> np.ndarray:
    """World coordinates of the scan's points at their own firing times (or the scan time).

    Over one revolution (50 ms) a point's world position is a smooth function of its firing
    fraction f, so the points are moved with the poses at the revolution's start, middle and
    end and blended by the quadratic through them (a straight blend would be off by the
    chord, r·θ²/8: 1 cm at 90 m in a sharp turn; the quadratic is well under a millimetre):
    three 4x4 transforms instead of one per point. ``kernel``: the transforms and the blend by
    numba kernels (``transform_points_fast``; the same bits; None = RSS_NUMBA, default on).
    """
    p = np.asarray(points, dtype=np.float64)
    if mode == "scan" or period_us <= 0 or p.shape[0] == 0:
        return transform_points_fast(chain.at(np.array([t_scan]))[0] @ T_vl, p, kernel)
    frac = firing_fraction(points)
    knots = t_scan + np.rint(np.array([-0.5, 0.0, 0.5]) * period_us).astype(np.int64)
    T0, Tm, T1 = chain.at(knots) @ T_vl
    a, b, c = (transform_points_fast(T, p, kernel) for T in (T0, Tm, T1))
    if use_kernels(kernel):
        out = np.empty_like(a)
        _blend_kernel(a, b, c, frac, out)
        return out
    f = frac[:, None]
    return a * ((1 - f) * (1 - 2 * f)) + b * (4 * f * (1 - f)) + c * (f * (2 * f - 1))


@jit
def _blend_kernel(a, b, c, frac, out) -> None:
    """``points_to_world``'s quadratic blend of the three transformed copies (N, 3), with the
    reference's operations in its order: (a w0 + b w1) + c w2."""
    for i in range(frac.size):
        f = frac[i]
        w0 = (1.0 - f) * (1.0 - 2.0 * f)
        w1 = 4.0 * f * (1.0 - f)
        w2 = f * (2.0 * f - 1.0)
        for k in range(3):
            out[i, k] = (a[i, k] * w0 + b[i, k] * w1) + c[i, k] * w2


def label_points(points_world: np.ndarray, label_map: np.ndarray, model, T_cam_world: np.ndarray,
                 params: Params, kernel: bool | None = None) -> np.ndarray:
    """The label (uint8, 255 = none) one camera gives each world point.

    Doubt (a point takes no label from this camera rather than a guess): ``boundary_px``: its
    pixel lies within that many pixels of another class, where a segmentation errs most
    (bloat, blur, a moving object's offset); ``depth_doubt_px``: a point of the same pixel
    label within about that many pixels is nearer (``projection.borrowed_label``), so the
    label belongs to that nearer surface. Both look only at the points' own pixels and
    neighbourhoods: no pass over the image. ``kernel``: the world -> camera transform
    (``transform_points_fast``), then one numba pass (``projection.camera_labels``) when the model
    only permutes axes (the same labels; None = RSS_NUMBA, default on).
    """
    H, W = label_map.shape
    p_cam = transform_points_fast(T_cam_world, points_world, kernel)
    if use_kernels(kernel):
        out = _label_points_fast(p_cam, label_map, model, params)
        if out is not None:
            return out
    uv, depth, valid = model.project(p_cam)
    out = np.full(points_world.shape[0], NO_LABEL, dtype=np.uint8)
    idx = np.nonzero(valid)[0]
    if idx.size == 0:
        return out
    row, col = pixel_indices(uv[idx], (H, W))
    depth = depth[idx]
    if params.zbuffer:
        keep = zbuffer_visible(row, col, depth, (H, W), int(params.zbuffer_splat_px),
                               float(params.zbuffer_tolerance_m))
        idx, row, col, depth = idx[keep], row[keep], col[keep], depth[keep]
    labels = label_map[row, col]
    keep = np.ones(idx.size, dtype=bool)
    if params.depth_doubt_px > 0:
        keep &= ~borrowed_label(row, col, depth, labels, (H, W), int(params.depth_doubt_px),
                                float(params.zbuffer_tolerance_m), float(params.depth_doubt_rel))
    if params.boundary_px > 0:
        keep &= ~near_other_class(label_map, row, col, int(params.boundary_px))
    out[idx[keep]] = labels[keep]
    return out


def _label_points_fast(p_cam: np.ndarray, label_map: np.ndarray, model, params: Params) -> np.ndarray | None:
    """``label_points``' rest by the kernel, or None where it does not apply (a model that
    does more than permute axes, a non-finite point)."""
    perm = _model_permutation(model)
    if perm is None:
        return None
    return camera_labels(p_cam, label_map, (model.fx, model.fy, model.cx, model.cy),
                         (model.width, model.height), *perm, params.zbuffer, params.zbuffer_splat_px,
                         params.zbuffer_tolerance_m, params.depth_doubt_px, params.depth_doubt_rel,
                         params.boundary_px)


_PERMUTATIONS: dict[bytes, tuple | None] = {}


def _model_permutation(model):
    """``signed_permutation`` of the model's image-from-camera map (inverted as ``project``
    does), memoised by G's bytes."""
    G = np.asarray(model.G_camera_image, np.float64)
    key = G.tobytes()
    if key not in _PERMUTATIONS:
        _PERMUTATIONS[key] = signed_permutation(np.linalg.inv(G))
    return _PERMUTATIONS[key]


def _read_frozen_label(path: str) -> np.ndarray:
    lab = read_plain_png(path)
    if lab is None:
        lab = read_label_png(path)
    lab.setflags(write=False)
    return lab


# Decoded segment outputs, kept for the next LiDAR scans (an image serves 2-4 scans).
_LABEL_CACHE = FileCache(24, _read_frozen_label)


def _label_map(path: Path) -> np.ndarray:
    return _LABEL_CACHE.get(path)


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    from pipeline.robotcar import load_velodyne_bin

    m = item.meta
    src = Path(item.inputs[0])
    if not src.is_file():
        raise FormatError(src, "LiDAR scan file missing")
    points, _ = load_velodyne_bin(src)
    t_scan = int(m["timestamp"])
    chain = _seq.pose_chain(m["sequence"], m["calibration"], m["pose_source"])
    T_vl = _seq.extrinsics(m["sequence"], m["calibration"], m["lidar"])
    try:
        points_world = points_to_world(chain, T_vl, points, t_scan, int(m.get("period_us", 0)),
                                       params.point_times)
    except PoseCoverageError as err:
        raise PoseCoverageError(f"{src}: no pose coverage for this LiDAR scan ({err})") from None

    cands = np.full((points.shape[0], len(m["cameras"])), NO_LABEL, dtype=np.uint8)
    for c, (camera, t_img) in enumerate(zip(m["cameras"], m["image_timestamps"])):
        label_map = _label_map(ctx.upstream_output("segment", item.deps[c][1]))
        H, W = label_map.shape
        model = _seq.camera_model(m["sequence"], m["calibration"], camera, W, H)
        T_vc = _seq.extrinsics(m["sequence"], m["calibration"], camera)
        T_cam_world = se3_inverse(chain.at(np.array([int(t_img)]))[0] @ T_vc)
        cands[:, c] = label_points(points_world, label_map, model, T_cam_world, params)
    label, cam_local = choose_labels(cands, params.multi_view, rng_for(ctx.seed, NAME, item.key))
    # camera index into the segment stage's camera list (stable across scans)
    all_cams = list(m["all_cameras"])
    remap = np.array([all_cams.index(c) for c in m["cameras"]] + [-1], dtype=np.int8)
    camera = remap[cam_local.astype(np.int64)]   # -1 indexes the appended -1
    write_fused(ctx.output_path, points, points_world, sequence_origin(chain), label, camera, t_scan)
    return {"points": int(points.shape[0]), "labelled": int((label != NO_LABEL).sum()), "peak_rss_mb": peak_rss_mb()}


# ------------------------------------------------------------------ the output file
class FusedScan(NamedTuple):
    """A fuse output: ``points`` (N, 3) float32 in the LiDAR frame, ``world`` (N, 3) float32
    world coordinates minus ``origin`` ((3,) float64, the sequence's ``sequence_origin``),
    ``label`` (N,) uint8 trainId (255 = none), ``camera`` (N,) int8 (index into segment's
    camera list, -1 = none), ``timestamp`` (the scan's, µs)."""

    points: np.ndarray
    world: np.ndarray
    origin: np.ndarray
    label: np.ndarray
    camera: np.ndarray
    timestamp: int


def sequence_origin(chain) -> np.ndarray:
    """A per-sequence world origin (the first pose's position, whole metres): world points
    relative to it fit float32 to a millimetre within 10 km."""
    return np.round(np.asarray(chain.poses[0][:3, 3], np.float64))


def world_offsets(points_world: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """float32 (N, 3) world points minus ``origin``: the float64 difference, then rounded (what
    fuse stores and accumulate bins)."""
    return (np.asarray(points_world, np.float64) - np.asarray(origin, np.float64)).astype(np.float32)


def write_fused(path, points: np.ndarray, points_world: np.ndarray, origin: np.ndarray,
                label: np.ndarray, camera: np.ndarray, t_scan: int) -> None:
    """The stage's output: world points as float32 offsets from the sequence origin (26 bytes a
    point instead of 38 with float64 world points)."""
    write_npz(path, points=np.asarray(points, np.float32), world=world_offsets(points_world, origin),
              origin=np.asarray(origin, np.float64).reshape(3), label=label, camera=camera,
              timestamp=np.int64(t_scan))


FUSED_KEYS = ("points", "world", "origin", "label", "camera", "timestamp")
_OLD_KEYS = ("points", "points_world", "label", "camera", "timestamp")


def read_fused(path, origin: np.ndarray | None = None) -> FusedScan:
    """Read a fuse output; FormatError naming the file when it is not one. ``origin``: the
    frame the caller wants ``world`` in (None: the file's). The file's own origin returns the
    stored offsets as they are; a file of the earlier layout (float64 ``points_world``) is
    converted exactly as ``write_fused`` would have stored it (the same bits); a new file with
    another origin is re-based in float64 (within float32 rounding)."""
    z = read_npz(path, FUSED_KEYS, _OLD_KEYS, what="a fuse output", in_place=True)
    if "world" in z:
        world, org = z["world"], np.asarray(z["origin"], np.float64).reshape(-1)
        if org.shape != (3,):
            raise FormatError(path, f"origin must hold 3 values, got {org.size}")
        if origin is not None and not np.array_equal(org, origin):
            world, org = world_offsets(world.astype(np.float64) + org, origin), np.asarray(origin, np.float64)
    else:
        pw = np.asarray(z["points_world"], np.float64)
        if origin is None:
            origin = np.round(pw[0]) if pw.ndim == 2 and len(pw) else np.zeros(3)
        world, org = world_offsets(pw, origin), np.asarray(origin, np.float64)
    n = z["label"].shape[0]
    for name, arr in (("points", z["points"]), ("world", world)):
        if arr.shape != (n, 3):
            raise FormatError(path, f"{name} has shape {arr.shape}, expected ({n}, 3) (one per label)")
    if z["camera"].shape != (n,):
        raise FormatError(path, f"camera has shape {z['camera'].shape}, expected ({n},)")
    return FusedScan(z["points"], world, org, z["label"], z["camera"], int(z["timestamp"]))
