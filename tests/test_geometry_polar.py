"""Polar <-> Cartesian radar grids: the SDK's orientation, seam wrap, nearest sampling,
points_to_polar, and per-azimuth motion compensation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.geometry import se3_from_xyzrpy, se3_inverse, transform_points
from pipeline.geometry.polar import (ENCODER_SIZE, N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M,
                                     PolarResampler, cartesian_grid, points_to_polar,
                                     polar_to_cartesian)
from pipeline.geometry.polar.grid import static_grid

AZ = (13 + 14 * np.arange(N_AZIMUTHS)) / ENCODER_SIZE * 2 * np.pi   # the real encoder values


def pixel_of(x, y, res, width):
    X, _ = cartesian_grid(res, width)
    R = X[0, 0]
    return (R - x) / res, (y + R) / res          # (row, col) as floats


def test_cartesian_grid_is_the_sdks():
    X, Y = cartesian_grid(0.25, 501)                         # odd: R = (W//2) * res
    assert X.shape == Y.shape == (501, 501)
    assert X[0, 250] == pytest.approx(62.5) and Y[0, 250] == pytest.approx(0.0)   # row 0 ahead
    assert X[250, 250] == pytest.approx(0.0) and Y[250, 250] == pytest.approx(0.0)  # centre
    assert Y[250, -1] == pytest.approx(62.5)                 # columns grow to the right (+y)
    X, Y = cartesian_grid(0.5, 320)                          # even: R = (W/2 - 0.5) * res
    assert X[0, 0] == pytest.approx(79.75) and Y[0, 0] == pytest.approx(-79.75)
    np.testing.assert_allclose(np.diff(Y[0]), 0.5)


@pytest.mark.parametrize("index,direction", [(0, "ahead"), (N_AZIMUTHS // 4, "right"),
                                             (N_AZIMUTHS // 2, "behind"), (3 * N_AZIMUTHS // 4, "left")])
def test_single_reflector_lands_where_it_should(index, direction):
    res, width = 0.25, 401
    polar = np.zeros((N_AZIMUTHS, N_BINS), np.uint8)
    k = 400                                               # 17.3 m
    polar[index, k - 4:k + 5] = 255       # 9 bins (0.39 m) thick: pixels are 5.8 bins apart
    img = polar_to_cartesian(polar, AZ, res, width)
    r = (k + 0.5) * RADAR_RESOLUTION_M
    rows, cols = np.nonzero(img)
    w = img[rows, cols]
    row, col = (rows * w).sum() / w.sum(), (cols * w).sum() / w.sum()
    c = width // 2
    er, ec = pixel_of(r * np.cos(AZ[index]), r * np.sin(AZ[index]), res, width)
    assert abs(row - er) < 1 and abs(col - ec) < 1
    dist = np.hypot(row - c, col - c) * res
    assert dist == pytest.approx(r, abs=res)
    if direction == "ahead":
        assert row < c - 60 and abs(col - c) < 2
    elif direction == "right":
        assert col > c + 60 and abs(row - c) < 2
    elif direction == "behind":
        assert row > c + 60 and abs(col - c) < 2
    else:
        assert col < c - 60 and abs(row - c) < 2


def test_seam_interpolates_between_last_and_first_azimuth():
    polar = np.zeros((N_AZIMUTHS, N_BINS), np.float32)
    polar[0] = 100.0
    polar[-1] = 200.0
    res, width = 0.5, 201
    img = polar_to_cartesian(polar, AZ, res, width)
    X, Y = cartesian_grid(res, width)
    ahead = img[:95, width // 2]                           # straight ahead: angle 0
    step = AZ[1] - AZ[0]
    f = (0.0 - (AZ[-1] - 2 * np.pi)) / step                # position of angle 0 between 399 and 0
    np.testing.assert_allclose(ahead[5:], 200 * (1 - f) + 100 * f, rtol=1e-4)


def test_linear_output_is_cached_and_deterministic():
    rng = np.random.default_rng(0)
    polar = rng.integers(0, 255, (N_AZIMUTHS, N_BINS), dtype=np.uint8)
    static_grid.cache_clear()
    a = polar_to_cartesian(polar, AZ, 0.5, 320)
    b = polar_to_cartesian(polar, AZ, 0.5, 320)
    info = static_grid.cache_info()
    assert info.hits >= 1 and info.misses == 1
    assert a.dtype == np.float32 and a.shape == (320, 320)
    np.testing.assert_array_equal(a, b)


def test_nearest_matches_points_to_polar_and_never_blends():
    rng = np.random.default_rng(1)
    labels = rng.integers(0, 7, (N_AZIMUTHS, N_BINS), dtype=np.uint8)
    res, width = 0.3, 300
    img = polar_to_cartesian(labels, AZ, res, width, interpolation="nearest", fill=255)
    assert img.dtype == np.uint8
    X, Y = cartesian_grid(res, width)
    a, b = points_to_polar(np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1), AZ)
    inside = b >= 0
    expect = np.full(X.size, 255, np.uint8)
    expect[inside] = labels[a[inside], b[inside]]
    np.testing.assert_array_equal(img.ravel(), expect)


def test_points_to_polar_bins_and_wrap():
    r = np.array([0.01, 10.0, 50.0, N_BINS * RADAR_RESOLUTION_M + 0.01])
    ang = np.array([AZ[5], AZ[-1] + 0.6 * (2 * np.pi / 400), AZ[0] - 0.4 * (2 * np.pi / 400), 0.0])
    pts = np.stack([r * np.cos(ang), r * np.sin(ang), np.ones(4)], 1)
    a, b = points_to_polar(pts, AZ)
    assert a.tolist()[:3] == [5, 0, 0] and a[3] == -1
    assert b.tolist() == [0, int(10.0 / RADAR_RESOLUTION_M), int(50.0 / RADAR_RESOLUTION_M), -1]
    ang2 = AZ[7] + 0.6 * (AZ[1] - AZ[0])
    a2, _ = points_to_polar(np.array([[np.cos(ang2), np.sin(ang2), 0.0]]) * 5, AZ)
    assert a2[0] == 8


def synthetic_moving_scan(P_target, speed, yaw_rate):
    """A scan of one static point (target frame) taken while the radar moves; returns the
    polar grid and the per-azimuth poses T_target_radar(t_a) (target = the frame at the scan's
    last azimuth, as the stack stage uses the newest scan)."""
    t = np.linspace(-0.25, 0.0, N_AZIMUTHS)                # seconds relative to the last azimuth
    yaw = yaw_rate * t
    # forward motion along the (turning) heading, integrated for a constant-rate arc
    x = np.where(abs(yaw_rate) > 0, speed * np.sin(yaw) / (yaw_rate or 1), speed * t)
    y = np.where(abs(yaw_rate) > 0, speed * (1 - np.cos(yaw)) / (yaw_rate or 1), 0 * t)
    poses = se3_from_xyzrpy(np.stack([x, y, 0 * t, 0 * t, 0 * t, yaw], 1))
    p_radar = transform_points(se3_inverse(poses), np.broadcast_to(P_target, (N_AZIMUTHS, 3)))
    ang = np.mod(np.arctan2(p_radar[:, 1], p_radar[:, 0]), 2 * np.pi)
    d = np.angle(np.exp(1j * (ang - AZ)))
    a = int(np.argmin(np.abs(d)))                          # the azimuth that sees the point
    polar = np.zeros((N_AZIMUTHS, N_BINS), np.float32)
    k = int(np.hypot(*p_radar[a, :2]) / RADAR_RESOLUTION_M)
    polar[a, k - 4:k + 5] = 255                            # a reflector 9 bins thick
    return polar, poses


def centroid(img):
    rows, cols = np.nonzero(img > 0)
    w = img[rows, cols].astype(float)
    return (rows * w).sum() / w.sum(), (cols * w).sum() / w.sum()


@pytest.mark.parametrize("P,speed,yaw_rate", [((15.0, 8.0, 0.0), 12.0, 0.0),
                                               ((-12.0, -14.0, 0.0), 15.0, 0.5),
                                               ((3.0, 20.0, 0.0), 10.0, -0.8)])
def test_motion_compensation_puts_a_static_point_back(P, speed, yaw_rate):
    res, width = 0.2, 301
    P = np.array(P)
    polar, poses = synthetic_moving_scan(P, speed, yaw_rate)
    er, ec = pixel_of(P[0], P[1], res, width)
    row, col = centroid(polar_to_cartesian(polar, AZ, res, width, azimuth_poses=poses))
    assert np.hypot(row - er, col - ec) < 1.0
    # nearest sampling with poses lands there too
    near = polar_to_cartesian(polar, AZ, res, width, azimuth_poses=poses, interpolation="nearest")
    nr, nc = centroid(near)
    assert np.hypot(nr - er, nc - ec) < 1.5
    # and the test has teeth: without compensation the point is off by several pixels
    row0, col0 = centroid(polar_to_cartesian(polar, AZ, res, width))
    assert np.hypot(row0 - er, col0 - ec) > 3.0


def test_identity_poses_equal_no_poses():
    rng = np.random.default_rng(2)
    polar = rng.integers(0, 255, (N_AZIMUTHS, N_BINS)).astype(np.uint8)
    eye = np.broadcast_to(np.eye(4), (N_AZIMUTHS, 4, 4))
    a = polar_to_cartesian(polar, AZ, 0.5, 160)
    b = polar_to_cartesian(polar, AZ, 0.5, 160, azimuth_poses=eye)
    np.testing.assert_allclose(a, b, atol=1e-2)
    c = polar_to_cartesian(polar, AZ, 0.5, 160, interpolation="nearest")
    d = polar_to_cartesian(polar, AZ, 0.5, 160, interpolation="nearest", azimuth_poses=eye)
    assert np.mean(c == d) > 0.999


# --- the float32 fast path against the float64 search as first written -----------------------

def _angle64(x, y):
    a = np.arctan2(y, x)
    return np.where(a < 0, a + 2 * np.pi, a)


def reference_search(res, width, azimuths, poses, nearest):
    """The slow reference: float64 fixed-point search, three iterations from the pixel's own
    angle, planar inverse poses (z ignored); returns (source range m, fractional row)."""
    X, Y = cartesian_grid(res, width)
    A, az0, step = azimuths.size, azimuths[0], azimuths[1] - azimuths[0]
    R = np.swapaxes(poses[:, :2, :2], 1, 2)
    t = -np.einsum("aij,aj->ai", R, poses[:, :2, 3])
    p = np.stack([X.ravel(), Y.ravel()], 1)
    v = (_angle64(p[:, 0], p[:, 1]) - az0) / step
    for it in range(3):
        if it:
            v = (_angle64(q[:, 0], q[:, 1]) - az0) / step
        if nearest:
            i = np.mod(np.rint(v).astype(int), A)
            Rg, tg = R[i], t[i]
        else:
            vc = np.clip(v, 0, A - 1)
            i0 = np.minimum(vc.astype(int), A - 2)
            f = (vc - i0)[:, None]
            Rg = R[i0] + f[:, :, None] * (R[i0 + 1] - R[i0])
            tg = t[i0] + f * (t[i0 + 1] - t[i0])
        q = np.einsum("nij,nj->ni", Rg, p) + tg
    return (np.hypot(q[:, 0], q[:, 1]).reshape(X.shape),
            ((_angle64(q[:, 0], q[:, 1]) - az0) / step).reshape(X.shape))


def reference_image(polar, res, width, poses, nearest, fill=0):
    rng, v = reference_search(res, width, AZ, poses, nearest)
    if nearest:
        a, b = np.mod(np.rint(v).astype(int), N_AZIMUTHS), np.floor(rng / RADAR_RESOLUTION_M).astype(int)
        out = np.full(b.shape, fill, polar.dtype)
        ok = b < polar.shape[1]
        out[ok] = polar[a[ok], b[ok]]
        return out
    u = np.maximum((rng - RADAR_RESOLUTION_M / 2) / RADAR_RESOLUTION_M, 0).astype(np.float32)
    src = polar.astype(np.float32)
    return cv2.remap(np.concatenate([src[-1:], src, src[:1]]), u, (v + 1).astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float(fill))


def tilted_moving_poses(seed, seconds_ago, speed, yaw_rate, tilt=0.05):
    """Per-azimuth T_target_radar of a scan that ended ``seconds_ago`` before the target time,
    driving on an arc with some roll and pitch (the planar 2x2 block is then no rotation)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(-0.25, 0.0, N_AZIMUTHS) - seconds_ago
    yaw = yaw_rate * t + rng.uniform(-0.1, 0.1)
    xyz = np.stack([speed * t * np.cos(yaw), speed * t * np.sin(yaw), 0.02 * np.sin(9 * t)], 1)
    roll = tilt * np.sin(7 * t + rng.uniform(0, 6))
    pitch = tilt * np.cos(5 * t + rng.uniform(0, 6))
    return se3_from_xyzrpy(np.column_stack([xyz, roll, pitch, yaw]))


