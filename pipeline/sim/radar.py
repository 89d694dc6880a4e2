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
Equal s_in on one ray resolve by TRUTH_PRIORITY, like the occupancy truth."""

from __future__ import annotations

import os

import cv2
import llvmlite.ir
import numba
import numpy as np
from numba.core.extending import intrinsic

from pipeline.classes import (BIKE, CONSTRUCTION, IGNORE, PEDESTRIAN, POLE, RADAR_CLASSES, TRAIN_ID,
                              VEGETATION, VEHICLE, trainid_lut)
from pipeline.sim.raycast import Intervals, candidates, cast
from pipeline.sim.route import Route
from pipeline.sim.world import World

N_AZ = 400
N_BINS = 3768
RES_M = 0.0432
AZ_STEP_US = 632                     # 400 x 632 µs = 252.8 ms per rotation (real scans span ~252 ms)
SCAN_PERIOD_US = N_AZ * AZ_STEP_US
MAX_RANGE_M = N_BINS * RES_M
BEAM_AZ_DEG = 1.8
BEAM_EL_HALF_DEG = 1.8               # half-power half-width in elevation
SUB_RAYS = np.radians(np.linspace(-0.9, 0.9, 5))
_SIGMA_AZ = np.radians(BEAM_AZ_DEG / 2.355)
SUB_WEIGHTS = np.exp(-0.5 * (SUB_RAYS / _SIGMA_AZ) ** 2)
SUB_WEIGHTS /= SUB_WEIGHTS.sum()
_SIGMA_EL = np.radians(BEAM_EL_HALF_DEG / 1.177)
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

KERNELS = os.environ.get("RSS_NUMBA", "1") != "0"     # numba kernels (else the numpy reference)
jit = numba.njit(cache=True, nogil=True, error_model="numpy")
jit_inline = numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")


def azimuth_times(t0_us: int) -> np.ndarray:
    return t0_us + np.arange(N_AZ, dtype=np.int64) * AZ_STEP_US


def encoder_values() -> np.ndarray:
    return (14 * np.arange(N_AZ) + 13).astype(np.uint16)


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
    cand = candidates(world, o[N_AZ // 2], int(t[N_AZ // 2]), MAX_RANGE_M + 1.0)
    iv = cast(world, cand, o_r[:, :2], d2.reshape(-1, 2), np.repeat(t, S), groups=16)
    return iv, o_r, slope.reshape(-1)


def _fill_truth(ray: np.ndarray, cls: np.ndarray, s_in: np.ndarray, s_out: np.ndarray,
                kernel: bool | None = None) -> np.ndarray:
    """Cells whose centre (k + 0.5) * RES_M lies in [s_in, s_out] of ray `ray` (= azimuth) take `cls`
    (a numba loop of slice fills unless kernel=False / RSS_NUMBA=0)."""
    flat = np.zeros(N_AZ * N_BINS, dtype=np.uint8)
    k0 = np.clip(np.ceil(s_in / RES_M - 0.5), 0, N_BINS).astype(np.int64)
    k1 = np.clip(np.floor(s_out / RES_M - 0.5) + 1, 0, N_BINS).astype(np.int64)
    rank = np.zeros(7, dtype=np.int64)                      # class -> overwrite order
    rank[np.array(TRUTH_PRIORITY)] = np.arange(len(TRUTH_PRIORITY))
    keep = (k1 > k0) & (cls > 0)
    order = np.argsort(rank[cls[keep]], kind="stable")      # low priority first, overwritten later
    r_, c_, a_, b_ = ray[keep][order], cls[keep][order], k0[keep][order], k1[keep][order]
    if KERNELS if kernel is None else kernel:
        _fill_runs(flat, r_ * N_BINS + a_, r_ * N_BINS + b_, c_)
        return flat.reshape(N_AZ, N_BINS)
    n = b_ - a_
    idx = np.repeat(r_ * N_BINS + a_ - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
    flat[idx] = np.repeat(c_, n)
    return flat.reshape(N_AZ, N_BINS)


@jit
def _fill_runs(flat, start, stop, value):
    """flat[start[i]:stop[i]] = value[i] in order (later runs overwrite): np.repeat's index
    list and one scatter, without building it (~5 ms -> well under 1 for the default drive)."""
    for i in range(start.shape[0]):
        flat[start[i]:stop[i]] = value[i]


def visible_truth(ray: np.ndarray, cls: np.ndarray, s_in: np.ndarray, el_gain: np.ndarray) -> np.ndarray:
    """Visible class grid uint8 (N_AZ, N_BINS) from the beam-centre intervals (ray = azimuth,
    radar class, entry distance, elevation gain): Empty before the first seen surface, its
    class for VISIBLE_DEPTH_M, IGNORE beyond; rays that see nothing are all Empty."""
    seen = (el_gain >= VISIBLE_MIN_GAIN) & (cls > 0) & (cls < len(RADAR_CLASSES))
    a, c, s = ray[seen], cls[seen], s_in[seen]
    order = np.lexsort((-_RANK[c], s, a))                     # per ray: nearest first, then priority
    a, c, s = a[order], c[order], s[order]
    first = np.r_[True, a[1:] != a[:-1]] if len(a) else np.zeros(0, bool)
    s_first = np.full(N_AZ, np.inf)
    s_first[a[first]] = s[first]
    c_first = np.zeros(N_AZ, dtype=np.uint8)
    c_first[a[first]] = c[first]
    # same cell-centre rule as _fill_truth: centre (k + 0.5) * RES_M inside [s_in, s_in + depth]
    k0 = np.clip(np.ceil(s_first / RES_M - 0.5), 0, N_BINS).astype(np.int64)
    k1 = np.clip(np.floor((s_first + VISIBLE_DEPTH_M) / RES_M - 0.5) + 1, 0, N_BINS).astype(np.int64)
    # each row is three runs: Empty, the class, hidden (np.repeat: ~0.1 ms, a masked where ~5 ms)
    vals = np.stack([np.zeros(N_AZ, np.uint8), c_first, np.full(N_AZ, IGNORE, np.uint8)], axis=1)
    runs = np.stack([k0, k1 - k0, N_BINS - k1], axis=1)
    return np.repeat(vals.ravel(), runs.ravel()).reshape(N_AZ, N_BINS)


def _elevation_gain(world: World, iv: Intervals, o_r: np.ndarray, slope: np.ndarray) -> np.ndarray:
    """exp(-0.5 (gap / sigma_el)^2) per interval: gap = angle between the object's vertical
    extent and the beam centre at its entry distance (0 when the beam centre meets it)."""
    s = np.maximum(iv.s_in, 0.5)
    zc = o_r[iv.ray, 2] + slope[iv.ray] * s
    zt, zb = world.z_top[iv.obj], world.z_bot[iv.obj]
    gap = np.where(zc < zt, zt - zc, np.where(zc > zb, zc - zb, 0.0)) / s
    return np.exp(-0.5 * (gap / _SIGMA_EL) ** 2)


def simulate_scan(world: World, route: Route, T_vr: np.ndarray, t0_us: int, rng: np.random.Generator):
    """One rotation whose row 0 is at t0_us: (timestamps, encoder, power uint8 (400, 3768),
    occupancy truth uint8, visible truth uint8), both truths from the beam-centre sub-ray."""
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
    visible = visible_truth(az[centre], cls_c, iv.s_in[centre], el_gain[centre])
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
    k = np.floor(r_rep / RES_M).astype(np.int64)
    ok = (k >= 0) & (k < N_BINS)
    falloff = 1.0 / np.maximum(r_rep[ok], 2.0) ** 2
    signal = np.bincount(az[rep][ok] * N_BINS + k[ok], weights=a_rep[ok] * falloff,
                         minlength=N_AZ * N_BINS).reshape(N_AZ, N_BINS)
    power = _to_power(signal, slope.reshape(N_AZ, S)[:, S // 2], o_r[::S, 2], rng)
    return t, encoder_values(), power, truth, visible


_PSF = np.exp(-0.5 * (np.arange(-6, 13) / 2.5) ** 2) + 0.15 * np.exp(-np.abs(np.arange(-6, 13)) / 4.0)
_R = ((np.arange(N_BINS) + 0.5) * RES_M).astype(np.float32)
_FLOOR = (6.0 - _R / 50.0).astype(np.float32)
_NEAR = (40.0 * np.exp(-_R / 1.6)).astype(np.float32)
GAIN_DB = 18.0
NOISE_SIGMA = 17.0


def _to_power(signal: np.ndarray, slope: np.ndarray, oz: np.ndarray, rng: np.random.Generator,
              kernel: bool | None = None) -> np.ndarray:
    """Linear target power -> uint8 like the real scans: range blur, speckle, weak ground
    clutter, a range-dependent noise floor with per-azimuth ripple, near-field clutter, log
    compression and quantisation. Numba kernels (unless kernel=False / RSS_NUMBA=0) do the
    blur (on the ~25 % of cells a target reaches) and the elementwise passes in two sweeps
    between numpy's transcendental functions (arctan2, exp, log10 stay numpy), in
    _to_power_reference's order of float32 / float64 operations: the same image bit for bit
    and the same random numbers, in ~1/3 of the time."""
    if not (KERNELS if kernel is None else kernel) or not _LOG10_ONE_IS_ZERO:
        return _to_power_reference(signal, slope, oz, rng)
    # ground clutter exponent; arctan2 once per distinct radar height (one on a flat route)
    uz, inv = np.unique(oz, return_inverse=True)
    ang = np.arctan2(-uz[:, None], _R64_NB[None, :])
    ex = _ground_exponent(ang, inv.reshape(-1).astype(np.int64), np.arctan(slope))
    np.exp(ex, out=ex)
    lg = _blur_ground(signal, _PSF32[0], ex, _FADE, _RM2)
    np.log10(lg, out=lg)                       # dead cells hold 1: log10 0, the reference's 0
    lo = rng.standard_normal((N_AZ, N_BINS // 4 + 2), dtype=np.float32)
    noise = cv2.resize(lo, (N_BINS + 8, N_AZ), interpolation=cv2.INTER_LINEAR)
    ripple = rng.normal(0.0, 1.5, size=N_AZ).astype(np.float32)
    return _compose(noise, ripple, _FLOOR, _NEAR, lg)


def _to_power_reference(signal: np.ndarray, slope: np.ndarray, oz: np.ndarray,
                        rng: np.random.Generator) -> np.ndarray:
    """Linear target power -> uint8 like the real scans: range blur, speckle, weak ground
    clutter, a range-dependent noise floor with per-azimuth ripple, near-field clutter, log
    compression and quantisation (the numpy reference of the kernel path, bit for bit)."""
    sig = cv2.filter2D(signal.astype(np.float32), -1, _PSF[None, :].astype(np.float32),
                       borderType=cv2.BORDER_CONSTANT)
    nb = 1200                                                  # ground clutter matters only near
    ground_ang = np.arctan2(-oz[:, None], _R[None, :nb]) - np.arctan(slope)[:, None]
    fade = np.clip((nb - np.arange(nb)) / 400.0, 0.0, 1.0).astype(np.float32)
    sig[:, :nb] += (8e-5 * np.exp(-0.5 * (ground_ang / _SIGMA_EL) ** 2) * fade / np.maximum(_R[:nb], 2.0) ** 2)
    # noise correlated over ~4 bins along range (the real range resolution is coarser than
    # the bins): drawn at 1/4 resolution and interpolated, rescaled to NOISE_SIGMA
    lo = rng.standard_normal((N_AZ, N_BINS // 4 + 2), dtype=np.float32)
    noise = cv2.resize(lo, (N_BINS + 8, N_AZ), interpolation=cv2.INTER_LINEAR)[:, 4:4 + N_BINS]
    noise *= NOISE_SIGMA * 1.25
    # log-domain speckle: the same noise, scaled, rides on the targets
    live = sig > 1e-10
    tgt = np.zeros_like(sig)
    np.log10(sig * 1e8 + 1.0, out=tgt, where=live)
    tgt *= GAIN_DB
    tgt += 0.35 * noise
    noise += _FLOOR[None, :]
    noise += rng.normal(0.0, 1.5, size=(N_AZ, 1)).astype(np.float32)
    val = np.maximum(noise, tgt)
    val += _NEAR[None, :]
    np.clip(val, 0, 255, out=val)
    return np.rint(val).astype(np.uint8)


# ---------------------------------------------------------------- numba kernels of _to_power
# Each mirrors _to_power_reference's arithmetic exactly (float32 constants where numpy works in
# float32, no fastmath, so no reassociation or contraction; the blur's fused multiply-adds are
# explicit, as cv2.filter2D's); tests compare them.
_NB_GROUND = 1200                                            # ground clutter matters only near
_PSF32 = _PSF[None, :].astype(np.float32)
_R64_NB = _R[:_NB_GROUND].astype(np.float64)
_FADE = np.clip((_NB_GROUND - np.arange(_NB_GROUND)) / 400.0, 0.0, 1.0).astype(np.float32)
_RM2 = np.maximum(_R[:_NB_GROUND], 2.0) ** 2                  # float32, like the reference
_LIVE = np.float32(1e-10)
_F32_1E8 = np.float32(1e8)
_F32_1 = np.float32(1.0)
_F32_0 = np.float32(0.0)
_F32_255 = np.float32(255.0)
_F32_NOISE = np.float32(NOISE_SIGMA * 1.25)
_F32_GAIN = np.float32(GAIN_DB)
_F32_SPECKLE = np.float32(0.35)
# the kernel path gives dead cells log10(1) and relies on it being exactly 0 (as everywhere seen)
_LOG10_ONE_IS_ZERO = not np.log10(np.ones(67, np.float32)).any()


@jit
def _ground_exponent(ang, inv, at):
    """-0.5 ((arctan2(-oz, r) - arctan(slope)) / sigma_el)^2 per (azimuth, near bin)."""
    A, B = inv.shape[0], ang.shape[1]
    out = np.empty((A, B), np.float64)
    for a in range(A):
        row = ang[inv[a]]
        for k in range(B):
            q = (row[k] - at[a]) / _SIGMA_EL
            out[a, k] = -0.5 * (q * q)
    return out


@intrinsic
def _fma32(typingctx, a, b, c):
    """a * b + c rounded once (float32), like the fused multiply-adds of cv2.filter2D."""
    sig = numba.float32(numba.float32, numba.float32, numba.float32)

    def codegen(context, builder, signature, args):
        f32 = llvmlite.ir.FloatType()
        fn = builder.module.declare_intrinsic("llvm.fma", [f32], llvmlite.ir.FunctionType(f32, [f32] * 3))
        return builder.call(fn, args)
    return sig, codegen


@jit
def _blur_ground(signal, psf, ex, fade, rm2):
    """Per row of the signal: the range blur, cv2.filter2D(signal.astype(float32), -1,
    psf[None, :], BORDER_CONSTANT) bit for bit; the ground clutter, sig[:, :nb] += 8e-5 ex
    fade / rm2 (a float64 sum rounded to float32, like numpy's mixed in-place add). Returns
    sig * 1e8 + 1 where sig > 1e-10 (live), else 1 (log10 exactly 0, what the reference's
    zeros give).

    filter2D's output k is a chain of fused multiply-adds from 0 over the taps j in order
    (input k + j - c, 0 outside the row). Here the chains of a run of outputs advance
    together, one tap at a time (SIMD over k, each chain in its order), and outputs whose
    inputs are all zero (most: ~3 % of the cells carry a target) stay 0, as their chains."""
    A, N = signal.shape
    L = psf.shape[0]
    c = L // 2
    nb = ex.shape[1]
    B = 32                                       # outputs k0..k0+31 read inputs k0..k0+31+2c:
    nbo = (N + B - 1) // B                       # blocks b, b+1 of the padded row (2c < B); runs
    nblk = nbo + 2                               # of whole blocks keep the SIMD loop whole
    xp = np.zeros(nblk * B, np.float32)          # the row, padded with the constant border
    nz = np.zeros(nblk, np.bool_)                # per block of xp: any non-zero
    out = np.empty((A, N), np.float32)
    row = np.empty(N, np.float32)
    for a in range(A):
        src = signal[a]
        for i in range(N):
            xp[c + i] = np.float32(src[i])
        for b in range(nblk):
            f = False
            for m in range(B):
                f |= xp[b * B + m] != 0
            nz[b] = f
        row[:] = 0.0
        b = 0
        while b < nbo:
            if not (nz[b] or nz[b + 1]):
                b += 1
                continue
            e = b + 1
            while e < nbo and (nz[e] or nz[e + 1]):
                e += 1
            k0, k1 = b * B, min(e * B, N)
            acc = row[k0:k1]                     # slices: non-negative indices, so SIMD
            for j in range(L):
                w = psf[j]
                x = xp[k0 + j:k1 + j]
                for k in range(acc.shape[0]):
                    acc[k] = _fma32(w, x[k], acc[k])
            b = e
        e_a = ex[a]
        for k in range(nb):
            row[k] = np.float32(np.float64(row[k]) + 8e-5 * e_a[k] * np.float64(fade[k]) / np.float64(rm2[k]))
        o = out[a]
        for k in range(N):
            s = row[k]
            o[k] = s * _F32_1E8 + _F32_1 if s > _LIVE else _F32_1
    return out


@jit
def _compose(noise, ripple, floor, near, lg):
    """uint8 power: max(noise + floor + ripple, 18 log10(..) + 0.35 noise) + near, clipped and
    rounded (lg: the log10 per cell, 0 where dead); `noise` is the resized array, columns 4..
    are the bins."""
    A = noise.shape[0]
    N = floor.shape[0]
    out = np.empty((A, N), np.uint8)
    for a in range(A):
        r = ripple[a]
        nzr = noise[a, 4:4 + N]
        g = lg[a]
        o = out[a]
        for k in range(N):
            o[k] = _power_cell(nzr[k] * _F32_NOISE, g[k], floor[k], r, near[k])
    return out


@jit_inline
def _power_cell(nz, lg, floor, ripple, near):
    t = lg * _F32_GAIN + _F32_SPECKLE * nz
    v = (nz + floor) + ripple
    v = max(v, t)
    v = min(max(v + near, _F32_0), _F32_255)
    return np.uint8(np.rint(v))
