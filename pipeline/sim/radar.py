"""Navtech CTS350-X model: 400 azimuths per rotation, each cast from the radar pose at its own
time (so motion distortion is real), a 1.8° beam sampled by 5 sub-rays, a Gaussian elevation
beam (objects below or above it fade out), per-class reflectivity and transmission (vegetation
attenuates per metre, so what is behind a tree still shows faintly), range fall-off, speckle, a
range-dependent noise floor, bright near-field clutter, quantisation to uint8. Also the true
polar class grid: per cell, the radar class of the object whose footprint contains the cell
centre on the beam-centre ray at that azimuth's own time and pose (occupancy, any height, not
only the first surface), else Empty; overlapping footprints resolve by TRUTH_PRIORITY.

And the *visible* polar class grid (sim/radar_visible/<ts>.png), on the same beam-centre ray:
an object is *seen* where the radar beam meets it (elevation gain exp(-0.5 (gap / sigma_el)^2),
the echo's own gain, >= VISIBLE_MIN_GAIN = 0.01) and it has a radar class (1..6). Cells whose
centre lies in front of the first seen surface s_in are Empty, cells with centre in [s_in,
s_in + VISIBLE_DEPTH_M (1.0 m)] take that object's class, every cell beyond is 255 (hidden).
The first seen object ends visibility whatever its transmission (poles, fences, trees, people
let some energy through, but what lies behind them is not labelled as visible). Objects below
or above the beam neither label nor block. A ray that sees nothing is Empty to the last bin.
Equal s_in on one ray resolve by TRUTH_PRIORITY, like the occupancy truth.

And the *beam-width* visible grid (sim/radar_visible_beam/<ts>.png), over all 5 sub-rays of
the 1.8° beam, since the echo integrates them all (a wall at grazing incidence echoes over
metres of range in front of where the beam centre meets it): per sub-ray the visible rule above
(Empty before its first seen surface, that class for VISIBLE_DEPTH_M, hidden beyond); per
azimuth cell the class of a sub-ray that sees an object there (several: the sub-ray of the
highest SUB_WEIGHTS, equal weights by TRUTH_PRIORITY), else Empty if any sub-ray is Empty
there, else 255."""

from __future__ import annotations

import numpy as np

from pipeline.classes import (BIKE, CONSTRUCTION, EMPTY, IGNORE, PEDESTRIAN, POLE, RADAR_CLASSES, TRAIN_ID,
                              VEGETATION, VEHICLE, trainid_lut)
from pipeline.geometry.polar import N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M
from pipeline.numba_kernels import jit, use_kernels
from pipeline.sim.radar_power import SIGMA_EL, to_power
from pipeline.sim.raycast import Intervals, candidates, cast
from pipeline.sim.route import Route
from pipeline.sim.world import World

AZ_STEP_US = 632                     # 400 x 632 µs = 252.8 ms per rotation (real scans span ~252 ms)
SCAN_PERIOD_US = N_AZIMUTHS * AZ_STEP_US
MAX_RANGE_M = N_BINS * RADAR_RESOLUTION_M
BEAM_AZ_DEG = 1.8
SUB_RAYS = np.radians(np.linspace(-0.9, 0.9, 5))
_SIGMA_AZ = np.radians(BEAM_AZ_DEG / 2.355)
SUB_WEIGHTS = np.exp(-0.5 * (SUB_RAYS / _SIGMA_AZ) ** 2)
SUB_WEIGHTS /= SUB_WEIGHTS.sum()
VEG_ATTENUATION_PER_M = 0.3

# reflectivity (linear, relative) and transmission per trainId
_RHO = np.zeros(256)
_TAU = np.ones(256)
for _name, (_r, _t) in {"building": (1.0, 0.0), "wall": (0.8, 0.0), "fence": (0.35, 0.5),
                        "pole": (0.3, 0.8), "traffic light": (0.35, 0.8), "traffic sign": (0.5, 0.6),
                        "vegetation": (0.12, 0.5), "person": (0.06, 0.5), "rider": (0.08, 0.6),
                        "car": (0.9, 0.03), "truck": (1.1, 0.02), "bus": (1.1, 0.02),
                        "bicycle": (0.12, 0.7)}.items():
    _RHO[TRAIN_ID[_name]], _TAU[TRAIN_ID[_name]] = _r, _t
