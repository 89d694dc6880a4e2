"""The procedural town: every object is a vertical extrusion of a convex polygon (NED, ground at
z = 0, z_top < z_bottom <= 0) moving at constant velocity (0 for static objects), plus an
analytic ground (road / sidewalk / terrain from the street grid) and sky. All sensors and all
ground truth read these same primitives.

Seed 0 is the original town; every other seed also draws its own traffic and street-furniture
densities (``town_params``): more or fewer moving vehicles, cyclists, walkers, people standing,
bicycles and poles, so that a dataset of many seeds holds more of the rare classes."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.classes import TRAIN_ID
from pipeline.seeding import rng_for
from pipeline.sim.route import BLOCK_PITCH_M, Route

P = BLOCK_PITCH_M
ROAD_HALF_M = 7.0          # carriageway half width (two lanes + a parking strip each side)
SIDEWALK_M = 3.5           # sidewalk width; block interior starts ROAD_HALF_M + SIDEWALK_M from a centreline
FRONT = ROAD_HALF_M + SIDEWALK_M
MAX_VERTS = 8
T = TRAIN_ID


@dataclass
class World:
    """Arrays over K prisms; polygon k at time t (µs) is verts[k, :nv[k]] + vel[k] * (t - t0_us) / 1e6."""

    verts: np.ndarray      # (K, MAX_VERTS, 2) float64, counter-clockwise, padded with the last vertex
    nv: np.ndarray         # (K,) int
    z_top: np.ndarray      # (K,) float64, NED (negative = above ground)
    z_bot: np.ndarray      # (K,) float64
    train_id: np.ndarray   # (K,) uint8
    vel: np.ndarray        # (K, 2) m/s
    t0_us: int

    def __post_init__(self) -> None:
        self.centre = self.verts.mean(axis=1)                   # (K, 2) at t0
        self.radius = np.linalg.norm(self.verts - self.centre[:, None, :], axis=2).max(axis=1)
        E = np.roll(self.verts, -1, axis=1) - self.verts
        self.normals = np.stack([E[..., 1], -E[..., 0]], axis=-1)      # outward (CCW), 0 on padding
        self.edge_c = (self.normals * self.verts).sum(-1)               # n . v per edge at t0

    def centres_at(self, t_us: int) -> np.ndarray:
        return self.centre + self.vel * ((t_us - self.t0_us) / 1e6)

    def verts_at(self, t_us: int, idx: np.ndarray | None = None) -> np.ndarray:
        sel = slice(None) if idx is None else idx
        return self.verts[sel] + (self.vel[sel] * ((t_us - self.t0_us) / 1e6))[:, None, :]

    def to_json(self, path: Path) -> None:
        """sim/world.json: every primitive (vertices at t0, velocity, z range, trainId) and the ground rule."""
        objs = [{"id": k, "train_id": int(self.train_id[k]),
                 "polygon": np.round(self.verts[k, :self.nv[k]], 4).tolist(),
                 "z_top": round(float(self.z_top[k]), 4), "z_bottom": round(float(self.z_bot[k]), 4),
                 "velocity": np.round(self.vel[k], 4).tolist()} for k in range(len(self.nv))]
        doc = {"frame": "NED world (x north, y east, z down), metres; ground plane z = 0",
               "t0_us": int(self.t0_us),
               "motion": "polygon(t) = polygon + velocity * (t - t0_us) / 1e6",
               "ground": {"rule": "d = distance to the nearest street centreline (lines x = i*pitch, y = j*pitch): "
                                  "road if d < road_half, sidewalk if d < road_half + sidewalk, else terrain",
                          "pitch": P, "road_half": ROAD_HALF_M, "sidewalk": SIDEWALK_M,
                          "train_ids": {"road": T["road"], "sidewalk": T["sidewalk"], "terrain": T["terrain"]}},
               "objects": objs}
        path.write_text(json.dumps(doc, separators=(",", ":")))


def ground_class(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """trainId of the ground at world (x, y): road, sidewalk or terrain from the street grid."""
    dx = np.abs(x - P * np.round(x / P))
    dy = np.abs(y - P * np.round(y / P))
    d = np.minimum(dx, dy)
    out = np.full(np.shape(d), T["terrain"], dtype=np.uint8)
    out[d < FRONT] = T["sidewalk"]
    out[d < ROAD_HALF_M] = T["road"]
    return out


def _rect(c: np.ndarray, t: np.ndarray, half_len: float, half_wid: float) -> np.ndarray:
    n = np.array([-t[1], t[0]])
    pts = [c - t * half_len - n * half_wid, c + t * half_len - n * half_wid,
           c + t * half_len + n * half_wid, c - t * half_len + n * half_wid]
    return np.array(pts)


def _ngon(c: np.ndarray, r: float, n: int) -> np.ndarray:
    a = np.arange(n) * 2 * np.pi / n
    return c + r * np.stack([np.cos(a), np.sin(a)], axis=1)


class _Builder:
    def __init__(self) -> None:
        self.polys: list[np.ndarray] = []
        self.rows: list[tuple[float, float, int, float, float]] = []

    def add(self, poly: np.ndarray, height: float, cls: str, bottom: float = 0.0,
            vel: tuple[float, float] = (0.0, 0.0)) -> None:
        poly = np.asarray(poly, dtype=np.float64)
        area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
        if area2 < 0:
            poly = poly[::-1]
        self.polys.append(poly)
        self.rows.append((-(bottom + height), -bottom, T[cls], vel[0], vel[1]))

    def build(self, t0_us: int) -> World:
        K = len(self.polys)
        verts = np.zeros((K, MAX_VERTS, 2))
        nv = np.zeros(K, dtype=np.int64)
        for k, p in enumerate(self.polys):
            verts[k, :len(p)] = p
            verts[k, len(p):] = p[-1]
            nv[k] = len(p)
        rows = np.array(self.rows, dtype=np.float64).reshape(K, 5)
        return World(verts=verts, nv=nv, z_top=rows[:, 0], z_bot=rows[:, 1],
                     train_id=rows[:, 2].astype(np.uint8), vel=rows[:, 3:5].copy(), t0_us=t0_us)


def _frontages(i: int, j: int):
    """The four block edges of block (i, j): (start point, unit tangent, unit outward normal)."""
    x0, x1, y0, y1 = i * P + FRONT, (i + 1) * P - FRONT, j * P + FRONT, (j + 1) * P - FRONT
    return [(np.array([x0, y0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0])),
            (np.array([x1, y0]), np.array([0.0, 1.0]), np.array([1.0, 0.0])),
            (np.array([x0, y0]), np.array([1.0, 0.0]), np.array([0.0, -1.0])),
            (np.array([x0, y1]), np.array([1.0, 0.0]), np.array([0.0, 1.0]))]


@dataclass(frozen=True)
class TownParams:
    """Densities of one town (seed 0: the original constants)."""

    vehicles_mean: float = 3.0          # moving vehicles per street, direction and lane (Poisson)
    cyclists_mean: float = 0.8          # moving cyclists per street and direction (Poisson)
    walkers_mean: float = 4.0           # walkers per street, direction and sidewalk (Poisson)
    standing_per_s: float = 1.0         # people standing near the route: int(rate * seconds) + 4 tries
    leaning_bike_p: float = 0.35        # a bicycle leaning on a park wall / fence every 8 m
    furniture_p: tuple[float, ...] = (0.35, 0.2, 0.1, 0.1, 0.25)   # kerb slot: tree, light, sign, rack, none


def town_params(seed: int) -> TownParams:
    """Seed 0: the defaults. Others: densities drawn from rng_for(seed, "sim", "town") within
    ranges around them (vehicles 1.5-4.5, cyclists 0.6-2.5, walkers 2.5-8, standing 1-3 per s,
    leaning bicycles 0.25-0.6; kerb slots tree 0.25-0.4, light 0.15-0.3, sign 0.08-0.2, rack
    0.08-0.2, the rest empty)."""
    if seed == 0:
        return TownParams()
    rng = rng_for(seed, "sim", "town")
    veh, cyc, walk, stand, lean = (rng.uniform(1.5, 4.5), rng.uniform(0.6, 2.5), rng.uniform(2.5, 8.0),
                                   rng.uniform(1.0, 3.0), rng.uniform(0.25, 0.6))
    tree, light, sign, rack = (rng.uniform(0.25, 0.4), rng.uniform(0.15, 0.3), rng.uniform(0.08, 0.2),
                               rng.uniform(0.08, 0.2))
    furniture = (tree, light, sign, rack, 1.0 - (tree + light + sign + rack))
    return TownParams(vehicles_mean=float(veh), cyclists_mean=float(cyc), walkers_mean=float(walk),
                      standing_per_s=float(stand), leaning_bike_p=float(lean),
                      furniture_p=tuple(float(x) for x in furniture))


def _block(b: _Builder, rng: np.random.Generator, i: int, j: int, town: TownParams = TownParams()) -> None:
    L = P - 2 * FRONT
    for o, t, n in _frontages(i, j):
        at = lambda a, d: o + t * a + n * d           # noqa: E731  along a, d metres towards the road
        style = rng.random()
        # --- the frontage: a row of buildings, or a wall / fence in front of a park
        if style < 0.7:
            a = rng.uniform(0, 4)
            while a < L - 6:
                w = min(rng.uniform(8, 22), L - a)
                depth, setback, h = rng.uniform(8, 16), rng.uniform(0.5, 4), rng.uniform(5, 18)
                b.add(_rect(at(a + w / 2, -setback - depth / 2), t, w / 2, depth / 2), h, "building")
                a += w + rng.uniform(0, 5)
        else:
            cls, h, th = ("wall", rng.uniform(1.5, 2.5), 0.3) if rng.random() < 0.5 else ("fence", rng.uniform(1.2, 1.8), 0.1)
            a = 0.0
            while a < L - 2:
                w = min(rng.uniform(10, 30), L - a)
                b.add(_rect(at(a + w / 2, -th / 2), t, w / 2, th / 2), h, cls)
                for _ in range(int(w / 8)):             # bicycles leaning on it
                    if rng.random() < town.leaning_bike_p:
                        b.add(_rect(at(a + rng.uniform(1, w - 1), 0.3), t, 0.85, 0.2), 1.05, "bicycle")
                a += w + rng.uniform(1.5, 4)
            for _ in range(rng.integers(4, 10)):         # park trees behind
                c = at(rng.uniform(3, L - 3), -rng.uniform(3, 25))
                _tree(b, rng, c)
        # --- sidewalk furniture in slots along the kerb (3.0 m from the frontage)
        a = rng.uniform(2, 6)
        while a < L - 2:
            kind = rng.choice(["tree", "light", "sign", "rack", "none"], p=list(town.furniture_p))
            c = at(a, 3.0)
            if kind == "tree":
                _tree(b, rng, c)
            elif kind == "light":
                b.add(_ngon(c, 0.12, 6), rng.uniform(6, 8), "pole")
            elif kind == "sign":
                b.add(_ngon(c, 0.05, 6), 2.0, "pole")
                b.add(_rect(c, t, 0.35, 0.03), 0.7, "traffic sign", bottom=2.0)
            elif kind == "rack":
                for m in range(rng.integers(3, 6)):
                    b.add(_rect(at(a + 0.75 * m, 2.55), n, 0.85, 0.2), 1.05, "bicycle")
            a += rng.uniform(6, 12)
        # traffic lights at both block corners
        for a in (1.0, L - 1.0):
            c = at(a, 3.2)
            b.add(_ngon(c, 0.1, 6), 2.4, "pole")
            b.add(_rect(c, t, 0.2, 0.2), 1.0, "traffic light", bottom=2.4)
        # --- parked vehicles in the parking strip (centre 4.75 m from the frontage)
        a = rng.uniform(6, 10)
        while a < L - 8:
            r = rng.random()
            if r < 0.62:
                ln, wd, h, cls = rng.uniform(4.1, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.65), "car"
            elif r < 0.72:
                ln, wd, h, cls = rng.uniform(5.5, 8.0), 2.3, rng.uniform(2.4, 3.2), "truck"
            elif r < 0.74:
                ln, wd, h, cls = 11.5, 2.5, 3.1, "bus"
            else:
                a += rng.uniform(3, 8)
                continue
            if a + ln > L - 6:
                break
            b.add(_rect(at(a + ln / 2, 4.75), t, ln / 2, wd / 2), h, cls)
            a += ln + rng.uniform(0.6, 2.5)
    # interior: a few tall buildings behind the first row (far radar targets)
    for _ in range(rng.integers(1, 3)):
        c = np.array([i * P + P / 2, j * P + P / 2]) + rng.uniform(-12, 12, 2)
        ang = rng.uniform(0, np.pi)
        b.add(_rect(c, np.array([np.cos(ang), np.sin(ang)]), rng.uniform(6, 14), rng.uniform(6, 12)),
              rng.uniform(12, 30), "building")


def _tree(b: _Builder, rng: np.random.Generator, c: np.ndarray) -> None:
    trunk_h = rng.uniform(2.4, 3.2)
    b.add(_ngon(c, rng.uniform(0.15, 0.3), 6), trunk_h, "vegetation")
    b.add(_ngon(c, rng.uniform(1.3, 2.8), 8), rng.uniform(3, 7), "vegetation", bottom=trunk_h - 0.2)


def _moving(b: _Builder, rng: np.random.Generator, route: Route, t0_us: int, seconds: float,
            lo: np.ndarray, hi: np.ndarray, town: TownParams = TownParams()) -> None:
    """Traffic, cyclists and walkers on straight lines along the streets near the route; a track
    that would come within a few metres of the ego vehicle is dropped."""
    ts = t0_us + (np.arange(0, seconds + 1.0, 0.1) * 1e6).astype(np.int64)
    ego = route.xy_yaw(ts)[:, :2]
    tsec = (ts - t0_us) / 1e6
    streets = [("x", k) for k in range(int(np.floor(lo[0] / P)), int(np.ceil(hi[0] / P)) + 1)]
    streets += [("y", k) for k in range(int(np.floor(lo[1] / P)), int(np.ceil(hi[1] / P)) + 1)]

    def ok(p0: np.ndarray, v: np.ndarray, clearance: float) -> bool:
        track = p0 + v * tsec[:, None]
        return bool(np.min(np.linalg.norm(track - ego, axis=1)) > clearance)

    for axis, k in streets:
        # street along y (x = k P) or along x (y = k P); u = unit along, left normal per direction
        u = np.array([0.0, 1.0]) if axis == "x" else np.array([1.0, 0.0])
        span = (lo[1], hi[1]) if axis == "x" else (lo[0], hi[0])
        base = np.array([k * P, 0.0]) if axis == "x" else np.array([0.0, k * P])
        for direction in (1.0, -1.0):
            d = u * direction
            left = np.array([d[1], -d[0]])
            for _ in range(rng.poisson(town.vehicles_mean)):              # vehicles in the left lane
                r = rng.random()
                ln, wd, h, cls = ((4.5, 1.8, 1.5, "car") if r < 0.75 else
                                  (8.0, 2.4, 3.2, "truck") if r < 0.88 else (12.0, 2.5, 3.2, "bus"))
                p0 = base + u * rng.uniform(*span) + left * 1.75
                v = d * rng.uniform(5, 13)
                if ok(p0, v, 6.0):
                    b.add(_rect(p0, d, ln / 2, wd / 2), h, cls, vel=tuple(v))
            for _ in range(rng.poisson(town.cyclists_mean)):            # cyclists near the kerb
                p0 = base + u * rng.uniform(*span) + left * 4.0
                v = d * rng.uniform(3.5, 6.5)
                if ok(p0, v, 3.0):
                    b.add(_rect(p0, d, 0.85, 0.25), 1.0, "bicycle", vel=tuple(v))
                    b.add(_rect(p0, d, 0.3, 0.22), 0.8, "rider", bottom=1.0, vel=tuple(v))
            for side in (1.0, -1.0):                      # walkers on both sidewalks
                for _ in range(rng.poisson(town.walkers_mean)):
                    p0 = base + u * rng.uniform(*span) + left * side * (FRONT - rng.uniform(0.7, 1.4))
                    v = d * rng.uniform(1.0, 1.6)
                    if ok(p0, v, 2.5):
                        b.add(_ngon(p0, rng.uniform(0.22, 0.3), 8), rng.uniform(1.55, 1.9), "person", vel=tuple(v))
    # a few people standing still on the sidewalks near the route
    for m in range(int(town.standing_per_s * seconds) + 4):
        s_idx = rng.integers(0, len(ego))
        e = ego[s_idx]
        p = e + rng.uniform(-40, 40, 2)
        dx, dy = np.abs(p - P * np.round(p / P))
        if FRONT - 2.8 < min(dx, dy) < FRONT - 0.5 and np.min(np.linalg.norm(ego - p, axis=1)) > 3:
            b.add(_ngon(p, 0.25, 8), rng.uniform(1.6, 1.85), "person")


def build_world(route: Route, seed: int, seconds: float, reach_m: float = 190.0) -> World:
    """Blocks within `reach_m` of the route, plus moving traffic; deterministic in `seed`
    (densities: ``town_params(seed)``)."""
    town = town_params(seed)
    ts = route.t0_us + (np.arange(0, seconds + 1.0, 0.25) * 1e6).astype(np.int64)
    xy = route.xy_yaw(ts)[:, :2]
    lo, hi = xy.min(axis=0) - reach_m, xy.max(axis=0) + reach_m
    b = _Builder()
    for i in range(int(np.floor(lo[0] / P)), int(np.ceil(hi[0] / P))):
        for j in range(int(np.floor(lo[1] / P)), int(np.ceil(hi[1] / P))):
            centre = np.array([(i + 0.5) * P, (j + 0.5) * P])
            if np.min(np.linalg.norm(xy - centre, axis=1)) - P * 0.71 > reach_m:
                continue
            _block(b, rng_for(seed, "sim", "block", f"{i},{j}"), i, j, town)
    _moving(b, rng_for(seed, "sim", "moving"), route, route.t0_us, seconds, xy.min(axis=0) - 120, xy.max(axis=0) + 120,
            town)
    return b.build(route.t0_us)
