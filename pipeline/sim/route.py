"""The ego vehicle's path through the town's street grid (left-hand traffic, circular fillets at
the corners), a speed profile with curvature limits, speed changes per leg and full stops,
integrated into T_world_vehicle(t) (planar, NED, z = -camera height).

Seed 0 drives the original staircase (north, east, north, ...; fixed top speeds, one 3 s stop
before the first corner, 8 m/s at the start). Every other seed drives its own route
(``town_plan``): a seeded self-avoiding walk on the 100 m grid (left and right turns, legs of 1-3
blocks, never through an intersection twice, so never back onto a street already driven),
seeded per-leg top speeds, start speed and zero, one or two stops at seeded places."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import se3_from_xyzrpy
from pipeline.seeding import rng_for

CAMERA_HEIGHT_M = 1.3        # vehicle (= stereo camera) origin above the ground
LANE_OFFSET_M = 1.75         # ego drives this far left of the road centreline (UK)
BLOCK_PITCH_M = 100.0        # street grid spacing (world.py uses the same)
DS = 0.05                    # path sampling (m)
GRID_REACH_BLOCKS = 25       # seeded routes stay within this many blocks of their first intersection
LAT_ACC, ACC, DEC = 2.5, 1.6, 2.2   # m/s^2: curvature limit, acceleration, braking
V_MAX = 15.0
LEG_BLOCKS_WEIGHT = {1: 0.5, 2: 0.35, 3: 0.15}   # seeded routes: blocks between turns
WALK_BUDGET, ROUTE_ATTEMPTS = 20_000, 16     # search steps per attempt, attempts per seed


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
    turns: str = ""                                   # "L"/"R" per corner, in order
    stops: tuple[tuple[float, float], ...] = ()       # (s along the path in m, dwell in s) per stop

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


def turn_letters(pts: np.ndarray) -> str:
    """"L"/"R" per interior point of a polyline (NED: a positive cross product is a right turn)."""
    d = np.diff(pts, axis=0)
    cross = d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]
    return "".join("R" if c > 0 else "L" for c in cross)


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


@dataclass(frozen=True)
class TownPlan:
    """A seeded route: centreline corner points (the start point, then grid nodes), per-leg top
    speeds, the turn letters, the start speed and how many stops to place (0, 1 or 2)."""

    corners: np.ndarray
    tops: list[float]
    turns: str
    v_start: float
    n_stops: int


_DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))     # N, E, S, W in grid steps (NED: x north, y east)


def town_plan(seed: int, need_m: float) -> TownPlan:
    """The legs of seed's route, at least `need_m` long along the centreline: a self-avoiding
    walk on the grid nodes (depth-first search over rng-ordered (turn, blocks) options, backing
    up from dead ends), within GRID_REACH_BLOCKS of its first intersection; the start lies
    25-80 m before that intersection, heading in a seeded direction. The street behind the start
    counts as driven, so no leg comes back along it. A walk that traps itself (long drives:
    about 1 in 20 for 1200 s) is redrawn from the next attempt's rng."""
    for attempt in range(ROUTE_ATTEMPTS):
        keys = ("sim", "route") if attempt == 0 else ("sim", "route", f"attempt {attempt}")
        plan = _walk(rng_for(seed, *keys), need_m)
        if plan is not None:
            return plan
    raise RuntimeError(f"seed {seed}: no self-avoiding route of {need_m:.0f} m within "
                       f"{GRID_REACH_BLOCKS} blocks")  # pragma: no cover


def _walk(rng: np.random.Generator, need_m: float) -> TownPlan | None:
    """One attempt of town_plan; None when the search gives up (WALK_BUDGET steps)."""
    d0 = int(rng.integers(0, 4))
    back = float(np.round(rng.uniform(25.0, 80.0), 1))
    v_start = float(np.round(rng.uniform(3.0, 12.0), 1))
    n_stops = int(rng.choice(3, p=[0.25, 0.45, 0.3]))
    first_blocks = int(rng.integers(1, 4))
    dx, dy = _DIRS[d0]
    first = [(k * dx, k * dy) for k in range(first_blocks + 1)]
    visited = {(-dx, -dy), *first}
    ends: list[tuple[int, int]] = [first[-1]]     # node at the end of each leg
    heads: list[int] = [d0]                       # heading of each leg
    leg_nodes: list[list[tuple[int, int]]] = []   # nodes each turned leg added (to undo)
    turns: list[str] = []
    length = back + first_blocks * BLOCK_PITCH_M

    opts = [(t, n) for t in "LR" for n in (1, 2, 3)]
    weight = np.array([LEG_BLOCKS_WEIGHT[n] for _, n in opts])

    def options() -> list[tuple[str, int]]:
        """All six (turn, blocks) options in a weighted random order (the last is tried first)."""
        key = rng.random(len(opts)) ** (1.0 / weight)
        return [opts[k] for k in np.argsort(key)]

    stack = [options()]
    budget = WALK_BUDGET
    while length < need_m:
        budget -= 1
        if budget < 0 or (len(stack) == 1 and not stack[0]):
            return None
        if not stack[-1]:                          # dead end: undo the last turned leg
            stack.pop()
            undone = leg_nodes.pop()
            visited.difference_update(undone)
            length -= len(undone) * BLOCK_PITCH_M
            ends.pop()
            heads.pop()
            turns.pop()
            continue
        turn, blocks = stack[-1].pop()
        h = (heads[-1] + (1 if turn == "R" else -1)) % 4     # NED: north -> east is a right turn
        sx, sy = _DIRS[h]
        here = ends[-1]
        nodes = [(here[0] + sx * k, here[1] + sy * k) for k in range(1, blocks + 1)]
        if any(n in visited or max(abs(n[0]), abs(n[1])) > GRID_REACH_BLOCKS for n in nodes):
            continue
        visited.update(nodes)
        leg_nodes.append(nodes)
        ends.append(nodes[-1])
        heads.append(h)
        turns.append(turn)
        length += blocks * BLOCK_PITCH_M
        stack.append(options())
    start = -np.array([dx, dy], float) * back
    pts = np.array([start] + [np.array(n, float) * BLOCK_PITCH_M for n in ends])
    tops = [float(x) for x in np.round(rng.uniform(8.5, 15.0, len(pts) - 1) * 2) / 2]
    return TownPlan(corners=pts, tops=tops, turns="".join(turns), v_start=v_start, n_stops=n_stops)


