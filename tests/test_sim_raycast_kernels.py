"""The ray caster's and the LiDAR's numba kernels against their numpy references (RSS_NUMBA=0
paths), bit for bit: the default drive's files must not change with the kernels."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.classes import TRAIN_ID
from pipeline.seeding import rng_for
from pipeline.sim import calib, drive, lidar, raycast
from pipeline.sim.world import _Builder, _ngon, _rect


def _use_kernels(monkeypatch, on: bool) -> None:
    monkeypatch.setattr(raycast, "KERNELS", on)
    monkeypatch.setattr(lidar, "KERNELS", on)


def _random_world(seed: int, n: int = 60):
    """Boxes and n-gons around the origin, a third of them moving, some axis-aligned (rays
    parallel to their edges hit the denominator-zero case)."""
    rng = np.random.default_rng(seed)
    b = _Builder()
    for k in range(n):
        c = rng.uniform(-40, 40, 2)
        vel = tuple(rng.uniform(-12, 12, 2)) if k % 3 == 0 else (0.0, 0.0)
        if k % 2:
            ang = 0.0 if k % 4 == 1 else rng.uniform(0, np.pi)
            poly = _rect(c, np.array([np.cos(ang), np.sin(ang)]), rng.uniform(0.2, 6), rng.uniform(0.05, 4))
        else:
            poly = _ngon(c, rng.uniform(0.1, 3), int(rng.integers(3, 9)))
        b.add(poly, rng.uniform(0.5, 12), "car", bottom=rng.uniform(0, 2), vel=vel)
    return b.build(int(rng.integers(0, 10**6)))


def _random_rays(rng: np.random.Generator, R: int, t0: int):
    o = rng.uniform(-45, 45, (R, 2))
    ang = rng.uniform(-np.pi, np.pi, R)
    ang[: R // 8] = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2], R // 8)        # axis-parallel
    d = np.stack([np.cos(ang), np.sin(ang)], 1)
    d[: R // 8] = np.round(d[: R // 8])
    t = t0 + rng.integers(-2_000_000, 2_000_000, R)
    return o, d, t


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clip_kernel_equals_reference(seed: int):
    world = _random_world(seed)
    rng = np.random.default_rng(100 + seed)
    o, d, t = _random_rays(rng, 4000, world.t0_us)
    k = rng.integers(0, len(world.nv), len(o))
    o[:500] = world.centre[k[:500]] + world.vel[k[:500]] * ((t[:500] - world.t0_us) / 1e6)[:, None]  # inside
    ref = raycast.clip_reference(world, k, o, d, t)
    ker = raycast.clip_kernel(world.normals, world.edge_c, world.vel, world.t0_us, k, o, d, t)
    assert ref[2].sum() > 500                                   # many hits, inside origins included
    for a, b in zip(ref, ker):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("groups", [1, 2, 16, 5000])
def test_cast_kernels_equal_reference_on_random_rays(monkeypatch, groups: int):
    """Scattered origins in consecutive groups (the pairs' margins cover the spread and the
    objects' motion over the group's time span)."""
    world = _random_world(7)
    rng = np.random.default_rng(groups)
    o, d, t = _random_rays(rng, 3000, world.t0_us)
    order = np.argsort(np.arctan2(d[:, 1], d[:, 0]))               # groups of similar bearing
    o, d, t = o[order], d[order], np.sort(t)
    cand = np.arange(len(world.nv))
    out = {}
    for on in (False, True):
        _use_kernels(monkeypatch, on)
        out[on] = raycast.cast(world, cand, o, d, t, groups=groups)
    assert len(out[False].ray) > 1000
    for f in ("ray", "obj", "s_in", "s_out"):
        np.testing.assert_array_equal(getattr(out[False], f), getattr(out[True], f))


@pytest.fixture(scope="module")
def scene():
    return drive.build_scene(3, 1.2)


def test_cast_kernels_equal_reference_on_radar_like_rays(monkeypatch, scene):
    """400 azimuths x 5 sub-rays from the moving radar, 16 groups: the same intervals in the
    same order (the radar sums its echoes in that order)."""
    route, world = scene
    t = drive.T0_US + np.arange(400) * 632
    T = route.poses(t) @ calib.T_vehicle_sensor("radar")
    ang = (np.arange(400) * 2 * np.pi / 400)[:, None] + np.radians(np.linspace(-0.9, 0.9, 5))[None, :]
    d3 = np.einsum("aij,asj->asi", T[:, :3, :3], np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1))
    d = (d3[..., :2] / np.linalg.norm(d3[..., :2], axis=-1, keepdims=True)).reshape(-1, 2)
    o = np.repeat(T[:, :2, 3], 5, axis=0)
    cand = raycast.candidates(world, T[200, :3, 3], int(t[200]), 164.0)
    out = {}
    for on in (False, True):
        _use_kernels(monkeypatch, on)
        out[on] = raycast.cast(world, cand, o, d, np.repeat(t, 5), groups=16)
    assert len(out[False].ray) > 2000
    for f in ("ray", "obj", "s_in", "s_out"):
        np.testing.assert_array_equal(getattr(out[False], f), getattr(out[True], f))


@pytest.mark.parametrize("sensor", ["velodyne_left", "velodyne_right"])
def test_lidar_scan_kernels_equal_reference(monkeypatch, scene, sensor: str):
    route, world = scene
    T_vs = calib.T_vehicle_sensor(sensor)
    for t in (drive.T0_US + 10_000, drive.T0_US + 650_000):
        scans = {}
        for on in (False, True):
            _use_kernels(monkeypatch, on)
            scans[on] = lidar.simulate_scan(world, route, T_vs, t, drive.VELODYNE_AZ0, rng_for(0, sensor, str(t)))
        assert (scans[False].label < 255).sum() > 10_000
        for f in ("timestamps", "azimuth", "ranges", "intensity", "label"):
            np.testing.assert_array_equal(getattr(scans[False], f), getattr(scans[True], f))


def test_lidar_equal_faces_go_to_the_later_object_as_in_the_reference(monkeypatch, scene):
    """Two walls on the same footprint (the float32 search ties on every hit): the reference's
    fancy assignment keeps the later object, and so must the kernel."""
    route, _ = scene
    t = drive.T0_US + 10_000
    T = route.poses(np.array([t]))[0]
    ahead = T[:2, 0] / np.linalg.norm(T[:2, 0])
    b = _Builder()
    for cls in ("wall", "fence"):
        b.add(_rect(T[:2, 3] + 12 * ahead, np.array([-ahead[1], ahead[0]]), 20, 0.2), 4, cls, bottom=0.5)
    world = b.build(drive.T0_US)
    scans = {}
    for on in (False, True):
        _use_kernels(monkeypatch, on)
        scans[on] = lidar.simulate_scan(world, route, calib.T_vehicle_sensor("velodyne_left"), t,
                                        drive.VELODYNE_AZ0, rng_for(0, "tie"))
    assert (scans[False].label == TRAIN_ID["fence"]).sum() > 500
    for f in ("ranges", "intensity", "label"):
        np.testing.assert_array_equal(getattr(scans[False], f), getattr(scans[True], f))


def test_candidates_kernel_equals_reference(monkeypatch, scene):
    route, world = scene
    rng = np.random.default_rng(5)
    for _ in range(20):
        t = drive.T0_US + int(rng.integers(0, 1_200_000))
        origin = route.poses(np.array([t]))[0][:3, 3] + np.r_[rng.uniform(-50, 50, 2), 0.0]
        reach = float(rng.uniform(1, 200))
        out = {}
        for on in (False, True):
            _use_kernels(monkeypatch, on)
            out[on] = raycast.candidates(world, origin, t, reach)
        np.testing.assert_array_equal(out[False], out[True])


@pytest.mark.parametrize("seed", [0, 1])
def test_points_from_raw_kernel_equals_reference(seed: int):
    """The .bin points of a raw scan: random ranges around the 1 m cut (raw 500), azimuths and
    intensities; the same float32 bytes either way."""
    rng = np.random.default_rng(seed)
    N = int(rng.integers(1, 1200))
    ranges = rng.integers(0, 65536, (32, N)).astype(np.uint16)
    ranges[rng.random((32, N)) < 0.3] = 0
    ranges[rng.random((32, N)) < 0.05] = rng.choice([499, 500, 501], 1)
    azimuth = rng.integers(0, 36000, N).astype(np.uint16)
    inten = rng.integers(0, 102, (32, N)).astype(np.uint8)
    label = rng.integers(0, 256, (32, N)).astype(np.uint8)
    got = lidar.points_from_raw(ranges, azimuth, inten, label, kernel=True)
    ref = lidar.points_from_raw(ranges, azimuth, inten, label, kernel=False)
    for a, b in zip(got, ref):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