CELL_IDS = (np.arange(N_AZIMUTHS)[:, None] * N_BINS + np.arange(N_BINS)).astype(np.int64)

MOTIONS = [(0.5, 320, 0.0, 8.0, 0.0), (0.5, 320, 0.25, 15.0, 0.6), (0.5, 320, 0.5, 25.0, -1.2),
           (0.2, 301, 0.5, 25.0, 1.0),                        # odd: a pixel sits on the sensor
           (N_BINS * RADAR_RESOLUTION_M * 2 / 1000, 1000, 0.5, 20.0, 0.8)]   # the paper preset


@pytest.mark.parametrize("res,width,ago,speed,yaw_rate", MOTIONS)
def test_compensated_search_matches_the_float64_reference(res, width, ago, speed, yaw_rate):
    poses = tilted_moving_poses(int(width + 10 * speed), ago, speed, yaw_rate)
    sampler = PolarResampler(AZ, res, width, azimuth_poses=poses)
    # linear: the source of every pixel within 1e-4 m and 1e-3 azimuth rows (a bin: 0.0432 m)
    r_new, v_new = sampler._search(nearest=False)
    r_ref, v_ref = reference_search(res, width, AZ, poses, nearest=False)
    dv = np.abs(v_new - v_ref)
    assert np.abs(r_new - r_ref).max() < 1e-4
    assert np.minimum(dv, N_AZIMUTHS - dv).max() < 1e-3
    rng = np.random.default_rng(width)
    polar = rng.integers(0, 256, (N_AZIMUTHS, N_BINS), dtype=np.uint8)
    assert np.abs(sampler.linear(polar) - reference_image(polar, res, width, poses, False)).max() < 0.5
    # nearest: the same cell almost everywhere; elsewhere a neighbouring one (a tie within ~1e-5)
    cells = sampler.nearest(CELL_IDS, fill=-1)
    ref = reference_image(CELL_IDS, res, width, poses, True, fill=-1)
    differ = cells != ref
    assert differ.mean() < 1e-3
    da = np.abs(cells[differ] // N_BINS - ref[differ] // N_BINS)
    assert np.all(np.minimum(da, N_AZIMUTHS - da) <= 1)
    assert np.all(np.abs(cells[differ] % N_BINS - ref[differ] % N_BINS) <= 1)


@pytest.mark.parametrize("width,moving,fill", [(320, False, 0), (301, True, 0), (320, True, 9)])
def test_linear_uint8_is_the_rounded_linear_image(width, moving, fill):
    rng = np.random.default_rng(width + fill)
    polar = rng.integers(0, 256, (N_AZIMUTHS, N_BINS), dtype=np.uint8)
    polar[:, -50:] = 255                                  # bright near the last bin and the fill
    poses = tilted_moving_poses(3, 0.25, 15.0, 0.6) if moving else None
    sampler = PolarResampler(AZ, 0.8, width, azimuth_poses=poses)   # corners beyond the last bin
    img = sampler.linear_uint8(polar, fill)
    assert img.dtype == np.uint8 and img.shape == (width, width)
    np.testing.assert_array_equal(img, np.clip(np.rint(sampler.linear(polar, fill)), 0, 255).astype(np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        sampler.linear_uint8(polar.astype(np.float32))


def test_resampler_is_polar_to_cartesian_for_each_grid():
    poses = tilted_moving_poses(5, 0.0, 12.0, 0.4)
    rng = np.random.default_rng(4)
    power = rng.integers(0, 256, (N_AZIMUTHS, N_BINS), dtype=np.uint8)
    labels = rng.integers(0, 7, (N_AZIMUTHS, N_BINS), dtype=np.uint8)
    sampler = PolarResampler(AZ, 0.5, 320, azimuth_poses=poses)
    np.testing.assert_array_equal(sampler.linear(power),
                                  polar_to_cartesian(power, AZ, 0.5, 320, azimuth_poses=poses))
    np.testing.assert_array_equal(
        sampler.nearest(labels, fill=255),
        polar_to_cartesian(labels, AZ, 0.5, 320, azimuth_poses=poses, interpolation="nearest", fill=255))
    assert sampler.remap_grids() is sampler.remap_grids()        # one search per scan and kind
    assert sampler.cells() is sampler.cells()
    with pytest.raises(ValueError, match="azimuth_poses"):
        PolarResampler(AZ, 0.5, 320, azimuth_poses=poses[:10])
