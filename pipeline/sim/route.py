"""The ego vehicle's path: a staircase through the town's street grid (left-hand traffic,
circular fillets at the corners), a speed profile with curvature limits, speed changes per
leg and one full stop, integrated into T_world_vehicle(t) (planar, NED, z = -camera height)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import se3_from_xyzrpy

CAMERA_HEIGHT_M = 1.3        # vehicle (= stereo camera) origin above the ground
LANE_OFFSET_M = 1.75         # ego drives this far left of the road centreline (UK)
BLOCK_PITCH_M = 100.0        # street grid spacing (world.py uses the same)
DS = 0.05                    # path sampling (m)


@dataclass
class Route:
    """Dense tables: path (s -> x, y, yaw) and time (t -> s). Times in seconds since t0_us."""

    t0_us: int
    s_path: np.ndarray
    xy_path: np.ndarray
    yaw_path: np.ndarray
    t_table: np.ndarray
    s_table: np.ndarray
    duration_s: float

    def xy_yaw(self, t_us: np.ndarray) -> np.ndarray:
        """(N, 3): x, y, yaw of the vehicle at int64 times (µs)."""
        t = (np.asarray(t_us, dtype=np.int64) - self.t0_us) / 1e6
        s = np.interp(t, self.t_table, self.s_table)
        x = np.interp(s, self.s_path, self.xy_path[:, 0])
        y = np.interp(s, self.s_path, self.xy_path[:, 1])
        yaw = np.interp(s, self.s_path, self.yaw_path)
        return np.stack([x, y, yaw], axis=-1)

    def poses(self, t_us: np.ndarray) -> np.ndarray:
        """(N, 4, 4) T_world_vehicle at int64 times (µs)."""
        xyy = self.xy_yaw(np.atleast_1d(t_us))
        v = np.zeros((len(xyy), 6))
        v[:, 0], v[:, 1], v[:, 2], v[:, 5] = xyy[:, 0], xyy[:, 1], -CAMERA_HEIGHT_M, xyy[:, 2]
        return se3_from_xyzrpy(v)

    def speed(self, t_us: np.ndarray) -> np.ndarray:
        """(N,) m/s, central difference over ±1 ms."""
        t_us = np.asarray(t_us, dtype=np.int64)
        a, b = self.xy_yaw(t_us - 1000), self.xy_yaw(t_us + 1000)
        return np.hypot(*(b[:, :2] - a[:, :2]).T) / 2e-3


def _corner_points(n_legs: int) -> tuple[np.ndarray, list[float]]:
    """Centreline waypoints of the staircase (north, east, north, ...) and each leg's top speed."""
    pts = [np.array([-60.0, 0.0]), np.array([100.0, 0.0])]
    heading_north = True
    for _ in range(n_legs - 1):
        step = np.array([0.0, BLOCK_PITCH_M]) if heading_north else np.array([BLOCK_PITCH_M, 0.0])
        pts.append(pts[-1] + step)
        heading_north = not heading_north
    tops = [14.5, 11.0, 15.0, 9.5, 13.0, 10.0]
    return np.array(pts), [tops[i % len(tops)] for i in range(n_legs)]


def _offset_polyline(pts: np.ndarray, offset: float) -> np.ndarray:
    """Shift a polyline of straight legs `offset` metres to its left (NED: left of heading h is (sin h, -cos h))."""
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    left = np.stack([d[:, 1], -d[:, 0]], axis=1)
    out = [pts[0] + left[0] * offset]
    for i in range(1, len(pts) - 1):
        # corner of two offset lines (perpendicular legs): sum of both offsets
        out.append(pts[i] + (left[i - 1] + left[i]) * offset)
    out.append(pts[-1] + left[-1] * offset)
    return np.array(out)


def _fillet_path(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[tuple[float, float]]]:
    """Dense xy samples of the polyline with circular fillets; also per-leg (s_start, s_end)."""
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pieces: list[np.ndarray] = []
    leg_ranges: list[tuple[float, float]] = []
    start = pts[0]
    s_acc = 0.0
    for i in range(len(pts) - 1):
        end = pts[i + 1]
        last = i == len(pts) - 2
        if not last:
            cross = d[i, 0] * d[i + 1, 1] - d[i, 1] * d[i + 1, 0]
            r = 12.0 if cross > 0 else 7.0      # NED: cross > 0 is a right turn (wide in the UK)
            t_in = end - d[i] * r
        else:
            t_in = end
        n = max(2, int(np.ceil(np.linalg.norm(t_in - start) / DS)) + 1)
        seg = start + (t_in - start) * np.linspace(0, 1, n)[:, None]
        pieces.append(seg[:-1])
        leg_ranges.append((s_acc, s_acc + np.linalg.norm(t_in - start)))
        s_acc += np.linalg.norm(t_in - start)
        if last:
            pieces.append(seg[-1:])
            break
        side = np.array([-d[i, 1], d[i, 0]]) * np.sign(cross)   # towards the turn centre
        centre = t_in + side * r
        a0 = np.arctan2(*(t_in - centre)[::-1])
        a1 = a0 + np.sign(cross) * np.pi / 2
        m = int(np.ceil(r * np.pi / 2 / DS)) + 1
        ang = np.linspace(a0, a1, m)
        arc = centre + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        pieces.append(arc[:-1])
        s_acc += r * np.pi / 2
        start = arc[-1]
    xy = np.concatenate(pieces)
    seglen = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seglen)])
    return xy, s, leg_ranges


def build_route(seconds: float, t0_us: int, v_start: float = 8.0) -> Route:
    """The ego route for a drive of `seconds` (plus margin), starting at `v_start` m/s; one stop
    of 3 s before the first corner."""
    n_legs = int(np.ceil((seconds + 10.0) * 15.0 / BLOCK_PITCH_M)) + 2
    corners, tops = _corner_points(n_legs)
    xy, s, legs = _fillet_path(_offset_polyline(corners, LANE_OFFSET_M))
    heading = np.unwrap(np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0])))
    # curvature-limited speed (2.5 m/s^2 lateral) and per-leg top speeds
    kappa = np.abs(np.gradient(heading, s))
    v_lim = np.minimum(15.0, np.sqrt(2.5 / np.maximum(kappa, 1e-6)))
    for (a, b), top in zip(legs, tops):
        v_lim[(s >= a) & (s < b)] = np.minimum(v_lim[(s >= a) & (s < b)], top)
    i_stop = int(np.searchsorted(s, legs[0][1] - 6.0))
    v_lim[i_stop] = 0.0
    v = v_lim.copy()
    v[0] = min(v_start, v_lim[0])
    acc, dec = 1.6, 2.2
    for i in range(1, len(s)):                                  # acceleration limit
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * acc * (s[i] - s[i - 1])))
    for i in range(len(s) - 2, -1, -1):                         # braking limit
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * dec * (s[i + 1] - s[i])))
    v = np.maximum(v, 0.0)
    dt = 2.0 * np.diff(s) / np.maximum(v[:-1] + v[1:], 1e-3)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    dwell = 3.0
    t[i_stop + 1:] += dwell
    t_table = np.insert(t, i_stop + 1, t[i_stop] + dwell)
    s_table = np.insert(s, i_stop + 1, s[i_stop])
    if t_table[-1] < seconds + 2.0:
        raise RuntimeError("route too short for the requested drive")  # pragma: no cover
    return Route(t0_us=t0_us, s_path=s, xy_path=xy, yaw_path=heading, t_table=t_table,
                 s_table=s_table, duration_s=float(seconds))
