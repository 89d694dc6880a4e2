"""The radar's received power image: linear target power per polar cell (radar.py casts the
scan) -> uint8 like the real Navtech scans: range blur (the range PSF), speckle, weak ground
clutter seen through the Gaussian elevation beam (BEAM_EL_HALF_DEG, which radar.py's elevation
gain uses too), a range-dependent noise floor with per-azimuth ripple, near-field clutter, log
compression (GAIN_DB per decade) and quantisation. to_power runs numba kernels that give
to_power_reference's image bit for bit, with the same random numbers."""

from __future__ import annotations

import cv2
import llvmlite.ir
import numba
import numpy as np
from numba.core.extending import intrinsic

from pipeline.geometry.polar import N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M
from pipeline.numba_kernels import jit, jit_inline, use_kernels

BEAM_EL_HALF_DEG = 1.8               # half-power half-width in elevation
SIGMA_EL = np.radians(BEAM_EL_HALF_DEG / 1.177)
_PSF = np.exp(-0.5 * (np.arange(-6, 13) / 2.5) ** 2) + 0.15 * np.exp(-np.abs(np.arange(-6, 13)) / 4.0)
_R = ((np.arange(N_BINS) + 0.5) * RADAR_RESOLUTION_M).astype(np.float32)
_FLOOR = (6.0 - _R / 50.0).astype(np.float32)
_NEAR = (40.0 * np.exp(-_R / 1.6)).astype(np.float32)
GAIN_DB = 18.0
NOISE_SIGMA = 17.0


def to_power(signal: np.ndarray, slope: np.ndarray, oz: np.ndarray, rng: np.random.Generator,
              kernel: bool | None = None) -> np.ndarray:
    """Linear target power -> uint8 like the real scans: range blur, speckle, weak ground
    clutter, a range-dependent noise floor with per-azimuth ripple, near-field clutter, log
    compression and quantisation. Numba kernels (unless kernel=False / RSS_NUMBA=0) do the
    blur (on the ~25 % of cells a target reaches) and the elementwise passes in two sweeps
    between numpy's transcendental functions (arctan2, exp, log10 stay numpy), in
    to_power_reference's order of float32 / float64 operations: the same image bit for bit
    and the same random numbers, in ~1/3 of the time."""
    if not use_kernels(kernel) or not _LOG10_ONE_IS_ZERO:
        return to_power_reference(signal, slope, oz, rng)
    # ground clutter exponent; arctan2 once per distinct radar height (one on a flat route)
    uz, inv = np.unique(oz, return_inverse=True)
    ang = np.arctan2(-uz[:, None], _R64_NB[None, :])
    ex = _ground_exponent(ang, inv.reshape(-1).astype(np.int64), np.arctan(slope))
    np.exp(ex, out=ex)
    lg = _blur_ground(signal, _PSF32[0], ex, _FADE, _RM2)
    np.log10(lg, out=lg)                       # dead cells hold 1: log10 0, the reference's 0
    lo = rng.standard_normal((N_AZIMUTHS, N_BINS // 4 + 2), dtype=np.float32)
    noise = cv2.resize(lo, (N_BINS + 8, N_AZIMUTHS), interpolation=cv2.INTER_LINEAR)
    ripple = rng.normal(0.0, 1.5, size=N_AZIMUTHS).astype(np.float32)
    return _compose(noise, ripple, _FLOOR, _NEAR, lg)


def to_power_reference(signal: np.ndarray, slope: np.ndarray, oz: np.ndarray,
                        rng: np.random.Generator) -> np.ndarray:
    """Linear target power -> uint8 like the real scans: range blur, speckle, weak ground
    clutter, a range-dependent noise floor with per-azimuth ripple, near-field clutter, log
    compression and quantisation (the numpy reference of the kernel path, bit for bit)."""
    sig = cv2.filter2D(signal.astype(np.float32), -1, _PSF[None, :].astype(np.float32),
                       borderType=cv2.BORDER_CONSTANT)
    nb = 1200                                                  # ground clutter matters only near
    ground_ang = np.arctan2(-oz[:, None], _R[None, :nb]) - np.arctan(slope)[:, None]
    fade = np.clip((nb - np.arange(nb)) / 400.0, 0.0, 1.0).astype(np.float32)
    sig[:, :nb] += (8e-5 * np.exp(-0.5 * (ground_ang / SIGMA_EL) ** 2) * fade / np.maximum(_R[:nb], 2.0) ** 2)
    # noise correlated over ~4 bins along range (the real range resolution is coarser than
    # the bins): drawn at 1/4 resolution and interpolated, rescaled to NOISE_SIGMA
    lo = rng.standard_normal((N_AZIMUTHS, N_BINS // 4 + 2), dtype=np.float32)
    noise = cv2.resize(lo, (N_BINS + 8, N_AZIMUTHS), interpolation=cv2.INTER_LINEAR)[:, 4:4 + N_BINS]
    noise *= NOISE_SIGMA * 1.25
    # log-domain speckle: the same noise, scaled, rides on the targets
    live = sig > 1e-10
    tgt = np.zeros_like(sig)
    np.log10(sig * 1e8 + 1.0, out=tgt, where=live)
    tgt *= GAIN_DB
    tgt += 0.35 * noise
    noise += _FLOOR[None, :]
    noise += rng.normal(0.0, 1.5, size=(N_AZIMUTHS, 1)).astype(np.float32)
    val = np.maximum(noise, tgt)
    val += _NEAR[None, :]
    np.clip(val, 0, 255, out=val)
    return np.rint(val).astype(np.uint8)


# ---------------------------------------------------------------- numba kernels of to_power
# Each mirrors to_power_reference's arithmetic exactly (float32 constants where numpy works in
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
            q = (row[k] - at[a]) / SIGMA_EL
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
        xr = xp[c:c + N]                         # slices indexed from 0, as below: a
        for i in range(N):                       # computed index (c + i, b * B + m) may be
            xr[i] = np.float32(src[i])           # negative to numba, which kept these
        for b in range(nblk):                    # loops scalar (~1 ms a scan)
            f = False
            blk = xp[b * B:(b + 1) * B]
            for m in range(B):
                f |= blk[m] != 0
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
