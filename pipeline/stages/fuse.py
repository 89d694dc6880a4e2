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
file's timestamp for every point (the SDK's behaviour). ``points_world`` uses these times.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.errors import FormatError, PoseCoverageError
from pipeline.geometry.se3 import se3_inverse, transform_points
from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext

from . import _seq, segment
from ._io import FileCache, peak_rss_mb, read_label_png, write_npz
from .projection import (NO_LABEL, borrowed_label, choose_labels, near_other_class, pixel_indices,
                         zbuffer_visible)

NAME = "fuse"
OUTPUT_EXT = ".npz"
UPSTREAM: tuple[str, ...] = ("segment",)


@dataclass(frozen=True)
class Params:
    zbuffer: bool = True
    zbuffer_tolerance_m: float = 0.5
    zbuffer_splat_px: int = 2
    boundary_px: int = 0              # no label from a camera within this of another class (px)
    depth_doubt_px: int = 0           # ...nor behind a nearer point of its label this close (px)
    depth_doubt_rel: float = 0.0      # "behind": by > max(zbuffer_tolerance_m, this * depth)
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
    seg = segment.Params(**{k: v for k, v in _seq.stage_cfg(ctx.config, "segment").items()
                            if k in segment.Params.__dataclass_fields__})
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
            lts = _seq.used_lidar_timestamps(seq, lidar, ctx.config)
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
                          "all_cameras": list(seg.cameras), "pose_source": _seq.pose_source(ctx.config),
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
                    mode: str) -> np.ndarray:
    """World coordinates of the scan's points at their own firing times (or the scan time).

    Over one revolution (50 ms) a point's world position is a smooth function of its firing
    fraction f, so the points are moved with the poses at the revolution's start, middle and
    end and blended by the quadratic through them (a straight blend would be off by the
    chord, r·θ²/8: 1 cm at 90 m in a sharp turn; the quadratic is well under a millimetre):
    three 4x4 transforms instead of one per point.
    """
    p = np.asarray(points, dtype=np.float64)
    if mode == "scan" or period_us <= 0 or p.shape[0] == 0:
        return transform_points(chain.at(np.array([t_scan]))[0] @ T_vl, p)
    frac = firing_fraction(points)
    knots = t_scan + np.rint(np.array([-0.5, 0.0, 0.5]) * period_us).astype(np.int64)
    T0, Tm, T1 = chain.at(knots) @ T_vl
    f = frac[:, None]
    return (transform_points(T0, p) * ((1 - f) * (1 - 2 * f)) + transform_points(Tm, p) * (4 * f * (1 - f))
            + transform_points(T1, p) * (f * (2 * f - 1)))


def label_points(points_world: np.ndarray, label_map: np.ndarray, model, T_cam_world: np.ndarray,
                 params: Params) -> np.ndarray:
    """The label (uint8, 255 = none) one camera gives each world point.

    Doubt (a point takes no label from this camera rather than a guess): ``boundary_px``: its
    pixel lies within that many pixels of another class, where a segmentation errs most
    (bloat, blur, a moving object's offset); ``depth_doubt_px``: a point of the same pixel
    label within about that many pixels is nearer (``projection.borrowed_label``), so the
    label belongs to that nearer surface. Both look only at the points' own pixels and
    neighbourhoods: no pass over the image.
    """
    H, W = label_map.shape
    p_cam = transform_points(T_cam_world, points_world)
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


def _read_frozen_label(path: str) -> np.ndarray:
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
    write_npz(ctx.output_path, points=points.astype(np.float32), points_world=points_world,
              label=label, camera=camera, timestamp=np.int64(t_scan))
    return {"points": int(points.shape[0]), "labelled": int((label != NO_LABEL).sum()), "peak_rss_mb": peak_rss_mb()}
