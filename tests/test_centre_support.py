"""accumulate's beam-centre support (``centre_support_deg``): an object cell is kept only where a
labelled point lies on (within the angle of) its azimuth's beam-centre ray, in the cell or at most
``centre_depth_m`` in front of it. A wall seen at grazing incidence crosses an azimuth cell over
metres of range; without the support its points label all of them, most in front of where the
beam centre (and the visible truth) meets the wall."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.classes import CONSTRUCTION, EMPTY, IGNORE, VEHICLE
from pipeline.errors import ConfigError
from pipeline.geometry.polar import N_BINS, RADAR_RESOLUTION_M
from tests.synthetic_scans import random_scene
from pipeline.stages import accumulate, point_groups
from pipeline.stages.label_grid import accumulate_points
from pipeline.stages.point_gates import centre_supported

BAND = (-2.0, 2.0)
SUPPORT = (np.radians(0.1), int(round(1.0 / RADAR_RESOLUTION_M)))


def _az() -> np.ndarray:
    return (np.arange(400) * 14 + 13) / 5600 * 2 * np.pi


def _wall(n: int = 200_000, seed: int = 0) -> np.ndarray:
    """Points (3, n) on a wall along the street, 10 m to the side, 20-60 m ahead (incidence 10-27
    deg), between 0.5 m below and 1 m above the radar plane."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(20, 60, n), np.full(n, 10.0), rng.uniform(-1.0, 0.5, n)]).astype(np.float32)


def _grid(pts, support, kernel, cls=CONSTRUCTION):
    c = np.full(pts.shape[1], cls, np.uint8)
    return accumulate_points([(pts, c)], _az(), np.eye(4), None, BAND, np.random.default_rng(0), "vote",
                             "ignore", kernel=kernel, centre_support=support)


def _in_front_of_beam_centre(label: np.ndarray, count: np.ndarray) -> tuple[int, int]:
    """(object cells more than 3 bins in front of where their azimuth's beam centre meets the
    wall y = 10, object cells within 1 m behind it)."""
    az = _az()
    s = np.sin(az)
    r_hit = np.where(s > 0.05, 10.0 / np.maximum(s, 1e-9), np.inf)       # beam centre meets the wall
    b = (np.arange(N_BINS) + 0.5) * RADAR_RESOLUTION_M
    obj = (count > 0) & (label == CONSTRUCTION)
    front = obj & (b[None, :] < r_hit[:, None] - 3 * RADAR_RESOLUTION_M)
    behind = obj & (b[None, :] >= r_hit[:, None] - 3 * RADAR_RESOLUTION_M) & (b[None, :] <= r_hit[:, None] + 1.0)
    return int(front.sum()), int(behind.sum())


@pytest.mark.parametrize("kernel", [False, True])
def test_grazing_wall_labels_no_cell_in_front_of_the_beam_centre(kernel: bool):
    pts = _wall()
    front, behind = _in_front_of_beam_centre(*_grid(pts, None, kernel))
    assert front > 300                      # the mechanism: ~40 % of the wall's cells are in front
    front_s, behind_s = _in_front_of_beam_centre(*_grid(pts, SUPPORT, kernel))
    # what remains lies within the support angle's own spread (0.1 deg: up to ~0.45 m at 50 m)
    assert front_s <= 0.2 * front
    assert behind_s >= 0.9 * behind         # where the beam centre meets the wall stays labelled


@pytest.mark.parametrize("kernel", [False, True])
def test_unsupported_cells_keep_their_count_and_take_ignore(kernel: bool):
    pts = _wall(50_000, seed=1)
    label0, count0 = _grid(pts, None, kernel)
    label, count = _grid(pts, SUPPORT, kernel)
    assert np.array_equal(count, count0)
    dropped = (label0 == CONSTRUCTION) & (label != CONSTRUCTION)
    assert dropped.any() and (label[dropped] == IGNORE).all()


def test_wall_facing_the_radar_is_unchanged():
    """A wall across the road 30 m ahead (normal incidence near azimuth 0): on every azimuth whose
    beam centre meets it, next to nothing is dropped (a cell in front of the beam-centre surface
    that only the row's edge reaches, where the ray is shorter)."""
    rng = np.random.default_rng(2)
    n = 100_000
    pts = np.stack([rng.uniform(30.0, 30.3, n), rng.uniform(-5, 5, n), rng.uniform(-1, 1, n)]).astype(np.float32)
    l0, c0 = _grid(pts, None, True, VEHICLE)
    l1, c1 = _grid(pts, SUPPORT, True, VEHICLE)
    rows = np.abs(30.0 * np.tan(np.angle(np.exp(1j * _az())))) < 4.8
    n_obj = ((c0[rows] > 0) & (l0[rows] == VEHICLE)).sum()
    assert n_obj > 100
    assert (l0[rows] != l1[rows]).sum() <= 0.05 * n_obj


def test_centre_supported_rule():
    label = np.full((3, N_BINS), IGNORE, np.uint8)
    count = np.zeros((3, N_BINS), np.uint16)
    label[0, 100:130] = CONSTRUCTION
    label[1, 50] = EMPTY
    count[0, 100:130] = count[1, 50] = 1
    hits = np.zeros((3, N_BINS), bool)
    hits[0, 110] = True
    out = centre_supported(label, count, hits, 5)
    assert (out[0, 110:116] == CONSTRUCTION).all()           # the hit's cell and 5 bins behind it
    assert (out[0, 100:110] == IGNORE).all() and (out[0, 116:130] == IGNORE).all()
    assert out[1, 50] == EMPTY                                # Empty cells are never touched


def test_kernel_and_reference_give_the_same_grids_with_support():
    """Random pitched motion, plain parts and PointGroups, both rules: the numba path's grids equal
    the numpy reference's bit for bit with the support on."""
    for seed in range(2):
        rng = np.random.default_rng(seed)
        n = 60000
        xyz, cls, C = random_scene(rng, n, 90, 3)
        plain = [(xyz.astype(np.float32), cls)]
        groups = [point_groups.PointGroup.of_points(xyz.T, cls, C[100])]
        for parts in (plain, groups):
            for rule in ("random", "vote"):
                got, want = (accumulate_points(parts, _az(), C[200], C, BAND, np.random.default_rng(1), rule,
                                               "ignore", kernel=k, beam_elevation_deg=4.6,
                                               centre_support=(np.radians(0.2), 23)) for k in (True, False))
                assert (got[0] == IGNORE).sum() < got[0].size
                assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


@pytest.mark.parametrize("deg", [0.0, -0.1, 0.5])
def test_validation_rejects_impossible_angles(deg: float):
    with pytest.raises(ConfigError, match="centre_support_deg"):
        accumulate.validate(dataclasses.replace(accumulate.Params(), centre_support_deg=deg))


def test_validation_rejects_a_negative_depth():
    with pytest.raises(ConfigError, match="centre_depth_m"):
        accumulate.validate(dataclasses.replace(accumulate.Params(), centre_depth_m=-1.0))
    accumulate.validate(dataclasses.replace(accumulate.Params(), centre_support_deg=None))
    accumulate.validate(dataclasses.replace(accumulate.Params(), centre_support_deg=0.1))
