"""accumulate's beam gate (``beam_elevation_deg``): a labelled point further above or below the
radar's beam centre than the beam reaches takes no label, whatever the height band says."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.classes import IGNORE, VEHICLE
from pipeline.stages.label_grid import accumulate_points
from pipeline.stages.point_gates import in_beam, points_in_band

BAND = (-1.0, 1.0)


def _az() -> np.ndarray:
    return (np.arange(400) * 14 + 13) / 5600 * 2 * np.pi


def _grid(points: np.ndarray, gate: float | None, kernel: bool) -> tuple[np.ndarray, np.ndarray]:
    cls = np.full(len(points), VEHICLE, np.uint8)
    return accumulate_points([(np.asarray(points, np.float32).T, cls)], _az(), np.eye(4), None, BAND,
                             np.random.default_rng(0), "vote", "ignore", kernel=kernel,
                             beam_elevation_deg=gate)


@pytest.mark.parametrize("kernel", [False, True])
def test_points_outside_the_beam_take_no_label(kernel: bool):
    """A car roof 0.5 m below the radar plane: out of a 4.6 deg beam at 5 m (5.7 deg), in it at 20 m."""
    rng = np.random.default_rng(3)
    near = np.column_stack([rng.uniform(4.8, 5.2, 50), rng.uniform(-0.5, 0.5, 50), np.full(50, 0.5)])
    far = near + np.array([15.0, 0.0, 0.0])
    _, count = _grid(np.vstack([near, far]), 4.6, kernel)
    r = np.nonzero(count.any(axis=0))[0] * 0.0438
    assert count.sum() == 50 and r.min() > 19.0             # only the far car
    _, count_all = _grid(np.vstack([near, far]), None, kernel)
    assert count_all.sum() == 100                           # no gate: both in the band


def test_gate_is_symmetric_and_matches_the_angle():
    """Random points in the band: kept exactly where |elevation| <= the gate."""
    rng = np.random.default_rng(11)
    n = 4000
    p = np.column_stack([rng.uniform(-60, 60, n), rng.uniform(-60, 60, n), rng.uniform(-0.99, 0.99, n)])
    p = p[np.hypot(p[:, 0], p[:, 1]) > 3.0]
    elev = np.degrees(np.arctan2(np.abs(p[:, 2]), np.hypot(p[:, 0], p[:, 1])))
    p = p[np.abs(elev - 3.0) > 0.01]                        # clear of float32 rounding at the edge
    elev = np.degrees(np.arctan2(np.abs(p[:, 2]), np.hypot(p[:, 0], p[:, 1])))
    q, cls = in_beam(np.asarray(p, np.float32).T, np.arange(len(p)).astype(np.uint8), 3.0)
    assert q.shape[1] == int((elev <= 3.0).sum())
    assert np.allclose(np.sort(q[0]), np.sort(p[elev <= 3.0, 0].astype(np.float32)))


def test_band_kernels_beam_test_equals_the_reference():
    """The beam gate inside the band kernel's pass (``points_in_band(fast=True, beam_deg=...)``)
    keeps exactly the points, in order, that the band test then ``in_beam`` keep."""
    rng = np.random.default_rng(7)
    q = np.asarray(rng.uniform(-80, 80, (3, 50_000)), np.float32)
    q[2] *= 0.05
    q = q[:, ::2]                                           # a strided view, as the band cut gives
    cls = rng.integers(0, 7, q.shape[1]).astype(np.uint8)
    for deg in (1.0, 4.6, 20.0):
        got, got_cls = points_in_band([(q, cls)], np.eye(4), -100.0, 100.0, fast=True, beam_deg=deg)
        want, want_cls = points_in_band([(q, cls)], np.eye(4), -100.0, 100.0, fast=False, beam_deg=deg)
        assert np.array_equal(got, want) and np.array_equal(got_cls, want_cls)
        assert 0 < got.shape[1] < q.shape[1]