"""PoseChain: interpolation (SLERP + constant velocity), coverage errors, relative poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from pipeline.errors import PoseCoverageError
from pipeline.geometry import PoseChain, se3_from_xyzrpy, se3_inverse


def random_chain(seed=0, m=30, tolerance_us=0):
    rng = np.random.default_rng(seed)
    ts = np.cumsum(rng.integers(5_000, 50_000, m)).astype(np.int64) + 1_547_131_046_000_000
    v = rng.uniform(-np.pi, np.pi, (m, 6))
    v[:, :3] *= 50
    v[:, 4] *= 0.4
    return PoseChain(ts, se3_from_xyzrpy(v), tolerance_us=tolerance_us), ts, se3_from_xyzrpy(v)


def test_at_knots_is_exact_and_between_matches_scipy():
    chain, ts, poses = random_chain()
    np.testing.assert_allclose(chain.at(ts), poses, atol=1e-12)
    rng = np.random.default_rng(1)
    q = np.sort(rng.integers(ts[0], ts[-1] + 1, 2000))
    got = chain.at(q)
    # independent reference: scipy Slerp over all key times + np.interp per axis
    ref_R = Slerp(ts.astype(float), Rotation.from_matrix(poses[:, :3, :3]))(q.astype(float)).as_matrix()
    np.testing.assert_allclose(got[:, :3, :3], ref_R, atol=1e-9)
    for k in range(3):
        np.testing.assert_allclose(got[:, k, 3], np.interp(q, ts, poses[:, k, 3]), atol=1e-9)
    np.testing.assert_array_equal(got[:, 3], np.tile([0, 0, 0, 1.0], (q.size, 1)))
    assert np.all(np.isfinite(got))


def test_constant_velocity_translation_and_shapes():
    ts = np.array([0, 1_000_000], dtype=np.int64)
    poses = se3_from_xyzrpy(np.array([[0, 0, 0, 0, 0, 0], [10, -4, 2, 0, 0, 1.0]]))
    chain = PoseChain(ts, poses)
    q = np.array([[250_000, 500_000], [750_000, 0]], dtype=np.int64)
    out = chain.at(q)
    assert out.shape == (2, 2, 4, 4)
    np.testing.assert_allclose(out[0, 0, :3, 3], [2.5, -1, 0.5])
    np.testing.assert_allclose(out[1, 0, :3, 3], [7.5, -3, 1.5])
    # constant angular rate about z
    yaw = np.arctan2(out[..., 1, 0], out[..., 0, 0])
    np.testing.assert_allclose(yaw, [[0.25, 0.5], [0.75, 0.0]], atol=1e-12)
    assert chain.at(np.int64(500_000)).shape == (4, 4)


def test_coverage_errors_name_the_times_and_never_clamp():
    chain, ts, _ = random_chain()
    with pytest.raises(PoseCoverageError) as e:
        chain.at(np.array([ts[0] - 1]))
    assert str(ts[0] - 1) in str(e.value) and str(ts[0]) in str(e.value) and str(ts[-1]) in str(e.value)
    with pytest.raises(PoseCoverageError) as e:
        chain.at(np.array([ts[3], ts[-1] + 7]))
    assert str(ts[-1] + 7) in str(e.value)
    assert chain.covers(np.array([ts[0] - 1, ts[0], ts[-1], ts[-1] + 1])).tolist() == [False, True, True, False]


def test_tolerance_extrapolates_at_constant_velocity():
    ts = np.array([0, 100_000, 200_000], dtype=np.int64)
    poses = se3_from_xyzrpy(np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0.1], [2, 1, 0, 0, 0, 0.3]]))
    chain = PoseChain(ts, poses, tolerance_us=50_000)
    out = chain.at(np.array([-50_000, 250_000], dtype=np.int64))
    np.testing.assert_allclose(out[0, :3, 3], [-0.5, 0, 0], atol=1e-12)
    np.testing.assert_allclose(out[1, :3, 3], [2.5, 1.5, 0], atol=1e-12)
    np.testing.assert_allclose(np.arctan2(out[:, 1, 0], out[:, 0, 0]), [-0.05, 0.4], atol=1e-12)
    with pytest.raises(PoseCoverageError):
        chain.at(np.array([250_001], dtype=np.int64))


def test_relative_and_from_relative():
    chain, ts, poses = random_chain(seed=3)
    rng = np.random.default_rng(4)
    ta = rng.integers(ts[0], ts[-1], 100)
    tb = rng.integers(ts[0], ts[-1], 100)
    rel = chain.relative(ta, tb)
    np.testing.assert_allclose(rel, np.linalg.inv(chain.at(ta)) @ chain.at(tb), atol=1e-9)
    np.testing.assert_allclose(chain.relative(ta, ta), np.broadcast_to(np.eye(4), rel.shape), atol=1e-12)
    # from_relative rebuilds the chain from consecutive T_prev_next
    T_prev_next = se3_inverse(poses[:-1]) @ poses[1:]
    again = PoseChain.from_relative(ts, T_prev_next, T_world_first=poses[0])
    np.testing.assert_allclose(again.poses, poses, atol=1e-9)
    ident = PoseChain.from_relative(ts, T_prev_next)
    np.testing.assert_allclose(ident.poses[0], np.eye(4))
    np.testing.assert_allclose(ident.poses, se3_inverse(poses[0]) @ poses, atol=1e-9)


def test_bad_construction_is_rejected():
    with pytest.raises(ValueError):
        PoseChain(np.array([0, 0], dtype=np.int64), np.stack([np.eye(4)] * 2))
    with pytest.raises(ValueError):
        PoseChain(np.array([0, 1], dtype=np.int64), np.stack([np.eye(4)] * 3))
    with pytest.raises(TypeError):
        PoseChain(np.array([0.0, 1.0]), np.stack([np.eye(4)] * 2))
    chain = PoseChain(np.array([5], dtype=np.int64), np.eye(4)[None])
    np.testing.assert_array_equal(chain.at(np.array([5])), np.eye(4)[None])
    with pytest.raises(PoseCoverageError):
        chain.at(np.array([6]))


def test_million_queries_vectorised():
    chain, ts, _ = random_chain(seed=5, m=2000)
    q = np.random.default_rng(6).integers(ts[0], ts[-1] + 1, 1_000_000)
    out = chain.at(q)
    assert out.shape == (1_000_000, 4, 4) and np.all(np.isfinite(out))
    R = out[::997, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


def test_interpolation_takes_the_shortest_arc_across_pi():
    ts = np.array([0, 1_000, 2_000, 3_000], dtype=np.int64)
    yaw = np.array([3.0, -3.0, 3.0, 2.9])                 # +-171.9 deg: 20.5 deg apart through pi
    v = np.zeros((4, 6))
    v[:, 5] = yaw
    poses = se3_from_xyzrpy(v)
    chain = PoseChain(ts, poses)
    out = chain.at(np.array([500, 1_500, 2_500], dtype=np.int64))
    got = np.arctan2(out[:, 1, 0], out[:, 0, 0])
    np.testing.assert_allclose(np.abs(got[:2]), np.pi, atol=1e-12)   # through pi, not through 0
    np.testing.assert_allclose(got[2], 2.95, atol=1e-12)
