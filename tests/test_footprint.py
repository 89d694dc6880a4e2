"""Footprint sampling of polar label grids (geometry.footprint via PolarResampler.footprint):
every cell centre inside a pixel counts, objects beat Empty beat ignore, pixels without a cell
centre fall back to the nearest cell; checked against a slow loop over cells with
per-azimuth poses, and in the stack stage (options, the simulator's visible truth)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.geometry.footprint import cell_pixels
from pipeline.geometry.footprint_labels import resolve_counts
from pipeline.geometry.polar import N_BINS, RADAR_RESOLUTION_M, PolarResampler

A = 400
AZ = np.arange(A) * (2 * np.pi / A)
RRES = RADAR_RESOLUTION_M


def _pixel_of(x: float, y: float, res: float, W: int) -> tuple[int, int]:
    """(row, column) of the pixel a point (x, y) lies in (row 0 = +x, columns grow with +y)."""
    R = (W - 1) / 2 * res
    return int(np.floor((R - x) / res + 0.5)), int(np.floor((y + R) / res + 0.5))


def _cell_xy(a: int, b: int, az: np.ndarray = AZ, pose: np.ndarray | None = None) -> tuple[float, float]:
    """Centre of cell (a, b) in the radar frame, moved by ``pose`` (4x4) when given."""
    r = (b + 0.5) * RRES
    p = np.array([r * np.cos(az[a]), r * np.sin(az[a]), 0.0, 1.0])
    if pose is not None:
        p = pose @ p
    return float(p[0]), float(p[1])


def _cells_in_pixel(i: int, j: int, res: float, W: int, n_bins: int = N_BINS) -> list[tuple[int, int]]:
    """Every cell (a, b) whose centre lies in pixel (i, j), no motion (by brute force)."""
    R = (W - 1) / 2 * res
    r = (np.arange(n_bins) + 0.5) * RRES
    x = r[None, :] * np.cos(AZ)[:, None]
    y = r[None, :] * np.sin(AZ)[:, None]
    rows = np.floor((R - x) / res + 0.5)
    cols = np.floor((y + R) / res + 0.5)
    a, b = np.nonzero((rows == i) & (cols == j))
    return list(zip(a.tolist(), b.tolist()))


def _motion_poses(az: np.ndarray, speed: float = 12.0, yaw_rate: float = 0.8,
                  sweep_s: float = 0.25) -> np.ndarray:
    """T_target_radar(t_a) of a turning, pitching vehicle: the target is the sweep's end."""
    t = np.linspace(-sweep_s, 0.0, az.size)
    P = np.tile(np.eye(4), (az.size, 1, 1))
    yaw, pitch = yaw_rate * t, 0.05 + 0.2 * t
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    P[:, 0, 0], P[:, 0, 1], P[:, 0, 2] = cy * cp, -sy, cy * sp
    P[:, 1, 0], P[:, 1, 1], P[:, 1, 2] = sy * cp, cy, sy * sp
    P[:, 2, 0], P[:, 2, 1], P[:, 2, 2] = -sp, 0.0, cp
    P[:, 0, 3], P[:, 1, 3], P[:, 2, 3] = speed * t, 0.3 * speed * t * t, 0.1
    return P


# --- the rule ---------------------------------------------------------------------------

def test_a_single_object_cell_survives_where_nearest_loses_it():
    res, W = 0.5, 320
    s = PolarResampler(AZ, res, W)
    b = int(25.0 / RRES)                                    # 25 m
    kept_nearest = 0
    lost_example = None
    for a in range(0, 400, 20):
        lab = np.zeros((A, N_BINS), np.uint8)
        lab[a, b] = 2                                       # one Pole-like cell, Empty around it
        fp, nn = s.footprint(lab), s.nearest(lab, fill=255)
        i, j = _pixel_of(*_cell_xy(a, b), res, W)
        assert fp[i, j] == 2, f"azimuth {a}: the object cell is lost"
        assert (fp == 2).sum() == 1 and set(np.unique(fp)) <= {0, 2, 255}
        kept_nearest += int((nn == 2).any())
        if not (nn == 2).any() and lost_example is None:
            lost_example = a
    assert lost_example is not None, "nearest kept the cell at every azimuth: no case to show"
    assert kept_nearest <= 10, f"nearest kept {kept_nearest} of 20 one-cell labels"


