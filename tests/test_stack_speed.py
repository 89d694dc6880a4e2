"""The stack stage's fast paths give exactly the reference's results: the numba kernels of
the motion-compensated search, the cell geometry and the footprint rule (``RSS_NUMBA=0``'s
numpy code) on random poses and label grids, for the default grid and preset ``paper``; the
object-pixel audit taken from the footprint label; the radar PNG decoder against cv2."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.geometry import footprint as fp
from pipeline.geometry.polar import N_BINS, RADAR_RESOLUTION_M, PolarResampler
from pipeline.stages import stack

A = 400
GRIDS = {"default": (0.5, 320), "paper": stack.PRESETS["paper"], "odd": (0.75, 301)}


def _random_poses(rng: np.random.Generator, speed: float, yaw_rate: float) -> np.ndarray:
    """T_target_radar(t_a) (A, 4, 4) of a vehicle turning and pitching over one sweep, with
    a random heading offset (the target is a scan other than this one)."""
    t = np.linspace(-0.25, 0.0, A) - rng.uniform(0.0, 0.5)
    yaw = yaw_rate * t + rng.uniform(-0.3, 0.3)
    pitch = 0.02 + 0.1 * t
    P = np.tile(np.eye(4), (A, 1, 1))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    P[:, 0, 0], P[:, 0, 1], P[:, 0, 2] = cy * cp, -sy, cy * sp
    P[:, 1, 0], P[:, 1, 1], P[:, 1, 2] = sy * cp, cy, sy * sp
    P[:, 2, 0], P[:, 2, 1], P[:, 2, 2] = -sp, 0.0, cp
    P[:, 0, 3], P[:, 1, 3] = speed * t, rng.uniform(-1, 1) * speed * t * t
    return P


def _azimuths(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0.0, 0.01) + np.arange(A) * (2 * np.pi / A)


def _labels(rng: np.random.Generator, p: list[float]) -> np.ndarray:
    """A random polar label grid: Empty, ignore, two object classes, an out-of-range value."""
    return rng.choice(np.array([0, 255, 1, 6, 17], np.uint8), size=(A, N_BINS), p=p)


def _pair(az: np.ndarray, res: float, W: int, poses: np.ndarray | None) -> tuple:
    return tuple(PolarResampler(az, res, W, azimuth_poses=poses, kernels=k) for k in (False, True))


@pytest.mark.parametrize("grid", sorted(GRIDS))
@pytest.mark.parametrize("seed", [0, 1])
def test_search_kernels_equal_the_reference(grid, seed):
    rng = np.random.default_rng(seed)
    res, W = GRIDS[grid]
    ref, fast = _pair(_azimuths(rng), res, W, _random_poses(rng, rng.uniform(0, 30), rng.uniform(-1.5, 1.5)))
    for a, b in zip(ref.remap_grids(), fast.remap_grids()):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    for a, b in zip(ref.cells(), fast.cells()):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    power = rng.integers(0, 256, (A, N_BINS), dtype=np.uint8)
    assert np.array_equal(ref.linear_uint8(power), fast.linear_uint8(power))


def test_cells_of_some_pixels_equal_all_cells():
    rng = np.random.default_rng(3)
    s = PolarResampler(_azimuths(rng), 0.5, 320, azimuth_poses=_random_poses(rng, 20.0, 1.0),
                       kernels=True)
    flat = np.sort(rng.choice(320 * 320, 5000, replace=False))
    got = s._cells_at(flat)
    for g, c in zip(got, s.cells()):
        assert np.array_equal(g, c.ravel()[flat])


@pytest.mark.parametrize("grid", sorted(GRIDS))
@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("fused", [True, False])
def test_cell_pixels_kernel_equals_the_reference(grid, moving, fused, monkeypatch):
    """Both kernel paths: products by FMA in the kernel (where BLAS rounds as FMA), by BLAS."""
    if fused and not fp.blas_is_fused():
        pytest.skip("this BLAS does not round as one FMA: cell_pixels keeps its products")
    monkeypatch.setattr(fp, "blas_is_fused", lambda: fused)
    rng = np.random.default_rng(4)
    res, W = GRIDS[grid]
    az = _azimuths(rng)
    poses = _random_poses(rng, 25.0, -1.2) if moving else None
    ref, fast = (fp.cell_pixels(az, res, W, azimuth_poses=poses, range_resolution_m=RADAR_RESOLUTION_M,
                                n_bins=N_BINS, kernels=k) for k in (False, True))
    for name in ("pixel", "count", "inside", "uncovered", "base"):
        a, b = getattr(ref, name), getattr(fast, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name


# label mixes: every branch of the reference's Empty / ignore pass, objects dense and absent
MIXES = [[0.7, 0.2, 0.04, 0.04, 0.02], [0.05, 0.85, 0.05, 0.03, 0.02], [1, 0, 0, 0, 0],
         [0, 1, 0, 0, 0], [0.3, 0.0, 0.35, 0.35, 0.0]]


@pytest.mark.parametrize("grid", ["default", "paper"])
@pytest.mark.parametrize("mix", range(len(MIXES)))
def test_footprint_kernels_equal_the_reference(grid, mix):
    rng = np.random.default_rng(10 + mix)
    res, W = GRIDS[grid]
    ref, fast = _pair(_azimuths(rng), res, W, _random_poses(rng, 15.0, 0.8))
    lab = _labels(rng, MIXES[mix])
    for resolve in ("random", "vote"):
        a = ref.footprint(lab, resolve=resolve, rng=np.random.default_rng(7), fill=255)
        b = fast.footprint(lab, resolve=resolve, rng=np.random.default_rng(7), fill=255)
        assert a.dtype == b.dtype == np.uint8 and np.array_equal(a, b), resolve


@pytest.mark.parametrize("mix", range(len(MIXES)))
def test_object_pixels_from_the_label_equal_a_second_footprint(mix):
    """held = pixels holding an object cell (by a footprint of the object mask), kept = held
    pixels labelled an object: both read off the footprint label itself."""
    rng = np.random.default_rng(20 + mix)
    s = PolarResampler(_azimuths(rng), 0.5, 320, azimuth_poses=_random_poses(rng, 15.0, 0.8))
    lab = _labels(rng, MIXES[mix])
    label = s.footprint(lab, resolve="random", rng=np.random.default_rng(1), fill=255)
    want = stack._object_pixels(s, lab, label)
    assert stack._object_pixel_counts(label, True, lambda: pytest.fail("reference called")) == want
    nearest = s.nearest(lab, fill=255)
    assert stack._object_pixel_counts(nearest, False, lambda: "ref") == "ref"


# --- the radar PNG decoder --------------------------------------------------------------

def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(body, zlib.crc32(kind)))


def _png(img: np.ndarray, filters: np.ndarray, depth: int = 8, colour: int = 0) -> bytes:
    """A PNG of a uint8 grey image with the given per-row filter (0 None, 1 Sub)."""
    h, w = img.shape
    rows = img.astype(np.int64)
    sub = np.diff(rows, axis=1, prepend=0) % 256
    body = np.where(filters[:, None] == 1, sub, rows).astype(np.uint8)
    raw = np.concatenate([filters[:, None].astype(np.uint8), body], axis=1).tobytes()
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0))
            + _chunk(b"IDAT", zlib.compress(raw, 6)) + _chunk(b"IEND", b""))


def _cv2(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


@pytest.fixture(params=["libdeflate", "zlib"])
def inflater(request, monkeypatch):
    """The decoder's inflate by libdeflate (where the system has it) and by zlib."""
    from pipeline.stages import _inflate

    if request.param == "zlib":
        monkeypatch.setattr(_inflate._DEFLATE, "dec", None, raising=False)
    elif _inflate._libdeflate() is None:
        pytest.skip("no libdeflate on this system")
    return request.param


