"""2D (top-down) ray casting against the world's convex prisms, vectorised over (ray, object)
pairs: each ray has its own origin and time, so moving objects are seen where they are at that
instant (exact for constant velocity: the ray origin is moved into the object's frame)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sim.world import World


@dataclass
class Intervals:
    """Where ray `ray[q]` is inside object `obj[q]`: horizontal distance [s_in, s_out] (s_in >= 0)."""

    ray: np.ndarray
    obj: np.ndarray
    s_in: np.ndarray
    s_out: np.ndarray


def candidates(world: World, origin: np.ndarray, t_us: int, reach_m: float) -> np.ndarray:
    """Objects whose bounding circle at time t comes within reach_m of origin (xy)."""
    d = np.linalg.norm(world.centres_at(t_us) - origin[:2], axis=1) - world.radius
    return np.nonzero(d < reach_m)[0]


def _pairs(world: World, cand: np.ndarray, o: np.ndarray, ang: np.ndarray, t: np.ndarray,
           groups: int) -> tuple[np.ndarray, np.ndarray]:
    """(ray, object) pairs whose bearing could meet the object's bounding circle. Rays are split
    into `groups` consecutive chunks sharing a reference origin (plus a margin for its spread)."""
    R = len(o)
    rays_all, objs_all = [], []
    centre, radius = world.centre[cand], world.radius[cand]
    vel = world.vel[cand]
    speed = np.linalg.norm(vel, axis=1)
    for g in np.array_split(np.arange(R), groups):
        if len(g) == 0:
            continue
        og = o[g].mean(axis=0)
        tg = int(np.round(t[g].mean()))
        dt_span = (t[g].max() - t[g].min()) / 1e6
        margin = np.linalg.norm(o[g] - og, axis=1).max() + speed * dt_span + 0.05
        shift = vel * ((tg - world.t0_us) / 1e6)
        rel = centre + shift - og
        D = np.linalg.norm(rel, axis=1)
        beta = np.arctan2(rel[:, 1], rel[:, 0])
        full = D <= radius + margin + 1e-6
        # angular span of the vertices seen from og, widened by the origin / motion margin
        vv = world.verts[cand] + shift[:, None, :] - og
        va = np.angle(np.exp(1j * (np.arctan2(vv[..., 1], vv[..., 0]) - beta[:, None])))
        dmin = np.maximum(D - radius, 1e-6)
        widen = np.arcsin(np.clip(margin / dmin, 0, 1))
        lo = beta + va.min(axis=1) - widen
        hi = beta + va.max(axis=1) + widen
        alpha = (hi - lo) / 2
        beta = (hi + lo) / 2
        order = np.argsort(ang[g], kind="stable")
        A = ang[g][order]
        n = len(A)
        A2 = np.concatenate([A, A + 2 * np.pi])
        lo = beta - alpha
        lo = (lo + np.pi) % (2 * np.pi) - np.pi
        i0 = np.searchsorted(A2, lo, side="left")
        i1 = np.searchsorted(A2, lo + 2 * alpha, side="right")
        i0 = np.where(full, 0, i0)
        i1 = np.where(full, n, np.minimum(i1, i0 + n))
        cnt = i1 - i0
        tot = int(cnt.sum())
        if tot == 0:
            continue
        obj = np.repeat(np.arange(len(cand)), cnt)
        start = np.repeat(i0 - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)
        pos = (start + np.arange(tot)) % n
        rays_all.append(g[order[pos]])
        objs_all.append(obj)
    if not rays_all:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rays_all), np.concatenate(objs_all)


def cast(world: World, cand: np.ndarray, o: np.ndarray, d: np.ndarray, t: np.ndarray,
         groups: int = 8) -> Intervals:
    """Intervals of 2D rays (origins o (R,2), unit directions d (R,2), times t (R,) µs) inside
    the candidate objects (Cyrus-Beck clipping against each convex polygon)."""
    ang = np.arctan2(d[:, 1], d[:, 0])
    ray, ci = _pairs(world, cand, o, ang, t, groups)
    if len(ray) == 0:
        e = np.zeros(0)
        return Intervals(ray.astype(np.int64), ray.astype(np.int64), e, e)
    k = cand[ci]
    s_in, s_out, hit = clip(world, k, o[ray], d[ray], t[ray])
    return Intervals(ray[hit], k[hit], np.maximum(s_in[hit], 0.0), s_out[hit])


def clip(world: World, k: np.ndarray, o: np.ndarray, d: np.ndarray, t: np.ndarray):
    """Per row: 2D ray (o, unit d) at time t against object k's convex polygon (Cyrus-Beck).
    Returns (s_in, s_out, hit); s_in may be negative when the origin is inside."""
    N = world.normals[k]                                         # (Q, M, 2) at t0
    # ray origin in the object's frame at t0: o - vel * (t - t0)
    oo = o - world.vel[k] * ((t - world.t0_us) / 1e6)[:, None]
    denom = N[..., 0] * d[:, None, 0] + N[..., 1] * d[:, None, 1]
    numer = world.edge_c[k] - (N[..., 0] * oo[:, None, 0] + N[..., 1] * oo[:, None, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = numer / denom
    s_in = np.where(denom < 0, ratio, -np.inf).max(axis=1)
    s_out = np.where(denom > 0, ratio, np.inf).min(axis=1)
    parallel_out = ((denom == 0) & (numer < -1e-12)).any(axis=1)
    return s_in, s_out, (s_in <= s_out) & (s_out > 0) & ~parallel_out
