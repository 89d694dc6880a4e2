"""PoseChain: poses T_world_frame at known times, queried anywhere in between.

Rotation is interpolated by shortest-arc SLERP, translation at constant velocity between the
two bracketing poses. Everything is vectorised (searchsorted + batched SLERP), so a million
queries cost a few numpy passes. A query outside [start - tolerance, end + tolerance] raises
PoseCoverageError; inside the tolerance beyond either end the first/last segment is extended
at constant (angular) velocity. Never clamps, never returns NaN.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import PoseCoverageError

from .quaternion import rot_to_quat
from .se3 import se3_inverse

_CHUNK = 1 << 15   # queries interpolated per pass


class PoseChain:
    """Poses ``T_world_frame`` (M, 4, 4) at strictly increasing int64 µs ``timestamps`` (M,).

    ``tolerance_us``: how far beyond the first/last pose a query may reach (extrapolated at
    constant velocity); 0 by default, i.e. only times inside the chain are answered.
    ``name`` appears in error messages (e.g. the pose file).
    """

    def __init__(self, timestamps: np.ndarray, poses: np.ndarray, tolerance_us: int = 0,
                 name: str = "pose chain"):
        ts = np.asarray(timestamps)
        if not np.issubdtype(ts.dtype, np.integer):
            raise TypeError(f"{name}: timestamps must be integer microseconds, got {ts.dtype}")
        ts = ts.astype(np.int64)
        poses = np.asarray(poses, dtype=np.float64)
        if ts.ndim != 1 or ts.size == 0:
            raise ValueError(f"{name}: timestamps must be a non-empty 1-D array, got shape {ts.shape}")
        if poses.shape != (ts.size, 4, 4):
            raise ValueError(f"{name}: poses must be ({ts.size}, 4, 4), got {poses.shape}")
        if ts.size > 1 and np.any(np.diff(ts) <= 0):
            k = int(np.argmax(np.diff(ts) <= 0))
            raise ValueError(f"{name}: timestamps must increase strictly "
                             f"(row {k + 1}: {ts[k + 1]} after {ts[k]})")
        if not np.all(np.isfinite(poses)):
            raise ValueError(f"{name}: poses contain NaN or inf")
        self.timestamps = ts
        self.poses = poses
        self.tolerance_us = int(tolerance_us)
        self.name = name
        self._prepare()

    def _prepare(self) -> None:
        """Per-segment constants, so a query is gathers + a few multiply-adds: quaternions
        made sign-continuous (each on the same hemisphere as the previous: shortest arc), the
        angle between neighbours, and its 1/sin (0 for near-zero angles, which interpolate
        linearly instead)."""
        q = rot_to_quat(self.poses[:, :3, :3])
        if q.shape[0] > 1:
            flips = np.sum(q[1:] * q[:-1], axis=1) < 0
            sign = np.cumprod(np.where(flips, -1.0, 1.0))
            q[1:] *= sign[:, None]
        self._quats = q
        self._trans = self.poses[:, :3, 3].copy()
        d = q[1:] - q[:-1]
        omega = 2.0 * np.arctan2(np.linalg.norm(d, axis=1), np.linalg.norm(q[1:] + q[:-1], axis=1))
        small = omega < 1e-12
        # one row per segment, gathered once per query (one random memory access, not ten):
        # 1/dt, omega, 1/sin(omega), linear flag, q0 (4), q1 (4), t0 (3), t1 - t0 (3)
        n = max(q.shape[0] - 1, 0)
        seg = np.empty((n, 18), dtype=np.float64)
        seg[:, 0] = 1.0 / np.diff(self.timestamps).astype(np.float64)
        seg[:, 1] = np.where(small, 0.0, omega)
        with np.errstate(divide="ignore"):
            seg[:, 2] = np.where(small, 0.0, 1.0 / np.sin(np.where(small, 1.0, omega)))
        seg[:, 3] = small
        seg[:, 4:8] = q[:-1]
        seg[:, 8:12] = q[1:]
        seg[:, 12:15] = self._trans[:-1]
        seg[:, 15:18] = np.diff(self._trans, axis=0)
        self._seg = seg

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_relative(cls, timestamps: np.ndarray, T_prev_next: np.ndarray,
                      T_world_first: np.ndarray | None = None, **kwargs) -> "PoseChain":
        """Chain relative poses: ``T_world[k+1] = T_world[k] @ T_prev_next[k]``.

        ``timestamps`` (M+1,), ``T_prev_next`` (M, 4, 4) = pose of frame k+1 in frame k
        (the dataset's T_destination_source with source = the later frame).
        """
        ts = np.asarray(timestamps)
        rel = np.asarray(T_prev_next, dtype=np.float64)
        if rel.ndim != 3 or rel.shape[1:] != (4, 4) or ts.shape != (rel.shape[0] + 1,):
            raise ValueError(f"from_relative: want timestamps (M+1,) and T_prev_next (M,4,4), "
                             f"got {ts.shape} and {rel.shape}")
        poses = np.empty((rel.shape[0] + 1, 4, 4), dtype=np.float64)
        poses[0] = np.eye(4) if T_world_first is None else np.asarray(T_world_first, np.float64)
        for k in range(rel.shape[0]):  # a loop over poses (thousands), not points
            poses[k + 1] = poses[k] @ rel[k]
        return cls(ts, poses, **kwargs)

    # ------------------------------------------------------------------ queries
    @property
    def start(self) -> int:
        return int(self.timestamps[0])

    @property
    def end(self) -> int:
        return int(self.timestamps[-1])

    def __len__(self) -> int:
        return int(self.timestamps.size)

    def covers(self, ts) -> np.ndarray:
        """Boolean mask: which query times this chain can answer."""
        t = np.asarray(ts, dtype=np.int64)
        return (t >= self.start - self.tolerance_us) & (t <= self.end + self.tolerance_us)

    def _check(self, t: np.ndarray) -> None:
        if t.size == 0:
            return
        lo, hi = int(t.min()), int(t.max())
        if lo < self.start - self.tolerance_us or hi > self.end + self.tolerance_us:
            bad = lo if lo < self.start - self.tolerance_us else hi
            raise PoseCoverageError(
                f"{self.name}: pose requested at {bad} µs (queries span {lo}..{hi}) but the chain "
                f"covers {self.start}..{self.end} µs (tolerance {self.tolerance_us} µs)")

    def at(self, ts) -> np.ndarray:
        """T_world_frame at int64 µs times ``ts`` (any shape) -> ts.shape + (4, 4)."""
        t = np.asarray(ts)
        if not np.issubdtype(t.dtype, np.integer):
            raise TypeError(f"{self.name}: query times must be integer microseconds, got {t.dtype}")
        t = t.astype(np.int64, copy=False)
        shape = t.shape
        t = t.ravel()
        self._check(t)
        out = np.empty((t.size, 4, 4), dtype=np.float64)
        out[:, 3, :3] = 0.0
        out[:, 3, 3] = 1.0
        if self.timestamps.size == 1:
            out[:] = self.poses[0]
            return out.reshape(shape + (4, 4))
        # chunks keep the temporaries cache-sized (memory traffic, not arithmetic, is the cost)
        for lo in range(0, t.size, _CHUNK):
            self._interpolate(t[lo:lo + _CHUNK], out[lo:lo + _CHUNK])
        return out.reshape(shape + (4, 4))

    def _interpolate(self, t: np.ndarray, out: np.ndarray) -> None:
        i = np.searchsorted(self.timestamps, t, side="right") - 1
        np.clip(i, 0, self.timestamps.size - 2, out=i)
        f = (t - self.timestamps[i]).astype(np.float64)
        g = self._seg[i]                                   # (n, 18)
        f *= g[:, 0]
        # SLERP: q = sin((1-f)w)/sin(w) q0 + sin(f w)/sin(w) q1 (linear where w ~ 0)
        w, inv_sin, lin = g[:, 1], g[:, 2], g[:, 3]
        c1 = np.sin(f * w) * inv_sin + f * lin
        c0 = np.sin((1.0 - f) * w) * inv_sin + (1.0 - f) * lin
        q = c0[:, None] * g[:, 4:8] + c1[:, None] * g[:, 8:12]
        q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
        _fill_rotation(out, q)
        out[:, :3, 3] = g[:, 12:15] + f[:, None] * g[:, 15:18]

    def relative(self, t_a, t_b) -> np.ndarray:
        """T_a_b = inv(T_world(t_a)) @ T_world(t_b): maps points in the frame at t_b into the
        frame at t_a (t_a, t_b broadcast against each other)."""
        ta, tb = np.broadcast_arrays(np.asarray(t_a), np.asarray(t_b))
        return se3_inverse(self.at(ta)) @ self.at(tb)

    def __repr__(self) -> str:
        return (f"PoseChain({self.name!r}, {len(self)} poses, {self.start}..{self.end} µs, "
                f"tolerance {self.tolerance_us} µs)")


def _fill_rotation(out: np.ndarray, q: np.ndarray) -> None:
    """Write the rotation matrices of unit quaternions q (N, 4) into out[:, :3, :3]."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    out[:, 0, 0] = 1 - 2 * (yy + zz)
    out[:, 0, 1] = 2 * (xy - wz)
    out[:, 0, 2] = 2 * (xz + wy)
    out[:, 1, 0] = 2 * (xy + wz)
    out[:, 1, 1] = 1 - 2 * (xx + zz)
    out[:, 1, 2] = 2 * (yz - wx)
    out[:, 2, 0] = 2 * (xz - wy)
    out[:, 2, 1] = 2 * (yz + wx)
    out[:, 2, 2] = 1 - 2 * (xx + yy)