@pytest.mark.parametrize("kernels", [False, True])
def test_png_decoder_equals_cv2_on_none_and_sub_rows(kernels, inflater, monkeypatch):
    monkeypatch.setattr("pipeline.numba_kernels.KERNELS", kernels)
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (37, 501), dtype=np.uint8)
    for filters in (np.zeros(37, np.int64), np.ones(37, np.int64), rng.integers(0, 2, 37)):
        data = _png(img, filters)
        got = stack._decode_grey_png(data)
        assert got is not None and got.dtype == np.uint8
        assert np.array_equal(got, _cv2(data)) and np.array_equal(got, img)


def test_png_decoder_equals_cv2_or_declines_on_cv2_files():
    rng = np.random.default_rng(6)
    smooth = np.cumsum(rng.integers(0, 3, (50, 400)), axis=1).astype(np.uint8)
    for img in (rng.integers(0, 256, (50, 400), dtype=np.uint8), smooth):
        for level in (0, 1, 3, 9):
            ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level])
            got = stack._decode_grey_png(buf.tobytes())
            assert got is None or np.array_equal(got, img)


def test_png_decoder_declines_what_it_does_not_handle(inflater):
    img = np.random.default_rng(7).integers(0, 256, (20, 30), dtype=np.uint8)
    good = _png(img, np.ones(20, np.int64))
    assert stack._decode_grey_png(good) is not None
    bad_crc = bytearray(good)
    bad_crc[40] ^= 0xFF                                  # inside IDAT: its CRC fails
    rows = np.concatenate([np.ones((20, 1), np.uint8), img], axis=1).tobytes()
    z = zlib.compress(rows, 6)
    head = good[:8 + 25]                                 # signature and IHDR
    broken = [head + _chunk(b"IDAT", z[:len(z) // 2]) + _chunk(b"IEND", b""),   # cut stream
              head + _chunk(b"IDAT", z[:-4] + bytes(4)) + _chunk(b"IEND", b""),  # bad Adler-32
              head + _chunk(b"IDAT", zlib.compress(rows[:-30], 6)) + _chunk(b"IEND", b"")]  # short
    up = _png(img, np.full(20, 2))                       # Up filter: left to cv2
    for data in (*broken, bytes(bad_crc), good[:-12], good[:60], b"GIF89a" + good[6:], up,
                 _png(img, np.ones(20, np.int64), colour=2), _png(img, np.ones(20, np.int64), depth=16)):
        assert stack._decode_grey_png(data) is None


def test_radar_loader_reads_the_drive_as_cv2():
    from pipeline.robotcar import load_radar

    files = sorted((Path(__file__).resolve().parents[1] / "data/raw/sim-default/radar").glob("*.png"))[:2]
    if not files:
        pytest.skip("no data/raw/sim-default")
    for f in files:
        assert stack._decode_grey_png(f.read_bytes()) is not None     # the fast path is taken
        a, b = stack._load_radar(str(f)), load_radar(f)
        for name in ("power", "timestamps", "encoder", "valid", "valid_byte"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