def test_object_beats_empty_and_empty_beats_ignore_and_ignore_stays_ignore():
    res, W = 0.5, 320
    s = PolarResampler(AZ, res, W)
    i0, j0 = _pixel_of(10.0, 0.0, res, W)                   # 10 m ahead: ~35 cells
    cells = _cells_in_pixel(i0, j0, res, W)
    assert len(cells) > 10
    lab = np.zeros((A, N_BINS), np.uint8)
    for a, b in cells:                                       # pixel 0: all ignore
        lab[a, b] = 255
    i1, j1 = i0 + 2, j0                                      # pixel 1: ignore and one Empty
    cells1 = _cells_in_pixel(i1, j1, res, W)
    for a, b in cells1:
        lab[a, b] = 255
    lab[cells1[0]] = 0
    i2, j2 = i0 + 4, j0                                      # pixel 2: Empty and one object
    cells2 = _cells_in_pixel(i2, j2, res, W)
    lab[cells2[-1]] = 5
    out = s.footprint(lab)
    assert out[i0, j0] == 255
    assert out[i1, j1] == 0
    assert out[i2, j2] == 5
    assert out[i0 + 1, j0] == 0 and out[i0, j0 + 1] == 0     # neighbours untouched
    nn = s.nearest(lab, fill=255)
    assert nn[i0, j0] == 255


def test_vote_takes_the_majority_ties_to_the_lower_class():
    counts = np.array([[0, 0, 3, 1, 0, 0],      # class 3 has most
                       [0, 2, 0, 0, 2, 0],      # tie 2 / 5 -> 2
                       [1, 0, 0, 0, 0, 0],
                       [0, 0, 0, 0, 0, 7]])
    assert resolve_counts(counts, "vote").tolist() == [3, 2, 1, 6]


def test_random_resolve_follows_the_cell_counts():
    res, W = 0.5, 320
    s = PolarResampler(AZ, res, W)
    i, j = _pixel_of(0.0, 12.0, res, W)
    cells = _cells_in_pixel(i, j, res, W)
    lab = np.zeros((A, N_BINS), np.uint8)
    for c in cells[:3]:
        lab[c] = 4                                           # 3 Vehicle cells
    lab[cells[3]] = 2                                        # 1 Pole-like cell
    picks = np.array([s.footprint(lab, resolve="random", rng=np.random.default_rng(k))[i, j]
                      for k in range(400)])
    assert set(picks.tolist()) <= {2, 4}
    assert abs(np.mean(picks == 4) - 0.75) < 0.08, np.mean(picks == 4)
    assert s.footprint(lab, resolve="vote")[i, j] == 4
    same = s.footprint(lab, resolve="random", rng=np.random.default_rng(3))
    assert (same == s.footprint(lab, resolve="random", rng=np.random.default_rng(3))).all()
    counts = np.zeros((20000, 6), np.int64)
    counts[:, 0], counts[:, 3], counts[:, 5] = 1, 2, 5
    freq = np.bincount(resolve_counts(counts, "random", np.random.default_rng(0)), minlength=7)
    assert np.allclose(freq[[1, 4, 6]] / 20000, [1 / 8, 2 / 8, 5 / 8], atol=0.015)
    with pytest.raises(ValueError, match="rng"):
        s.footprint(lab, resolve="random")


# --- geometry ---------------------------------------------------------------------------

def _reference(lab: np.ndarray, az: np.ndarray, poses: np.ndarray, res: float, W: int,
               fallback: np.ndarray) -> np.ndarray:
    """The rule with vote, one cell at a time: move its centre, find its pixel, collect."""
    R = (W - 1) / 2 * res
    found: dict[tuple[int, int], list[int]] = {}
    for a in range(lab.shape[0]):
        for b in range(lab.shape[1]):
            x, y = _cell_xy(a, b, az, poses[a])
            i, j = int(np.floor((R - x) / res + 0.5)), int(np.floor((y + R) / res + 0.5))
            if 0 <= i < W and 0 <= j < W:
                found.setdefault((i, j), []).append(int(lab[a, b]))
    out = fallback.copy()
    for (i, j), vals in found.items():
        obj = [v for v in vals if 1 <= v <= 6]
        if obj:
            n = np.bincount(obj, minlength=7)
            out[i, j] = int(np.argmax(n))
        else:
            out[i, j] = 0 if 0 in vals else 255
    return out


