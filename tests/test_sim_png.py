"""pipeline.sim.png: the simulator's numba PNG encoder writes standard PNGs that every reader
decodes to the pixels cv2.imencode's files give (random images, every filter and distance
set, edge sizes), and the drive's writer settings keep the decoded images of a drive."""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest

from pipeline.robotcar._io import read_png
from pipeline.sim import drive, png
from pipeline.stages._inflate import png_rows


def _decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def _images(rng: np.random.Generator):
    """Random images: noise of every range, flat, runs, repeated tiles, one pixel, one row."""
    for h, w in [(1, 1), (1, 300), (300, 1), (7, 5), (33, 64), (120, 97)]:
        yield rng.integers(0, 256, (h, w), dtype=np.uint8)
        yield rng.integers(0, 3, (h, w), dtype=np.uint8)
        yield np.full((h, w), 9, np.uint8)
        yield np.repeat(rng.integers(0, 256, (h, 1 + w // 40), dtype=np.uint8), 40, axis=1)[:, :w].copy()
        tile = rng.integers(0, 256, (2, 32), dtype=np.uint8)
        yield np.tile(tile, (h // 2 + 1, w // 32 + 1))[:h, :w].copy()


@pytest.mark.parametrize("dists", [(), (1,), (1, -1), (32, -2, 64, -4), (3, 7, -1, 100000)])
@pytest.mark.parametrize("filt", [png.FILTER_NONE, png.FILTER_SUB])
def test_encode_png_decodes_to_the_image(dists, filt):
    rng = np.random.default_rng(len(dists) * 7 + filt)
    for img in _images(rng):
        data = png.encode_png(img, dists, filt)
        assert np.array_equal(_decode(data), img)
        ref = cv2.imencode(".png", img)[1].tobytes()
        assert np.array_equal(_decode(data), _decode(ref))


def test_long_matches_and_large_images():
    """Runs longer than a match (258), matches across rows, a window-sized row distance."""
    rng = np.random.default_rng(1)
    img = np.zeros((66, 4000), np.uint8)
    img[::3] = rng.integers(0, 256, (22, 4000), dtype=np.uint8)
    img[1::3] = img[::3]
    for dists in [(1, -1), (-1,), (1,), ()]:
        assert np.array_equal(_decode(png.encode_png(img, dists, png.FILTER_NONE)), img)


def test_stream_is_standard(tmp_path):
    """One IDAT with a zlib stream zlib itself inflates (checksum included), the IHDR of an
    8-bit greyscale image, and the readers of pipeline.robotcar and pipeline.stages."""
    img = np.random.default_rng(2).integers(0, 40, (50, 70), dtype=np.uint8)
    data = png.encode_png(img, (1, -1), png.FILTER_SUB)
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data.endswith(b"IEND\xaeB`\x82")
    body = data[data.index(b"IDAT") + 4:data.index(b"IEND") - 8]
    raw = np.frombuffer(zlib.decompress(body), np.uint8).reshape(50, 71)
    assert (raw[:, 0] == png.FILTER_SUB).all()
    p = tmp_path / "a.png"
    p.write_bytes(data)
    assert np.array_equal(read_png(p, "test"), img)
    rows = png_rows(p, (50, 70))
    assert rows is not None and np.array_equal(rows, raw)


def test_rejects_other_images():
    with pytest.raises(ValueError):
        png.encode_png(np.zeros((4, 4, 3), np.uint8), (1,))
    with pytest.raises(ValueError):
        png.encode_png(np.zeros((4, 4), np.uint16), (1,))


@pytest.mark.parametrize("style", ["PNG_BAYER", "PNG_LABEL", "PNG_RADAR_TRUTH", "PNG_RADAR_POWER"])
def test_drive_styles_match_the_reference(tmp_path, style):
    """Each of the drive's writer settings and its cv2 reference (RSS_NUMBA=0) give the same
    pixels."""
    st = getattr(drive, style)
    rng = np.random.default_rng(3)
    img = rng.integers(0, 140, (400, 3779), dtype=np.uint8)
    img[:, 2000:] = 0
    drive._write_png(tmp_path / "new.png", img, st)
    assert np.array_equal(png.png_bytes(img, st.dists, st.filt, list(st.cv2_params), kernel=False),
                          cv2.imencode(".png", img, list(st.cv2_params))[1].tobytes())
    assert np.array_equal(cv2.imread(str(tmp_path / "new.png"), cv2.IMREAD_UNCHANGED), img)
