"""2D (top-down) ray casting against the world's convex prisms, vectorised over (ray, object)
pairs: each ray has its own origin and time, so moving objects are seen where they are at that
instant (exact for constant velocity: the ray origin is moved into the object's frame).

Speed: numba kernels (``RSS_NUMBA=0`` runs the numpy references ``_pairs_reference`` and
``clip_reference``). The Cyrus-Beck clip (``clip_one``) uses only the reference's adds,
multiplies, divisions and comparisons in its order: the same intervals bit for bit. The pair
search skips, per ray group, the objects whose window bound misses the group's bearings, and
takes the vertex span from the two extreme vertices; its windows equal the reference's but for
the last bits of atan2 (libm against numpy's SIMD), far inside the >= 0.05 m margin, so the same
pairs in the same order hit (tests compare the intervals with the reference on random and
radar-like rays). Radar scan (default drive): pairs 25.6 -> 2.4 ms, clip 15.5 -> 2.2 ms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.numba_kernels import KERNELS, jit, jit_inline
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
    if KERNELS:
        return _candidates_kernel(world.centre, world.vel, world.radius, (t_us - world.t0_us) / 1e6,
                                  float(origin[0]), float(origin[1]), float(reach_m))
    d = np.linalg.norm(world.centres_at(t_us) - origin[:2], axis=1) - world.radius
    return np.nonzero(d < reach_m)[0]


def _pairs(world: World, cand: np.ndarray, o: np.ndarray, ang: np.ndarray, t: np.ndarray,
           groups: int) -> tuple[np.ndarray, np.ndarray]:
    """(ray, object) pairs whose bearing could meet the object's bounding circle. Rays are split
    into `groups` consecutive chunks sharing a reference origin (plus a margin for its spread).
    Pairs come group by group, object by object, rays in bearing order from the window's start."""
    if not KERNELS:
        return _pairs_reference(world, cand, o, ang, t, groups)
    R = len(o)
    sizes = np.array([len(g) for g in np.array_split(np.arange(R), groups)], np.int64)
    bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return _pairs_kernel(world.centre, world.radius, world.vel, world.verts, np.ascontiguousarray(cand, np.int64),
                         np.ascontiguousarray(o, np.float64), np.ascontiguousarray(ang, np.float64),
                         np.ascontiguousarray(t, np.int64), world.t0_us, bounds)


def _pairs_reference(world: World, cand: np.ndarray, o: np.ndarray, ang: np.ndarray, t: np.ndarray,
                     groups: int) -> tuple[np.ndarray, np.ndarray]:
    """``_pairs`` in numpy, one group at a time (the reference; ``RSS_NUMBA=0``)."""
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
    if KERNELS:
        return Intervals(*_cast_clip_kernel(world.normals, world.edge_c, world.vel, world.t0_us, k, ray,
                                            np.ascontiguousarray(o, np.float64),
                                            np.ascontiguousarray(d, np.float64),
                                            np.ascontiguousarray(t, np.int64)))
    s_in, s_out, hit = clip_reference(world, k, o[ray], d[ray], t[ray])
    return Intervals(ray[hit], k[hit], np.maximum(s_in[hit], 0.0), s_out[hit])


def clip(world: World, k: np.ndarray, o: np.ndarray, d: np.ndarray, t: np.ndarray):
    """Per row: 2D ray (o, unit d) at time t against object k's convex polygon (Cyrus-Beck).
    Returns (s_in, s_out, hit); s_in may be negative when the origin is inside."""
    if not KERNELS:
        return clip_reference(world, k, o, d, t)
    return clip_kernel(world.normals, world.edge_c, world.vel, world.t0_us, np.ascontiguousarray(k, np.int64),
                       np.ascontiguousarray(o, np.float64), np.ascontiguousarray(d, np.float64),
                       np.ascontiguousarray(np.broadcast_to(t, (len(k),)), np.int64))


def clip_reference(world: World, k: np.ndarray, o: np.ndarray, d: np.ndarray, t: np.ndarray):
    """``clip`` in numpy (the reference the kernel must equal)."""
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


# ------------------------------------------------------------------ numba kernels
@jit_inline
def clip_one(normals, edge_c, vel, t0_us, k, ox, oy, dx, dy, t_us):
    """One row of ``clip_reference``: (s_in, s_out, hit), the same operations in the same order."""
    dts = (t_us - t0_us) / 1e6
    oox = ox - vel[k, 0] * dts
    ooy = oy - vel[k, 1] * dts
    s_in, s_out = -np.inf, np.inf
    parallel_out = False
    for m in range(normals.shape[1]):
        nx, ny = normals[k, m, 0], normals[k, m, 1]
        denom = nx * dx + ny * dy
        numer = edge_c[k, m] - (nx * oox + ny * ooy)
        if denom < 0.0:
            r = numer / denom
            if r > s_in:
                s_in = r
        elif denom > 0.0:
            r = numer / denom
            if r < s_out:
                s_out = r
        elif denom == 0.0 and numer < -1e-12:
            parallel_out = True
    return s_in, s_out, (s_in <= s_out) and (s_out > 0.0) and not parallel_out


