"""SE(3) helpers: 4x4 homogeneous transforms from/to (x, y, z, roll, pitch, yaw), inversion and
point transformation. All functions are batched over leading axes.

Rotation convention (the dataset's): R = Rz(yaw) @ Ry(pitch) @ Rx(roll).
"""

from __future__ import annotations

import numpy as np


def se3_from_xyzrpy(v: np.ndarray) -> np.ndarray:
    """(..., 6) of x, y, z, roll, pitch, yaw -> (..., 4, 4) float64 transforms."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1] != 6:
        raise ValueError(f"se3_from_xyzrpy wants (..., 6), got shape {v.shape}")
    x, y, z, r, p, w = np.moveaxis(v, -1, 0)
    cr, sr = np.cos(r), np.sin(r)
    cp, sp = np.cos(p), np.sin(p)
    cw, sw = np.cos(w), np.sin(w)
    T = np.zeros(v.shape[:-1] + (4, 4), dtype=np.float64)
    T[..., 0, 0] = cw * cp
    T[..., 0, 1] = cw * sp * sr - sw * cr
    T[..., 0, 2] = cw * sp * cr + sw * sr
    T[..., 1, 0] = sw * cp
    T[..., 1, 1] = sw * sp * sr + cw * cr
    T[..., 1, 2] = sw * sp * cr - cw * sr
    T[..., 2, 0] = -sp
    T[..., 2, 1] = cp * sr
    T[..., 2, 2] = cp * cr
    T[..., 0, 3] = x
    T[..., 1, 3] = y
    T[..., 2, 3] = z
    T[..., 3, 3] = 1.0
    return T


def se3_to_xyzrpy(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 6) x, y, z, roll, pitch, yaw (pitch in [-pi/2, pi/2])."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"se3_to_xyzrpy wants (..., 4, 4), got shape {T.shape}")
    R = T[..., :3, :3]
    pitch = np.arctan2(-R[..., 2, 0], np.hypot(R[..., 0, 0], R[..., 1, 0]))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([T[..., 0, 3], T[..., 1, 3], T[..., 2, 3], roll, pitch, yaw], axis=-1)


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4): [R^T | -R^T t] (exact for rotations)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"se3_inverse wants (..., 4, 4), got shape {T.shape}")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T (4, 4), or one pose per point (N, 4, 4), to points (N, 3); returns float64 (N, 3)."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"transform_points wants points (..., 3), got shape {p.shape}")
    if T.shape == (4, 4):
        return p @ T[:3, :3].T + T[:3, 3]
    if T.shape[-2:] != (4, 4) or T.shape[:-2] != p.shape[:-1]:
        raise ValueError(f"transform_points: poses {T.shape} do not match points {p.shape}")
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]