def _speed_time(s: np.ndarray, heading: np.ndarray, legs: list[tuple[float, float]], tops: list[float],
                v_start: float, stops: list[tuple[int, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speed limits (curvature, per-leg tops, zero at each stop index), the acceleration- and
    braking-limited speed v(s), and the time table with each stop's dwell inserted."""
    kappa = np.abs(np.gradient(heading, s))
    v_lim = np.minimum(V_MAX, np.sqrt(LAT_ACC / np.maximum(kappa, 1e-6)))
    for (a, b), top in zip(legs, tops):
        v_lim[(s >= a) & (s < b)] = np.minimum(v_lim[(s >= a) & (s < b)], top)
    for i_stop, _ in stops:
        v_lim[i_stop] = 0.0
    v = v_lim.copy()
    v[0] = min(v_start, v_lim[0])
    acc, dec = ACC, DEC
    for i in range(1, len(s)):                                  # acceleration limit
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * acc * (s[i] - s[i - 1])))
    for i in range(len(s) - 2, -1, -1):                         # braking limit
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * dec * (s[i + 1] - s[i])))
    v = np.maximum(v, 0.0)
    dt = 2.0 * np.diff(s) / np.maximum(v[:-1] + v[1:], 1e-3)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    t_table, s_table = t, s
    for i_stop, dwell in sorted(stops, reverse=True):           # later stops first: indices stay valid
        t_table[i_stop + 1:] += dwell
        t_table = np.insert(t_table, i_stop + 1, t_table[i_stop] + dwell)
        s_table = np.insert(s_table, i_stop + 1, s_table[i_stop])
    return v, t_table, s_table


def build_route(seconds: float, t0_us: int, v_start: float = 8.0, seed: int = 0) -> Route:
    """The ego route for a drive of `seconds` (plus margin). Seed 0: the staircase, starting at
    `v_start` m/s, one stop of 3 s before the first corner. Other seeds: ``town_plan(seed)``
    (its own start speed; `v_start` is ignored) and its stops placed by ``_place_stops``."""
    need_m = (seconds + 10.0) * V_MAX
    if seed == 0:
        n_legs = int(np.ceil(need_m / BLOCK_PITCH_M)) + 2
        corners, tops = _corner_points(n_legs)
    else:
        plan = town_plan(seed, need_m + 2 * BLOCK_PITCH_M)
        corners, tops, v_start = plan.corners, plan.tops, plan.v_start
    turns = turn_letters(corners)
    xy, s, legs = _fillet_path(_offset_polyline(corners, LANE_OFFSET_M))
    heading = np.unwrap(np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0])))
    if seed == 0:
        stops = [(int(np.searchsorted(s, legs[0][1] - 6.0)), 3.0)]
    else:
        _, t_free, _ = _speed_time(s, heading, legs, tops, v_start, [])
        s_cover = float(np.interp(seconds, t_free, s))
        stops = _place_stops(rng_for(seed, "sim", "stops"), plan.n_stops, s, legs, s_cover)
    _, t_table, s_table = _speed_time(s, heading, legs, tops, v_start, stops)
    if t_table[-1] < seconds + 2.0:
        raise RuntimeError("route too short for the requested drive")  # pragma: no cover
    return Route(t0_us=t0_us, s_path=s, xy_path=xy, yaw_path=heading, t_table=t_table,
                 s_table=s_table, duration_s=float(seconds), turns=turns,
                 stops=tuple((float(s[i]), float(d)) for i, d in stops))


def _place_stops(rng: np.random.Generator, n: int, s: np.ndarray, legs: list[tuple[float, float]],
                 s_cover: float) -> list[tuple[int, float]]:
    """Up to `n` stops (path index, dwell 1.5-4.5 s) within the first 70 % of the distance the
    drive would cover without stopping: each at the stop line 6 m before a corner (as seed 0's)
    or at a mid-block crossing on a straight part; stops at least 30 m apart, none in the
    first 25 m."""
    lo, hi = 25.0, 0.7 * s_cover
    corner_lines = [b - 6.0 for a, b in legs[:-1] if lo <= b - 6.0 <= hi]
    straight = [(max(a + 8.0, lo), min(b - 8.0, hi)) for a, b in legs]
    straight = [(a, b) for a, b in straight if b > a]
    out: list[float] = []
    for _ in range(n):
        kind, u, dwell = rng.random(), rng.random(), float(np.round(rng.uniform(1.5, 4.5), 1))
        if kind < 0.6 and corner_lines:
            pos = corner_lines[int(u * len(corner_lines))]
        elif straight:
            total = sum(b - a for a, b in straight)
            x = u * total
            pos = straight[-1][1]
            for a, b in straight:
                if x <= b - a:
                    pos = a + x
                    break
                x -= b - a
        else:
            continue
        if all(abs(pos - q) >= 30.0 for q, _ in out):
            out.append((pos, dwell))
    return sorted((int(np.searchsorted(s, pos)), dwell) for pos, dwell in out)