@jit
def _candidates_kernel(centre, vel, radius, dts, ox, oy, reach):
    """``candidates``' numpy expression per object (centres_at, then the norm as sqrt(x x + y y))."""
    out = np.empty(centre.shape[0], np.int64)
    n = 0
    for k in range(centre.shape[0]):
        dx = (centre[k, 0] + vel[k, 0] * dts) - ox
        dy = (centre[k, 1] + vel[k, 1] * dts) - oy
        if np.sqrt(dx * dx + dy * dy) - radius[k] < reach:
            out[n] = k
            n += 1
    return out[:n].copy()


@jit
def clip_kernel(normals, edge_c, vel, t0_us, k, o, d, t):
    """``clip_reference`` row by row."""
    Q = k.shape[0]
    s_in = np.empty(Q)
    s_out = np.empty(Q)
    hit = np.empty(Q, np.bool_)
    for q in range(Q):
        s_in[q], s_out[q], hit[q] = clip_one(normals, edge_c, vel, t0_us, k[q], o[q, 0], o[q, 1],
                                             d[q, 0], d[q, 1], t[q])
    return s_in, s_out, hit


@jit
def _cast_clip_kernel(normals, edge_c, vel, t0_us, k, ray, o, d, t):
    """cast's clip and hit selection: (ray, obj, max(s_in, 0), s_out) of the pairs that hit."""
    Q = k.shape[0]
    r_out = np.empty(Q, np.int64)
    k_out = np.empty(Q, np.int64)
    si_out = np.empty(Q)
    so_out = np.empty(Q)
    n = 0
    for q in range(Q):
        r = ray[q]
        s_in, s_out, hit = clip_one(normals, edge_c, vel, t0_us, k[q], o[r, 0], o[r, 1], d[r, 0], d[r, 1], t[r])
        if hit:
            r_out[n] = r
            k_out[n] = k[q]
            si_out[n] = s_in if s_in > 0.0 else 0.0
            so_out[n] = s_out
            n += 1
    return r_out[:n].copy(), k_out[:n].copy(), si_out[:n].copy(), so_out[:n].copy()


@jit_inline
def _search_left(a, v):
    """np.searchsorted(a, v, side="left") for sorted a (numba's allocates per call)."""
    lo, hi = 0, a.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@jit_inline
def _search_right(a, v):
    """np.searchsorted(a, v, side="right") for sorted a."""
    lo, hi = 0, a.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] <= v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@jit_inline
def _group_origin(o, t, g0, g1):
    """Rays g0..g1-1: mean origin (ogx, ogy), mean time tg (µs), time span (s), and the
    farthest origin's distance from the mean."""
    n = g1 - g0
    sx = 0.0
    sy = 0.0
    st = 0.0
    tmin, tmax = t[g0], t[g0]
    for r in range(g0, g1):
        sx += o[r, 0]
        sy += o[r, 1]
        st += t[r]
        tmin = min(tmin, t[r])
        tmax = max(tmax, t[r])
    ogx, ogy = sx / n, sy / n
    tg = np.int64(np.round(st / n))
    dt_span = (tmax - tmin) / 1e6
    spread = 0.0
    for r in range(g0, g1):
        ex, ey = o[r, 0] - ogx, o[r, 1] - ogy
        spread = max(spread, np.sqrt(ex * ex + ey * ey))
    return ogx, ogy, tg, dt_span, spread


@jit_inline
def _group_bearings(ang, g0, g1, orders):
    """The group's bearings sorted twice round (A2, 2n entries; orders[g0 + j] = the ray of
    A2[j]) and the arc holding them all, the circle less its widest gap: (A2, mid, half)."""
    n = g1 - g0
    two_pi = 2.0 * np.pi
    order = np.argsort(ang[g0:g1], kind="mergesort")
    A2 = np.empty(2 * n)
    for j in range(n):
        A2[j] = ang[g0 + order[j]]
        A2[n + j] = A2[j] + two_pi
        orders[g0 + j] = g0 + order[j]
    gap, a_start = A2[n] - A2[n - 1], A2[0]
    for j in range(n - 1):
        if A2[j + 1] - A2[j] > gap:
            gap, a_start = A2[j + 1] - A2[j], A2[j + 1]
    arc_half = (two_pi - gap) / 2
    return A2, a_start + arc_half, arc_half