@pytest.mark.parametrize("ignored", [0.2, 0.8])    # a label grid; a mostly hidden truth
def test_motion_compensated_footprint_matches_a_loop_over_cells(ignored):
    n_az, n_bins, res, W = 60, 420, 0.5, 60        # 18 m of range, corners at 21 m: beyond
    az = 0.01 + np.arange(n_az) * (2 * np.pi / n_az)
    poses = _motion_poses(az)
    rng = np.random.default_rng(7)
    p_empty = (1 - ignored - 0.1) / 3
    lab = rng.choice(np.array([0, 0, 0, 255, 1, 2, 3, 4, 5, 6, 17], np.uint8), size=(n_az, n_bins),
                     p=[p_empty] * 3 + [ignored - 0.01] + [0.02] * 4 + [0.01] * 2 + [0.01])
    s = PolarResampler(az, res, W, azimuth_poses=poses)
    fallback = s.nearest(lab, fill=255)
    out = s.footprint(lab, resolve="vote")
    ref = _reference(lab, az, poses, res, W, fallback)
    assert (out == ref).all(), f"{int((out != ref).sum())} pixels differ from the loop"
    cov = cell_pixels(az, res, W, azimuth_poses=poses, range_resolution_m=RRES, n_bins=n_bins)
    assert 0 < cov.uncovered.size < W * W / 2          # the fallback is exercised...
    assert (out.ravel()[cov.uncovered] == fallback.ravel()[cov.uncovered]).all()
    assert out[0, 0] == 255                            # ...and beyond the last bin is ignore
    # one object cell lands in the pixel its moved centre lies in, not its static one
    one = np.zeros_like(lab)
    a, b = 17, 300
    one[a, b] = 3
    got = np.argwhere(s.footprint(one) == 3)
    moved = _pixel_of(*_cell_xy(a, b, az, poses[a]), res, W)
    assert got.tolist() == [list(moved)]
    assert moved != _pixel_of(*_cell_xy(a, b, az), res, W)


@pytest.mark.parametrize("res, W", [(0.5, 320), (0.75, 301)])
def test_cells_per_pixel_match_every_moved_cell_centre(res, W):
    """All 400 x 3768 cells moved with their 4x4 poses and binned (no reach cut): the counts
    the sampler keeps, including the far corners the grid's reach must include."""
    poses = _motion_poses(AZ, speed=16.0)
    cov = cell_pixels(AZ, res, W, azimuth_poses=poses, range_resolution_m=RRES, n_bins=N_BINS)
    r = (np.arange(N_BINS) + 0.5) * RRES
    p = np.stack([r[None, :] * np.cos(AZ)[:, None], r[None, :] * np.sin(AZ)[:, None],
                  np.zeros((A, N_BINS)), np.ones((A, N_BINS))], axis=-1)
    q = np.einsum("aij,abj->abi", poses, p)
    R = (W - 1) / 2 * res
    i = np.floor((R - q[..., 0]) / res + 0.5).astype(int)
    j = np.floor((q[..., 1] + R) / res + 0.5).astype(int)
    ok = (i >= 0) & (i < W) & (j >= 0) & (j < W)
    want = np.bincount(i[ok] * W + j[ok], minlength=W * W).reshape(W, W)
    got = cov.count.reshape(W + 2, W + 2)[1:-1, 1:-1]
    assert (got == want).all(), f"{int((got != want).sum())} pixels differ"
    assert all(c[:20, :20].sum() > 0 for c in (want, want[::-1], want[:, ::-1], want[::-1, ::-1]))
    assert set(cov.uncovered.tolist()) == set(np.flatnonzero(want.ravel() == 0).tolist())


def test_identity_poses_equal_no_poses():
    lab = np.random.default_rng(1).choice(np.array([0, 255, 4], np.uint8), size=(A, N_BINS),
                                          p=[0.8, 0.15, 0.05])
    plain = PolarResampler(AZ, 0.5, 320).footprint(lab)
    ident = PolarResampler(AZ, 0.5, 320, azimuth_poses=np.tile(np.eye(4), (A, 1, 1))).footprint(lab)
    assert (plain == ident).all()


def test_paper_preset_runs_at_full_size():
    from pipeline.stages.stack import PRESETS
    res, W = PRESETS["paper"]
    lab = np.random.default_rng(2).choice(np.array([0, 255, 1, 6], np.uint8), size=(A, N_BINS),
                                          p=[0.7, 0.2, 0.05, 0.05])
    s = PolarResampler(AZ, res, W, azimuth_poses=_motion_poses(AZ))
    out = s.footprint(lab, resolve="random", rng=np.random.default_rng(0))
    assert out.shape == (1000, 1000) and out.dtype == np.uint8
    assert out[0, 0] == 255                          # the corner lies beyond the last bin (230 m)
    assert np.isin(out, [0, 1, 6, 255]).all()
    nn = s.nearest(lab, fill=255)
    assert np.isin(out, [1, 6]).sum() > 1.2 * np.isin(nn, [1, 6]).sum()


# --- the stack stage --------------------------------------------------------------------

