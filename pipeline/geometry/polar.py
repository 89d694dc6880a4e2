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


class _StaticGrid:
    """Everything about a Cartesian grid that does not depend on the scan's data or motion:
    pixel coordinates, the remap grids and the nearest cells (cached: the hot path)."""

    def __init__(self, resolution_m: float, width_px: int, az0: float, step: float,
                 range_resolution_m: float, n_azimuths: int):
        self.X, self.Y = cartesian_grid(resolution_m, width_px)
        self.range = np.sqrt(self.X * self.X + self.Y * self.Y)
        self.v = (_angle(self.X, self.Y) - az0) / step          # fractional azimuth row
        # remap grids: u clamped at 0 as the SDK does (the centre pixel's half bin); v + 1
        # because the polar grid gets its last row copied in front (the seam)
        self.u32 = np.maximum((self.range - range_resolution_m / 2) / range_resolution_m,
                              0.0).astype(np.float32)
        self.v32 = (self.v + 1.0).astype(np.float32)
        self.azimuth_index = np.mod(np.rint(self.v).astype(np.intp), n_azimuths)
        self.range_bin = np.floor(self.range / range_resolution_m).astype(np.intp)
        for a in vars(self).values():
            a.setflags(write=False)


@lru_cache(maxsize=16)
def _static_grid(resolution_m: float, width_px: int, az0: float, step: float,
                 range_resolution_m: float, n_azimuths: int) -> _StaticGrid:
    return _StaticGrid(resolution_m, width_px, az0, step, range_resolution_m, n_azimuths)


def _inverse_planar(azimuth_poses: np.ndarray) -> np.ndarray:
    """inv(T_target_radar(t_a)) reduced to the plane: (A, 6) rows of the rotation entries
    r00, r01, r10, r11 and the translation tx, ty."""
    P = np.asarray(azimuth_poses, dtype=np.float64)
    Rt = np.swapaxes(P[:, :2, :2], 1, 2)
    t = -np.einsum("aij,aj->ai", Rt, P[:, :2, 3])
    return np.stack([Rt[:, 0, 0], Rt[:, 0, 1], Rt[:, 1, 0], Rt[:, 1, 1], t[:, 0], t[:, 1]], axis=1)


def _compensated_polar(X: np.ndarray, Y: np.ndarray, v_static: np.ndarray, azimuths: np.ndarray,
                       step: float, azimuth_poses: np.ndarray,
                       nearest: bool) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-point search of each target pixel's polar source: (range m, fractional row v).
    ``v_static`` is the pixels' own fractional azimuth row (the first guess)."""
    A = azimuths.size
    P6 = np.ascontiguousarray(_inverse_planar(azimuth_poses).T)   # (6, A): rows gather fast
    D6 = np.diff(P6, axis=1)
    px, py = X.ravel(), Y.ravel()
    v = np.asarray(v_static, dtype=np.float64).ravel()
    for it in range(_FIXED_POINT_ITERATIONS):
        if it:
            v = (_angle(qx, qy) - azimuths[0]) / step   # fractional azimuth row of the guess
        if nearest:
            g = np.take(P6, np.mod(np.rint(v).astype(np.intp), A), axis=1)
        else:  # pose interpolated between neighbouring azimuths (held at the ends, not wrapped)
            vc = np.clip(v, 0.0, A - 1.0)
            i0 = np.minimum(vc.astype(np.intp), A - 2)
            vc -= i0                                   # fraction towards the next azimuth
            g = np.take(P6, i0, axis=1)
            g += vc * np.take(D6, i0, axis=1)
        qx = g[0] * px + g[1] * py + g[4]
        qy = g[2] * px + g[3] * py + g[5]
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

    grid = _static_grid(float(resolution_m), int(width_px), float(azimuths[0]), step,
                        float(range_resolution_m), A)
    nearest = interpolation == "nearest"
    if azimuth_poses is None:
        u, v, a, b = grid.u32, grid.v32, grid.azimuth_index, grid.range_bin
    else:
        rng, vf = _compensated_polar(grid.X, grid.Y, grid.v, azimuths, step, azimuth_poses,
                                     nearest=nearest)
        if nearest:
            a = np.mod(np.rint(vf).astype(np.intp), A)
            b = np.floor(rng / range_resolution_m).astype(np.intp)
        else:
            u = np.maximum((rng - range_resolution_m / 2) / range_resolution_m, 0.0).astype(np.float32)
            v = (vf + 1.0).astype(np.float32)

    if not nearest:
        src = polar.astype(np.float32, copy=False)
        padded = np.concatenate([src[-1:], src, src[:1]], axis=0)
        # cv2.remap needs columns < 32767 px: true for every radar (3768 bins).
        return cv2.remap(padded, u, v, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=float(fill))

    # nearest: the one cell the (compensated) pixel centre falls in, no blending
    inside = b < B
    out = np.full(b.shape, fill, dtype=polar.dtype)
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
