"""SE(3), quaternions and SLERP against independent references (scipy.spatial.transform)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from pipeline.geometry import (quat_multiply, quat_slerp, quat_to_rot, rot_to_quat,
                               se3_from_xyzrpy, se3_inverse, se3_to_xyzrpy, transform_points)


def random_xyzrpy(rng, n):
    v = rng.uniform(-np.pi, np.pi, size=(n, 6))
    v[:, :3] *= 10
    v[:, 4] = rng.uniform(-1.5, 1.5, size=n)  # pitch inside (-pi/2, pi/2): unique angles
    return v


def test_se3_matches_scipy_zyx_euler():
    rng = np.random.default_rng(1)
    v = random_xyzrpy(rng, 200)
    T = se3_from_xyzrpy(v)
    R_ref = Rotation.from_euler("ZYX", v[:, [5, 4, 3]]).as_matrix()  # Rz(yaw) Ry(pitch) Rx(roll)
    np.testing.assert_allclose(T[:, :3, :3], R_ref, atol=1e-12)
    np.testing.assert_array_equal(T[:, :3, 3], v[:, :3])
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (200, 1)))


def test_se3_to_xyzrpy_inverts_and_batches():
    rng = np.random.default_rng(2)
    v = random_xyzrpy(rng, 60).reshape(3, 20, 6)
    back = se3_to_xyzrpy(se3_from_xyzrpy(v))
    assert back.shape == (3, 20, 6)
    np.testing.assert_allclose(back, v, atol=1e-10)


def test_se3_inverse_and_transform_points():
    rng = np.random.default_rng(3)
    T = se3_from_xyzrpy(random_xyzrpy(rng, 50))
    np.testing.assert_allclose(se3_inverse(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(se3_inverse(T), np.linalg.inv(T), atol=1e-10)
    p = rng.normal(size=(50, 3)) * 20
    one = transform_points(T[0], p)
    ref = (T[0] @ np.c_[p, np.ones(50)].T).T[:, :3]
    np.testing.assert_allclose(one, ref, atol=1e-10)
    per_point = transform_points(T, p)
    ref = np.einsum("nij,nj->ni", T, np.c_[p, np.ones(50)])[:, :3]
    np.testing.assert_allclose(per_point, ref, atol=1e-10)
    with pytest.raises(ValueError):
        transform_points(T[:3], p)


def test_quaternion_conversions_match_scipy():
    rng = np.random.default_rng(4)
    R = Rotation.random(500, random_state=5)
    q = rot_to_quat(R.as_matrix())
    ref = R.as_quat()[:, [3, 0, 1, 2]]                 # scipy is (x, y, z, w)
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    np.testing.assert_allclose(q, ref, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(quat_to_rot(q), R.as_matrix(), atol=1e-12)
    # rotations near 180 degrees (where naive trace formulas break)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    Rpi = Rotation.from_rotvec(axes * (np.pi - rng.uniform(0, 1e-6, (50, 1)))).as_matrix()
    np.testing.assert_allclose(quat_to_rot(rot_to_quat(Rpi)), Rpi, atol=1e-10)
    # Hamilton product = composition of rotations
    a, b = rot_to_quat(R.as_matrix()[:250]), rot_to_quat(R.as_matrix()[250:])
    np.testing.assert_allclose(quat_to_rot(quat_multiply(a, b)),
                               R.as_matrix()[:250] @ R.as_matrix()[250:], atol=1e-12)


def test_slerp_agrees_with_scipy_on_random_rotations():
    rng = np.random.default_rng(6)
    r0 = Rotation.random(300, random_state=7)
    r1 = Rotation.random(300, random_state=8)
    # include small relative rotations, where sin(theta) formulas lose precision
    small = Rotation.from_rotvec(rng.normal(size=(100, 3)) * 1e-7)
    r1 = Rotation.concatenate([r1[:200], r0[200:] * small])
    t = rng.uniform(0, 1, 300)
    q = quat_slerp(rot_to_quat(r0.as_matrix()), rot_to_quat(r1.as_matrix()), t)
    ref = np.stack([Slerp([0, 1], Rotation.concatenate([r0[i], r1[i]]))(t[i]).as_matrix()
                    for i in range(300)])
    np.testing.assert_allclose(quat_to_rot(q), ref, atol=1e-9)


def test_slerp_endpoints_unit_norm_and_sign_invariance():
    rng = np.random.default_rng(9)
    q0 = rot_to_quat(Rotation.random(100, random_state=10).as_matrix())
    q1 = rot_to_quat(Rotation.random(100, random_state=11).as_matrix())
    np.testing.assert_allclose(quat_to_rot(quat_slerp(q0, q1, 0.0)), quat_to_rot(q0), atol=1e-14)
    np.testing.assert_allclose(quat_to_rot(quat_slerp(q0, q1, 1.0)), quat_to_rot(q1), atol=1e-13)
    t = rng.uniform(-0.5, 1.5, 100)
    q = quat_slerp(q0, q1, t)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    # q and -q are the same rotation: the interpolated rotation does not change
    np.testing.assert_allclose(quat_to_rot(quat_slerp(q0, -q1, t)), quat_to_rot(q), atol=1e-12)
    np.testing.assert_allclose(quat_to_rot(quat_slerp(-q0, q1, t)), quat_to_rot(q), atol=1e-12)


def test_slerp_constant_angular_rate_on_shortest_arc():
    rng = np.random.default_rng(12)
    q0 = rot_to_quat(Rotation.random(40, random_state=13).as_matrix())
    q1 = rot_to_quat(Rotation.random(40, random_state=14).as_matrix())
    R0 = Rotation.from_matrix(quat_to_rot(q0))
    total = (R0.inv() * Rotation.from_matrix(quat_to_rot(q1))).magnitude()   # shortest, <= pi
    for t in rng.uniform(0, 1, 5):
        Rt = Rotation.from_matrix(quat_to_rot(quat_slerp(q0, q1, t)))
        np.testing.assert_allclose((R0.inv() * Rt).magnitude(), t * total, atol=1e-9)
