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

from .quaternion import quat_slerp, quat_to_rot, rot_to_quat
from .se3 import se3_inverse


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
        self._quats = rot_to_quat(poses[:, :3, :3])
        self._trans = poses[:, :3, 3].copy()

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
        out = np.zeros((t.size, 4, 4), dtype=np.float64)
        out[:, 3, 3] = 1.0
        if self.timestamps.size == 1:
            out[:] = self.poses[0]
            return out.reshape(shape + (4, 4))
        i = np.searchsorted(self.timestamps, t, side="right") - 1
        np.clip(i, 0, self.timestamps.size - 2, out=i)
        t0 = self.timestamps[i]
        frac = (t - t0).astype(np.float64) / (self.timestamps[i + 1] - t0).astype(np.float64)
        q = quat_slerp(self._quats[i], self._quats[i + 1], frac)
        out[:, :3, :3] = quat_to_rot(q)
        tr0 = self._trans[i]
        out[:, :3, 3] = tr0 + frac[:, None] * (self._trans[i + 1] - tr0)
        return out.reshape(shape + (4, 4))

    def relative(self, t_a, t_b) -> np.ndarray:
        """T_a_b = inv(T_world(t_a)) @ T_world(t_b): maps points in the frame at t_b into the
        frame at t_a (t_a, t_b broadcast against each other)."""
        ta, tb = np.broadcast_arrays(np.asarray(t_a), np.asarray(t_b))
        return se3_inverse(self.at(ta)) @ self.at(tb)

    def __repr__(self) -> str:
        return (f"PoseChain({self.name!r}, {len(self)} poses, {self.start}..{self.end} µs, "
                f"tolerance {self.tolerance_us} µs)")