def test_stack_validate_rejects_bad_label_options():
    from pipeline.stages import stack
    stack.validate(stack.Params())
    assert stack.Params().label_sampling == "footprint" and stack.Params().label_resolve == "vote"
    stack.validate(stack.Params(label_sampling="nearest", label_resolve="random"))
    with pytest.raises(ValueError, match="label_sampling"):
        stack.validate(stack.Params(label_sampling="bilinear"))
    with pytest.raises(ValueError, match="label_resolve"):
        stack.validate(stack.Params(label_resolve="first"))


def _link_copy(src: Path, dst: Path, skip: str) -> None:
    """A sequence copy made of symlinks, without the folder ``skip`` (relative)."""
    for root, dirs, files in os.walk(src):
        r = Path(root)
        rel = r.relative_to(src)
        if str(rel).startswith(skip):
            continue
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for f in files:
            os.symlink(r / f, dst / rel / f)


def test_stack_writes_footprint_labels_and_the_visible_truth(small_drive, tmp_path):
    """stack alone on a copy of the small drive, with fabricated accumulate outputs and one
    fabricated visible-truth file: truth only where the file exists, sampled like the label."""
    from pipeline.robotcar import read_timestamps
    from pipeline.stage_api import Item, PlanContext, RunContext
    from pipeline.stages import accumulate, stack
    from pipeline.stages._io import write_npz

    root = tmp_path / "copy"
    seq = root / small_drive.name
    _link_copy(small_drive, seq, skip="sim/radar_visible")
    for d in ("extrinsics", "models"):
        os.symlink(small_drive.parent / d, root / d)
    ts = [int(t) for t in read_timestamps(seq / "radar.timestamps")]
    newest = ts[len(ts) // 2]
    visible = np.full((A, N_BINS), 255, np.uint8)
    visible[:, :1500] = 0
    visible[::7, 400:420] = 4
    visible[5::13, 450] = 6                                   # single Vegetation cells, 19.4 m
    (seq / "sim" / "radar_visible").mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(stack.truth_path(seq, newest)), visible)

    acc_dir = tmp_path / "acc"
    lab = np.zeros((A, N_BINS), np.uint8)
    lab[3::11, 500] = 2                                       # single Pole-like cells, 21.6 m
    flat = np.flatnonzero(lab.ravel() != 255)
    acc_items = []
    for t in ts:
        key = accumulate.item_key(seq.name, t)
        out = acc_dir / f"{key}.npz"
        out.parent.mkdir(parents=True, exist_ok=True)
        write_npz(out, shape=np.array(lab.shape, np.int64), fill=np.uint8(255), cells=flat,
                  cell_label=lab.ravel()[flat], cell_count=np.ones(flat.size, np.uint16))
        acc_items.append(Item(key=key, inputs=(), deps=(), meta={}))
    ctx = PlanContext(sequences=[seq], calibration={}, poses="ins", seed=0, upstream={"accumulate": acc_items})
    items = {it.meta["timestamps"][0]: it for it in stack.plan(ctx, stack.Params())}
    pick = [items[newest], items[ts[len(ts) // 2 + 1]]]
    assert pick[0].meta["truth"] and pick[0].inputs[-1] == str(stack.truth_path(seq, newest))
    assert pick[1].meta["truth"] is None and len(pick[1].inputs) == 3

    def run(it, **kw):
        out = tmp_path / "stack" / f"{it.key}.{len(kw)}.npz"
        out.parent.mkdir(parents=True, exist_ok=True)
        rctx = RunContext(output_path=out, seed=0,
                          upstream_output=lambda s, k: acc_dir / f"{k}.npz")
        stack.run(it, dataclasses.replace(stack.Params(), **kw), rctx)
        with np.load(out) as z:
            return {k: z[k] for k in z.files}

    with_truth, without = run(pick[0]), run(pick[1])
    assert "truth" not in without
    truth = with_truth["truth"]
    assert truth.shape == (320, 320) and truth.dtype == np.uint8
    assert set(np.unique(truth)) <= {0, 4, 6, 255} and (truth == 4).any() and (truth == 0).any()
    assert (truth == 6).sum() == len(range(5, A, 13))         # footprint: every single cell kept
    near = run(pick[0], label_sampling="nearest")
    n_obj = int(lab.astype(bool).sum())
    kept_fp, kept_nn = int((with_truth["label"] == 2).sum()), int((near["label"] == 2).sum())
    assert kept_fp == n_obj, f"footprint kept {kept_fp} of {n_obj} single-cell objects"
    assert kept_nn < 0.7 * n_obj, f"nearest kept {kept_nn} of {n_obj}"
    assert "truth" in near and (near["truth"] == truth).all()   # truth: footprint, vote always