_TO_RADAR = trainid_lut()
# overlapping footprints: the later class in this order wins a truth cell
TRUTH_PRIORITY = (VEGETATION, CONSTRUCTION, POLE, VEHICLE, BIKE, PEDESTRIAN)
_RANK = np.zeros(256, dtype=np.int64)                # radar class -> TRUTH_PRIORITY position
_RANK[np.array(TRUTH_PRIORITY)] = np.arange(len(TRUTH_PRIORITY))
# visible truth: how deep behind the first seen surface cells carry its class, about the extent
# of an echo in range (the range PSF spans 19 bins, 0.8 m; vegetation scatters through its
# depth); cells beyond are hidden (255)
VISIBLE_DEPTH_M = 1.0
# an object is seen when its elevation gain reaches 0.01 (-20 dB, at most ~3 sigma_el = 4.6 deg
# off the beam centre), where its echo is 36 uint8 levels (GAIN_DB per decade) below on-beam.
# The radar sits 1.85 m up with its beam tilted ~2.9 deg upwards, so cars and people 8-50 m away
# are met by the beam's lower flank: a 1.6 m car at 18 m has gain 0.06 and its echo still
# clears 60. Measured on the small drive: of the nearest objects whose echo clears the noise
# (p99 of the max over 10 bins of an empty scan: 56) by 5 levels, 91 % have gain >= 0.01 (76 %
# >= 0.1), and 94 % of the nearest objects with gain >= 0.01 clear it (97 % at 0.1). 0.01 makes
# the truth say "seen" where the radar image shows the object, which is what it is for.
VISIBLE_MIN_GAIN = 0.01



def azimuth_times(t0_us: int) -> np.ndarray:
    return t0_us + np.arange(N_AZIMUTHS, dtype=np.int64) * AZ_STEP_US


def encoder_values() -> np.ndarray:
    return (14 * np.arange(N_AZIMUTHS) + 13).astype(np.uint16)


def _beam_rays(route: Route, T_vr: np.ndarray, t: np.ndarray, offsets: np.ndarray):
    """Per (azimuth, sub-ray): world origin (3,), 2D unit direction, beam-centre slope dz/ds."""
    T_wr = route.poses(t) @ T_vr                                   # (A,4,4)
    ang = (encoder_values() / 5600.0 * 2 * np.pi)[:, None] + offsets[None, :]
    d_r = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=-1)   # (A,S,3)
    d_w = np.einsum("aij,asj->asi", T_wr[:, :3, :3], d_r)
    hor = np.linalg.norm(d_w[..., :2], axis=-1)
    return T_wr[:, :3, 3], d_w[..., :2] / hor[..., None], d_w[..., 2] / hor


