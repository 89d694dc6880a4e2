"""Radar polar grid <-> Cartesian images, with the dataset SDK's conventions.

Polar grid: row = azimuth (0 = forward, clockwise seen from above, i.e. towards +y), column =
range bin k centred at (k + 0.5) * range_resolution_m.
Cartesian image: ``coords = linspace(-R, R, W)`` with R = (W/2 - 0.5)*res for even W and
(W//2)*res for odd W; ``Y, X = meshgrid(coords, -coords)``: row 0 is +x (ahead), columns grow
with +y (right), the sensor sits at the centre pixel.

Sampling (as the SDK's ``radar_polar_to_cartesian``): u = (range - rres/2) / rres,
v = (angle - az[0]) / (az[1] - az[0]); bilinear with cv2.remap, the last and first azimuth rows
copied around the grid so the seam interpolates. ``interpolation="nearest"`` (label grids)
takes the polar cell the pixel centre falls in: bin floor(range / rres), the nearest azimuth,
no blending across azimuths.

Motion compensation: ``azimuth_poses`` (A, 4, 4) = T_target_radar(t_a) moves the radar frame at
azimuth a's own time into the target frame. For each target pixel p we look for the cell
(a, r) whose point, moved by T_target_radar(t_a), lands on p: start from p's own angle, map p
back through inv(T(a)) (pose interpolated between neighbouring azimuths), recompute the angle,
three fixed-point iterations; planar (x, y) only, z ignored.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

RADAR_RESOLUTION_M = 0.0432   # metres per range bin (the SDK's value)
N_AZIMUTHS = 400
N_BINS = 3768
ENCODER_SIZE = 5600           # encoder ticks per revolution
TWO_PI = 2.0 * np.pi
_FIXED_POINT_ITERATIONS = 3


def cartesian_grid(resolution_m: float, width_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y) metres in the sensor frame of each Cartesian pixel centre, both (W, W) float64."""
    width_px = int(width_px)
    if width_px < 1 or resolution_m <= 0:
        raise ValueError(f"cartesian_grid: need width_px >= 1 and resolution_m > 0, "
                         f"got {width_px}, {resolution_m}")
    if width_px % 2 == 0:
        R = (width_px / 2 - 0.5) * resolution_m
    else:
        R = (width_px // 2) * resolution_m
    coords = np.linspace(-R, R, width_px)
    Y, X = np.meshgrid(coords, -coords)
    return X, Y


def _azimuth_step(azimuths: np.ndarray) -> float:
    if azimuths.ndim != 1 or azimuths.size < 2:
        raise ValueError(f"azimuths must be 1-D with at least 2 entries, got shape {azimuths.shape}")
    step = float(azimuths[1] - azimuths[0])
    if step <= 0:
        raise ValueError("azimuths must increase")
    return step


def _angle(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    a = np.arctan2(y, x)
    return np.where(a < 0, a + TWO_PI, a)


@lru_cache(maxsize=16)
def _static_maps(resolution_m: float, width_px: int, az0: float, step: float,
                 range_resolution_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cached (u, v) float32 remap grids (v already shifted by the wrapped row) and the pixel
    range in metres, for the no-motion case (the hot path)."""
    X, Y = cartesian_grid(resolution_m, width_px)
    rng = np.sqrt(X * X + Y * Y)
    u = ((rng - range_resolution_m / 2) / range_resolution_m).astype(np.float32)
    v = ((_angle(X, Y) - az0) / step + 1.0).astype(np.float32)
    for a in (u, v, rng):
        a.setflags(write=False)
    return u, v, rng


def _inverse_planar(azimuth_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """inv(T_target_radar(t_a)) reduced to the plane: rotation (A, 2, 2), translation (A, 2)."""
    P = np.asarray(azimuth_poses, dtype=np.float64)
    R = P[:, :2, :2]
    Rt = np.swapaxes(R, 1, 2)
    t = -np.einsum("aij,aj->ai", Rt, P[:, :2, 3])
    return Rt, t


def _compensated_polar(X: np.ndarray, Y: np.ndarray, azimuths: np.ndarray, step: float,
                       azimuth_poses: np.ndarray, nearest: bool) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-point search of each target pixel's polar source: (range m, fractional row v)."""
    A = azimuths.size
    Rt, tr = _inverse_planar(azimuth_poses)
    px, py = X.ravel(), Y.ravel()
    qx, qy = px, py
    for _ in range(_FIXED_POINT_ITERATIONS):
        v = (_angle(qx, qy) - azimuths[0]) / step   # fractional azimuth index of the guess
        if nearest:
            i0 = np.mod(np.rint(v).astype(np.int64), A)
            R, t = Rt[i0], tr[i0]
        else:  # pose interpolated between neighbouring azimuths (not across the seam)
            vc = np.clip(v, 0.0, A - 1.0)
            i0 = np.minimum(np.floor(vc).astype(np.int64), A - 2)
            f = (vc - i0)[:, None]
            R = Rt[i0] + f[:, :, None] * (Rt[i0 + 1] - Rt[i0])
            t = tr[i0] + f * (tr[i0 + 1] - tr[i0])
        qx = R[:, 0, 0] * px + R[:, 0, 1] * py + t[:, 0]
        qy = R[:, 1, 0] * px + R[:, 1, 1] * py + t[:, 1]
    v = (_angle(qx, qy) - azimuths[0]) / step
    rng = np.sqrt(qx * qx + qy * qy)
    return rng.reshape(X.shape), v.reshape(X.shape)


def polar_to_cartesian(polar: np.ndarray, azimuths: np.ndarray, resolution_m: float,
                       width_px: int, *, azimuth_poses: np.ndarray | None = None,
                       interpolation: str = "linear",
                       range_resolution_m: float = RADAR_RESOLUTION_M,
                       fill: float = 0) -> np.ndarray:
    """Resample a polar grid (A, B) onto the (W, W) Cartesian grid.

    linear: bilinear, float32 output in the input's units. nearest: the input dtype, each pixel
    takes exactly one polar cell's value. Pixels beyond the last range bin get ``fill``.
    """
    polar = np.asarray(polar)
    azimuths = np.asarray(azimuths, dtype=np.float64)
    if polar.ndim != 2 or polar.shape[0] != azimuths.size:
        raise ValueError(f"polar_to_cartesian: polar {polar.shape} does not match "
                         f"{azimuths.size} azimuths")
    if interpolation not in ("linear", "nearest"):
        raise ValueError(f"interpolation must be 'linear' or 'nearest', got {interpolation!r}")
    step = _azimuth_step(azimuths)
    A, B = polar.shape
    if azimuth_poses is not None:
        azimuth_poses = np.asarray(azimuth_poses, dtype=np.float64)
        if azimuth_poses.shape != (A, 4, 4):
            raise ValueError(f"azimuth_poses must be ({A}, 4, 4), got {azimuth_poses.shape}")

    if interpolation == "linear":
        if azimuth_poses is None:
            u, v, _ = _static_maps(float(resolution_m), int(width_px), float(azimuths[0]), step,
                                   float(range_resolution_m))
        else:
            X, Y = cartesian_grid(resolution_m, width_px)
            rng, vf = _compensated_polar(X, Y, azimuths, step, azimuth_poses, nearest=False)
            u = ((rng - range_resolution_m / 2) / range_resolution_m).astype(np.float32)
            v = (vf + 1.0).astype(np.float32)
        src = polar.astype(np.float32, copy=False)
        padded = np.concatenate([src[-1:], src, src[:1]], axis=0)
        # cv2.remap needs columns < 32767 px: true for every radar (3768 bins).
        u_clamped = np.maximum(u, 0.0)  # the SDK clamps the centre pixel's half bin
        out = cv2.remap(padded, u_clamped, v, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=float(fill))
        return out

    # nearest: the cell the (compensated) pixel centre falls in
    if azimuth_poses is None:
        _, vs, rng = _static_maps(float(resolution_m), int(width_px), float(azimuths[0]), step,
                                  float(range_resolution_m))
        v = vs - 1.0
    else:
        X, Y = cartesian_grid(resolution_m, width_px)
        rng, v = _compensated_polar(X, Y, azimuths, step, azimuth_poses, nearest=True)
    a = np.mod(np.rint(v).astype(np.int64), A)
    b = np.floor(rng / range_resolution_m).astype(np.int64)
    inside = b < B
    out = np.full(rng.shape, fill, dtype=polar.dtype)
    out[inside] = polar[a[inside], b[inside]]
    return out


def points_to_polar(points_radar: np.ndarray, azimuths: np.ndarray, *,
                    n_bins: int = N_BINS,
                    range_resolution_m: float = RADAR_RESOLUTION_M) -> tuple[np.ndarray, np.ndarray]:
    """Polar cell of each point (N, 3) in the radar frame (z ignored).

    Returns (azimuth_index, range_bin) int64 (N,): the nearest azimuth (wrapping at 2π) and
    bin floor(range / range_resolution_m); both -1 where the range is beyond the last bin.
    """
    p = np.asarray(points_radar, dtype=np.float64)
    azimuths = np.asarray(azimuths, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"points_to_polar wants points (N, 3), got shape {p.shape}")
    A = azimuths.size
    ang = _angle(p[:, 0], p[:, 1])
    # nearest azimuth with wrap-around: search in the azimuths extended by one on each side
    ext = np.concatenate([[azimuths[-1] - TWO_PI], azimuths, [azimuths[0] + TWO_PI]])
    j = np.clip(np.searchsorted(ext, ang), 1, ext.size - 1)
    left_closer = (ang - ext[j - 1]) <= (ext[j] - ang)
    k = np.where(left_closer, j - 1, j) - 1          # index into azimuths, may be -1 or A
    az_idx = np.mod(k, A)
    rb = np.floor(np.hypot(p[:, 0], p[:, 1]) / range_resolution_m).astype(np.int64)
    bad = rb >= n_bins
    rb[bad] = -1
    az_idx = np.where(bad, -1, az_idx)
    return az_idx.astype(np.int64), rb