@jit_inline
def _extreme_vertices(verts, k, shx, shy, ogx, ogy, relx, rely):
    """(cross, dot) with rel of object k's two extreme vertices (shifted by (shx, shy), seen
    from (ogx, ogy)), picked by a pseudo-angle relative to rel (monotone on (-pi, pi])."""
    p_lo, p_hi = 3.0, -3.0
    c_lo = d_lo = c_hi = d_hi = 0.0
    for m in range(verts.shape[1]):
        px = verts[k, m, 0] + shx - ogx
        py = verts[k, m, 1] + shy - ogy
        cr = relx * py - rely * px
        dt = relx * px + rely * py
        den = abs(cr) + abs(dt)
        q = cr / den if den > 0.0 else 0.0
        if dt < 0.0:
            q = (2.0 - q) if cr >= 0.0 else (-2.0 - q)
        if q < p_lo:
            p_lo, c_lo, d_lo = q, cr, dt
        if q > p_hi:
            p_hi, c_hi, d_hi = q, cr, dt
    return c_lo, d_lo, c_hi, d_hi


@jit_inline
def _gather_pairs(i0s, cnts, orders, bounds):
    """(rays, objs): per group g and object c, cnts[g, c] rays from sorted position i0s[g, c]."""
    G, C = cnts.shape
    tot = 0
    for gi in range(G):
        for c in range(C):
            tot += cnts[gi, c]
    rays = np.empty(tot, np.int64)
    objs = np.empty(tot, np.int64)
    w = 0
    for gi in range(G):
        g0 = bounds[gi]
        n = bounds[gi + 1] - g0
        for c in range(C):
            i0 = i0s[gi, c]
            for j in range(cnts[gi, c]):
                rays[w] = orders[g0 + (i0 + j) % n]
                objs[w] = c
                w += 1
    return rays, objs


@jit
def _pairs_kernel(centre, radius, vel, verts, cand, o, ang, t, t0_us, bounds):
    """``_pairs_reference`` per (group, object). The vertex span is the bearing of the two
    extreme vertices relative to the object centre (picked by a monotone pseudo-angle, then
    one atan2 each) instead of the angle of every vertex wrapped through exp(1j x): the same
    windows but for the last bits (libm's atan2 against numpy's), and the windows are widened
    by at least 0.05 m of margin, so a ray that meets the object is inside both."""
    C = cand.shape[0]
    G = bounds.shape[0] - 1
    two_pi = 2.0 * np.pi
    i0s = np.zeros((G, C), np.int64)
    cnts = np.zeros((G, C), np.int64)
    orders = np.empty(o.shape[0], np.int64)
    for gi in range(G):
        g0, g1 = bounds[gi], bounds[gi + 1]
        n = g1 - g0
        if n == 0:
            continue
        ogx, ogy, tg, dt_span, spread = _group_origin(o, t, g0, g1)
        A2, arc_mid, arc_half = _group_bearings(ang, g0, g1, orders)
        dts = (tg - t0_us) / 1e6
        for c in range(C):
            k = cand[c]
            vx, vy = vel[k, 0], vel[k, 1]
            margin = spread + np.sqrt(vx * vx + vy * vy) * dt_span + 0.05
            shx, shy = vx * dts, vy * dts
            relx = centre[k, 0] + shx - ogx
            rely = centre[k, 1] + shy - ogy
            D = np.sqrt(relx * relx + rely * rely)
            if D <= radius[k] + margin + 1e-6:
                i0s[gi, c] = 0
                cnts[gi, c] = n
                continue
            beta = np.arctan2(rely, relx)
            dmin = max(D - radius[k], 1e-6)
            ratio = min(max(margin / dmin, 0.0), 1.0)
            # no bearing of the group within the window's bound (vertices lie within the bounding
            # circle; asin(x) <= x pi / 2): no pairs, as the window below would find none
            off = abs((beta - arc_mid + np.pi) % two_pi - np.pi)
            if off > arc_half + (min(radius[k] / D, 1.0) + ratio) * (np.pi / 2) + 1e-6:
                continue
            c_lo, d_lo, c_hi, d_hi = _extreme_vertices(verts, k, shx, shy, ogx, ogy, relx, rely)
            widen = np.arcsin(ratio)
            lo = beta + np.arctan2(c_lo, d_lo) - widen
            hi = beta + np.arctan2(c_hi, d_hi) + widen
            alpha = (hi - lo) / 2
            mid = (hi + lo) / 2
            lo = mid - alpha
            lo = (lo + np.pi) % two_pi - np.pi
            i0 = _search_left(A2, lo)
            i1 = _search_right(A2, lo + 2 * alpha)
            i0s[gi, c] = i0
            cnts[gi, c] = min(i1, i0 + n) - i0
    return _gather_pairs(i0s, cnts, orders, bounds)