def _cast_scan(world: World, route: Route, T_vr: np.ndarray, t: np.ndarray, offsets: np.ndarray):
    o, d2, slope = _beam_rays(route, T_vr, t, offsets)
    S = len(offsets)
    o_r = np.repeat(o, S, axis=0)
    cand = candidates(world, o[N_AZIMUTHS // 2], int(t[N_AZIMUTHS // 2]), MAX_RANGE_M + 1.0)
    iv = cast(world, cand, o_r[:, :2], d2.reshape(-1, 2), np.repeat(t, S), groups=16)
    return iv, o_r, slope.reshape(-1)


def _fill_truth(ray: np.ndarray, cls: np.ndarray, s_in: np.ndarray, s_out: np.ndarray,
                kernel: bool | None = None) -> np.ndarray:
    """Cells whose centre (k + 0.5) * RADAR_RESOLUTION_M lies in [s_in, s_out] of ray `ray` (= azimuth) take `cls`
    (a numba loop of slice fills unless kernel=False / RSS_NUMBA=0)."""
    flat = np.zeros(N_AZIMUTHS * N_BINS, dtype=np.uint8)
    k0 = np.clip(np.ceil(s_in / RADAR_RESOLUTION_M - 0.5), 0, N_BINS).astype(np.int64)
    k1 = np.clip(np.floor(s_out / RADAR_RESOLUTION_M - 0.5) + 1, 0, N_BINS).astype(np.int64)
    rank = np.zeros(7, dtype=np.int64)                      # class -> overwrite order
    rank[np.array(TRUTH_PRIORITY)] = np.arange(len(TRUTH_PRIORITY))
    keep = (k1 > k0) & (cls > 0)
    order = np.argsort(rank[cls[keep]], kind="stable")      # low priority first, overwritten later
    r_, c_, a_, b_ = ray[keep][order], cls[keep][order], k0[keep][order], k1[keep][order]
    if use_kernels(kernel):
        _fill_runs(flat, r_ * N_BINS + a_, r_ * N_BINS + b_, c_)
        return flat.reshape(N_AZIMUTHS, N_BINS)
    n = b_ - a_
    idx = np.repeat(r_ * N_BINS + a_ - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
    flat[idx] = np.repeat(c_, n)
    return flat.reshape(N_AZIMUTHS, N_BINS)


@jit
def _fill_runs(flat, start, stop, value):
    """flat[start[i]:stop[i]] = value[i] in order (later runs overwrite): np.repeat's index
    list and one scatter, without building it (~5 ms -> well under 1 for the default drive)."""
    for i in range(start.shape[0]):
        flat[start[i]:stop[i]] = value[i]


def _first_seen_runs(ray: np.ndarray, cls: np.ndarray, s_in: np.ndarray, el_gain: np.ndarray,
                     n_rays: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per ray: the bins k0 (first cell of the first seen object; N_BINS if none), k1 (first
    cell beyond VISIBLE_DEPTH_M behind it) and its class (0 if none): each visible row is the
    three runs Empty [0, k0), class [k0, k1), hidden [k1, N_BINS)."""
    seen = (el_gain >= VISIBLE_MIN_GAIN) & (cls > 0) & (cls < len(RADAR_CLASSES))
    a, c, s = ray[seen], cls[seen], s_in[seen]
    order = np.lexsort((-_RANK[c], s, a))                     # per ray: nearest first, then priority
    a, c, s = a[order], c[order], s[order]
    first = np.r_[True, a[1:] != a[:-1]] if len(a) else np.zeros(0, bool)
    s_first = np.full(n_rays, np.inf)
    s_first[a[first]] = s[first]
    c_first = np.zeros(n_rays, dtype=np.uint8)
    c_first[a[first]] = c[first]
    # same cell-centre rule as _fill_truth: centre (k + 0.5) * RADAR_RESOLUTION_M inside [s_in, s_in + depth]
    k0 = np.clip(np.ceil(s_first / RADAR_RESOLUTION_M - 0.5), 0, N_BINS).astype(np.int64)
    k1 = np.clip(np.floor((s_first + VISIBLE_DEPTH_M) / RADAR_RESOLUTION_M - 0.5) + 1, 0, N_BINS).astype(np.int64)
    return k0, k1, c_first


def _rows_from_runs(k0: np.ndarray, k1: np.ndarray, c_first: np.ndarray) -> np.ndarray:
    """The visible rows uint8 (len(k0), N_BINS) of _first_seen_runs' runs (np.repeat: ~0.1 ms,
    a masked where ~5 ms)."""
    n = len(k0)
    vals = np.stack([np.zeros(n, np.uint8), c_first, np.full(n, IGNORE, np.uint8)], axis=1)
    runs = np.stack([k0, k1 - k0, N_BINS - k1], axis=1)
    return np.repeat(vals.ravel(), runs.ravel()).reshape(n, N_BINS)


def visible_truth(ray: np.ndarray, cls: np.ndarray, s_in: np.ndarray, el_gain: np.ndarray,
                  n_rays: int = N_AZIMUTHS) -> np.ndarray:
    """Visible class grid uint8 (n_rays, N_BINS) from intervals (ray in [0, n_rays): the azimuth
    for the beam-centre intervals, azimuth * S + sub-ray for all sub-rays; radar class, entry
    distance, elevation gain): Empty before the first seen surface, its class for
    VISIBLE_DEPTH_M, IGNORE beyond; rays that see nothing are all Empty."""
    return _rows_from_runs(*_first_seen_runs(ray, cls, s_in, el_gain, n_rays))


def _beam_keys() -> np.ndarray:
    """(S, 256) uint8: per sub-ray, the precedence of a visible value (0 hidden < 1 Empty <
    objects, by sub-ray weight, then TRUTH_PRIORITY), so the max over sub-rays picks the rule's
    value."""
    w_rank = np.unique(np.round(SUB_WEIGHTS, 12), return_inverse=True)[1].reshape(-1)
    keys = np.zeros((len(SUB_WEIGHTS), 256), np.uint8)
    keys[:, EMPTY] = 1
    for c in TRUTH_PRIORITY:
        keys[:, c] = 2 + w_rank * len(TRUTH_PRIORITY) + _RANK[c]
    return keys


_BEAM_KEYS = _beam_keys()
_BEAM_VALUE = np.full(256, IGNORE, np.uint8)                  # precedence key -> visible value
_BEAM_VALUE[1] = EMPTY
_BEAM_VALUE[_BEAM_KEYS[:, list(TRUTH_PRIORITY)].ravel()] = np.tile(TRUTH_PRIORITY, len(SUB_WEIGHTS))


def sub_ray_truths(ray: np.ndarray, cls: np.ndarray, s_in: np.ndarray, el_gain: np.ndarray) -> np.ndarray:
    """visible_truth of each sub-ray, uint8 (N_AZIMUTHS, S, N_BINS), from the intervals of all
    sub-rays (ray = azimuth * S + sub-ray); [:, S // 2] is the beam-centre visible truth."""
    S = len(SUB_WEIGHTS)
    return visible_truth(ray, cls, s_in, el_gain, n_rays=N_AZIMUTHS * S).reshape(N_AZIMUTHS, S, N_BINS)


def combine_sub_rays(per_sub: np.ndarray, kernel: bool | None = None) -> np.ndarray:
    """Beam-width visible grid uint8 (N_AZIMUTHS, N_BINS) from ``sub_ray_truths``: per cell the
    object class of the highest-weight sub-ray that sees one (equal weights: TRUTH_PRIORITY),
    else Empty where any sub-ray is Empty, else IGNORE (a numba loop unless kernel=False /
    RSS_NUMBA=0)."""
    if use_kernels(kernel):
        return _combine_sub_rays(per_sub, _BEAM_KEYS, _BEAM_VALUE)
    best = np.take(_BEAM_KEYS[0], per_sub[:, 0])
    for j in range(1, per_sub.shape[1]):
        np.maximum(best, np.take(_BEAM_KEYS[j], per_sub[:, j]), out=best)
    return np.take(_BEAM_VALUE, best)


def visible_beam_truth(ray: np.ndarray, cls: np.ndarray, s_in: np.ndarray, el_gain: np.ndarray,
                       kernel: bool | None = None) -> np.ndarray:
    """Beam-width visible grid uint8 (N_AZIMUTHS, N_BINS) from the intervals of all sub-rays
    (ray = azimuth * S + sub-ray): ``combine_sub_rays`` of ``sub_ray_truths``."""
    return combine_sub_rays(sub_ray_truths(ray, cls, s_in, el_gain), kernel)


@jit
def _combine_sub_rays(per_sub, keys, value):
    """value[max over sub-rays j of keys[j, per_sub[a, j, k]]] per cell (a, k): one pass instead
    of numpy's five table look-ups (~15 ms -> a few for the default drive)."""
    A, S, B = per_sub.shape
    out = np.empty((A, B), np.uint8)
    best = np.empty(B, np.uint8)
    for a in range(A):
        kj = keys[0]
        for k in range(B):
            best[k] = kj[per_sub[a, 0, k]]
        for j in range(1, S):
            kj = keys[j]
            for k in range(B):
                best[k] = max(best[k], kj[per_sub[a, j, k]])
        for k in range(B):
            out[a, k] = value[best[k]]
    return out


def visible_truths(ray: np.ndarray, cls: np.ndarray, s_in: np.ndarray, el_gain: np.ndarray,
                   kernel: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(beam-centre visible grid, beam-width visible grid), both uint8 (N_AZIMUTHS, N_BINS),
    from the intervals of all sub-rays (ray = azimuth * S + sub-ray): sub_ray_truths' centre
    row and combine_sub_rays of it. The kernel (unless kernel=False / RSS_NUMBA=0) combines
    the sub-rays' runs, constant between their 2 S ends, instead of 5 full grids (~13 ms -> ~1)."""
    S = len(SUB_WEIGHTS)
    if not use_kernels(kernel):
        per_sub = sub_ray_truths(ray, cls, s_in, el_gain)
        return np.ascontiguousarray(per_sub[:, S // 2]), combine_sub_rays(per_sub, kernel)
    k0, k1, c = (x.reshape(N_AZIMUTHS, S) for x in _first_seen_runs(ray, cls, s_in, el_gain, N_AZIMUTHS * S))
    visible = _rows_from_runs(k0[:, S // 2], k1[:, S // 2], c[:, S // 2])
    beam = np.empty((N_AZIMUTHS, N_BINS), np.uint8)
    _combine_runs(k0, k1, c, _BEAM_KEYS, _BEAM_VALUE, beam)
    return visible, beam


@jit
def _combine_runs(k0, k1, cls, keys, value, out):
    """combine_sub_rays of the sub-rays' three-run rows (Empty [0, k0), cls [k0, k1), hidden
    [k1, B) per (azimuth, sub-ray)): between consecutive run ends every sub-ray's value is
    constant, so each such segment is one look-up and one fill."""
    A, S = k0.shape
    B = out.shape[1]
    ends = np.empty(2 * S + 2, np.int64)
    for a in range(A):
        m = 0
        ends[m] = 0
        m += 1
        for j in range(S):
            ends[m] = k0[a, j]
            ends[m + 1] = k1[a, j]
            m += 2
        ends[m] = B
        m += 1
        e = np.sort(ends[:m])
        for q in range(m - 1):
            lo, hi = e[q], e[q + 1]
            if hi <= lo:
                continue
            best = 0
            for j in range(S):
                v = 0 if lo < k0[a, j] else (cls[a, j] if lo < k1[a, j] else IGNORE)
                best = max(best, keys[j, v])
            out[a, lo:hi] = value[best]


def _elevation_gain(world: World, iv: Intervals, o_r: np.ndarray, slope: np.ndarray) -> np.ndarray:
    """exp(-0.5 (gap / sigma_el)^2) per interval: gap = angle between the object's vertical
    extent and the beam centre at its entry distance (0 when the beam centre meets it)."""
    s = np.maximum(iv.s_in, 0.5)
    zc = o_r[iv.ray, 2] + slope[iv.ray] * s
    zt, zb = world.z_top[iv.obj], world.z_bot[iv.obj]
    gap = np.where(zc < zt, zt - zc, np.where(zc > zb, zc - zb, 0.0)) / s
    return np.exp(-0.5 * (gap / SIGMA_EL) ** 2)


def simulate_scan(world: World, route: Route, T_vr: np.ndarray, t0_us: int, rng: np.random.Generator):
    """One rotation whose row 0 is at t0_us: (timestamps, encoder, power uint8 (400, 3768),
    occupancy truth uint8, visible truth uint8, beam-width visible truth uint8), the first two
    truths from the beam-centre sub-ray, the last from all sub-rays."""
    t = azimuth_times(t0_us)
    S = len(SUB_RAYS)
    iv, o_r, slope = _cast_scan(world, route, T_vr, t, SUB_RAYS)
    tid = world.train_id[iv.obj]
    az = iv.ray // S
    sub = iv.ray % S

    # truth from the beam-centre sub-ray
    centre = sub == S // 2
    cls_c = _TO_RADAR[tid[centre]]
    truth = _fill_truth(az[centre], cls_c, iv.s_in[centre], iv.s_out[centre])

    # elevation gain of each object: angular gap between its vertical extent and the beam centre
    el_gain = _elevation_gain(world, iv, o_r, slope)
    visible, visible_beam = visible_truths(iv.ray, _TO_RADAR[tid], iv.s_in, el_gain)
    gain = el_gain + 0.002
    gain = np.minimum(gain, 1.0)
    veg = tid == TRAIN_ID["vegetation"]
    tau = np.where(veg, np.exp(-VEG_ATTENUATION_PER_M * (iv.s_out - iv.s_in)), _TAU[tid])
    tau_eff = np.clip(1.0 - gain * (1.0 - tau), 1e-6, 1.0)
    # incident energy: product of the transmissions of the objects met earlier on the same ray
    order = np.lexsort((iv.s_in, iv.ray))
    ray_o = iv.ray[order]
    logt = np.log(tau_eff[order])
    cs = np.cumsum(logt)
    first = np.r_[True, ray_o[1:] != ray_o[:-1]]
    base = np.maximum.accumulate(np.where(first, np.arange(len(cs)), 0))
    excl = cs - logt - (cs[base] - logt[base])
    incident = np.empty_like(excl)
    incident[order] = np.exp(excl)

    amp = incident * gain * _RHO[tid] * SUB_WEIGHTS[sub]
    # solid objects return at their first face; vegetation scatters through its depth
    n_vol = np.where(veg, np.clip(np.ceil((iv.s_out - iv.s_in) / 0.3), 1, 40), 1).astype(np.int64)
    rep = np.repeat(np.arange(len(amp)), n_vol)
    step = np.arange(len(rep)) - np.repeat(np.cumsum(n_vol) - n_vol, n_vol)
    depth = step * 0.3
    r_rep = iv.s_in[rep] + depth
    a_rep = amp[rep] * np.where(veg[rep], np.exp(-VEG_ATTENUATION_PER_M * depth) * 0.5, 1.0)
    k = np.floor(r_rep / RADAR_RESOLUTION_M).astype(np.int64)
    ok = (k >= 0) & (k < N_BINS)
    falloff = 1.0 / np.maximum(r_rep[ok], 2.0) ** 2
    signal = np.bincount(az[rep][ok] * N_BINS + k[ok], weights=a_rep[ok] * falloff,
                         minlength=N_AZIMUTHS * N_BINS).reshape(N_AZIMUTHS, N_BINS)
    power = to_power(signal, slope.reshape(N_AZIMUTHS, S)[:, S // 2], o_r[::S, 2], rng)
    return t, encoder_values(), power, truth, visible, visible_beam
