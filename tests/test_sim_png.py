"""pipeline.sim.png: the simulator's PNG writer (numpy row filters, ISA-L deflate) writes
standard PNGs that every reader decodes to the input (random images of both depths, every
filter and level, edge sizes), with valid CRCs, and the drive's writer settings give the
pixels of their cv2 references."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from pipeline.robotcar._io import read_png
from pipeline.sim import drive, png
from pipeline.stages._inflate import png_rows, read_plain_png

SIZES = [(1, 1), (1, 300), (300, 1), (7, 5), (33, 64), (120, 97), (2, 3779)]


def _decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def _chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    """(type, body) of every chunk; asserts the signature, the lengths, every CRC and IEND last."""
    assert data[:8] == png.SIGNATURE
    out, at = [], 8
    while at < len(data):
        (n,) = struct.unpack_from(">I", data, at)
        kind, body = data[at + 4:at + 8], data[at + 8:at + 8 + n]
        (crc,) = struct.unpack_from(">I", data, at + 8 + n)
        assert crc == zlib.crc32(body, zlib.crc32(kind)), kind
        out.append((kind, body))
        at += 12 + n
    assert at == len(data) and out[-1] == (b"IEND", b"")
    return out


def _py_decode(data: bytes) -> np.ndarray:
    """A reader written from the PNG spec alone: IHDR, zlib.decompress of the IDATs (checksum
    included), the None / Sub / Up / Average / Paeth filters undone row by row."""
    chunks = _chunks(data)
    assert chunks[0][0] == b"IHDR"
    W, H, depth, colour, method, filt, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    assert colour == 0 and method == filt == interlace == 0 and depth in (8, 16)
    bpp = depth // 8
    raw = np.frombuffer(zlib.decompress(b"".join(b for k, b in chunks if k == b"IDAT")), np.uint8)
    raw = raw.reshape(H, W * bpp + 1).astype(np.int64)
    out = np.zeros((H, W * bpp), np.int64)
    for r in range(H):
        f, row = raw[r, 0], raw[r, 1:]
        up = out[r - 1] if r else np.zeros(W * bpp, np.int64)
        if f in (0, 2):
            out[r] = (row + (up if f == 2 else 0)) & 255
            continue
        for i in range(W * bpp):
            a = out[r, i - bpp] if i >= bpp else 0
            c = up[i - bpp] if i >= bpp else 0
            b = up[i]
            if f == 1:
                pred = a
            elif f == 3:
                pred = (a + b) // 2
            else:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            out[r, i] = (row[i] + pred) & 255
    img = out.astype(np.uint8)
    return img if bpp == 1 else img.reshape(H, W, 2).view(">u2")[..., 0].astype(np.uint16)


def _images(rng: np.random.Generator, dtype):
    """Random images: noise of every range, few values, flat, runs, repeated tiles."""
    top = np.iinfo(dtype).max + 1
    for h, w in SIZES:
        yield rng.integers(0, top, (h, w), dtype=dtype)
        yield rng.integers(0, 3, (h, w), dtype=dtype)
        yield np.full((h, w), top - 7, dtype)
        yield np.repeat(rng.integers(0, top, (h, 1 + w // 40), dtype=dtype), 40, axis=1)[:, :w].copy()
        tile = rng.integers(0, top, (2, 32), dtype=dtype)
        yield np.tile(tile, (h // 2 + 1, w // 32 + 1))[:h, :w].copy()


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("filt", [png.FILTER_NONE, png.FILTER_SUB, png.FILTER_UP])
@pytest.mark.parametrize("level", [0, 1, 2, 3])
def test_encode_png_decodes_to_the_image(dtype, filt, level):
    rng = np.random.default_rng(level * 7 + filt + 100 * (dtype == np.uint16))
    for img in _images(rng, dtype):
        data = png.encode_png(img, filt, level)
        got = _decode(data)
        assert got.dtype == img.dtype and np.array_equal(got, img), (img.shape, img.dtype)
        assert np.array_equal(_decode(cv2.imencode(".png", img)[1].tobytes()), got)
        if img.size <= 3000 or level == 1:              # the pure-python reader is slow
            ref = _py_decode(data)
            assert ref.dtype == img.dtype and np.array_equal(ref, img)


def test_container_is_standard(tmp_path):
    """Signature, IHDR (width, height, depth, greyscale), one IDAT of filtered rows that zlib
    itself inflates, IEND; and the readers of pipeline.robotcar and pipeline.stages."""
    img = np.random.default_rng(2).integers(0, 40, (50, 71), dtype=np.uint8)
    data = png.encode_png(img, png.FILTER_SUB, 1)
    chunks = _chunks(data)
    assert [k for k, _ in chunks] == [b"IHDR", b"IDAT", b"IEND"]
    assert struct.unpack(">IIBBBBB", chunks[0][1]) == (71, 50, 8, 0, 0, 0, 0)
    raw = np.frombuffer(zlib.decompress(chunks[1][1]), np.uint8).reshape(50, 72)
    assert (raw[:, 0] == png.FILTER_SUB).all()
    p = tmp_path / "a.png"
    p.write_bytes(data)
    assert np.array_equal(read_png(p, "test"), img)
    rows = png_rows(p, (50, 71))
    assert rows is not None and np.array_equal(rows, raw)
    assert read_plain_png(p) is None                        # filtered rows: left to libpng
    p.write_bytes(png.encode_png(img, png.FILTER_NONE, 1))
    assert np.array_equal(read_plain_png(p), img)
    wide = np.arange(6, dtype=np.uint16).reshape(2, 3) * 4097
    chunks = _chunks(png.encode_png(wide, png.FILTER_NONE, 0))
    assert struct.unpack(">IIBBBBB", chunks[0][1]) == (3, 2, 16, 0, 0, 0, 0)
    raw = np.frombuffer(zlib.decompress(chunks[1][1]), np.uint8).reshape(2, 7)
    assert raw[0, 1:].tobytes() == wide[0].astype(">u2").tobytes()     # big-endian samples


def test_rejects_other_images():
    for bad in (np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.int16), np.zeros((0, 4), np.uint8),
                np.zeros((4, 4), np.float32)):
        with pytest.raises(ValueError):
            png.encode_png(bad)
    with pytest.raises(ValueError):
        png.encode_png(np.zeros((4, 4), np.uint8), 4)


def test_missing_isal_is_a_clear_error(monkeypatch):
    import builtins
    real = builtins.__import__

    def no_isal(name, *args, **kwargs):
        if name == "isal" or name.startswith("isal."):
            raise ImportError("No module named 'isal'")
        return real(name, *args, **kwargs)
    monkeypatch.setattr(builtins, "__import__", no_isal)
    with pytest.raises(png.MissingIsal, match=r"'isal'.*pip install -e \.\[dev\]"):
        png.encode_png(np.zeros((2, 2), np.uint8))
    assert png.png_bytes(np.zeros((2, 2), np.uint8), 0, 1, [], reference=True)[:8] == png.SIGNATURE


@pytest.mark.parametrize("style", ["PNG_BAYER", "PNG_LABEL", "PNG_RADAR_TRUTH", "PNG_RADAR_POWER"])
def test_drive_styles_match_the_reference(tmp_path, style):
    """Each of the drive's writer settings and its cv2 reference (RSS_ISAL=0) give the same
    pixels, on noise with a flat part and on the drive's own image kind."""
    st = getattr(drive, style)
    rng = np.random.default_rng(3)
    img = rng.integers(0, 140, (400, 3779), dtype=np.uint8)
    img[:, 2000:] = 0
    for im in (img, img[:333, :1281]):
        drive._write_png(tmp_path / "new.png", im, st)
        drive._write_png(tmp_path / "ref.png", im, st, reference=True)
        assert np.array_equal(png.png_bytes(im, st.filt, st.level, list(st.cv2_params), reference=True),
                              cv2.imencode(".png", im, list(st.cv2_params))[1].tobytes())
        new = cv2.imread(str(tmp_path / "new.png"), cv2.IMREAD_UNCHANGED)
        ref = cv2.imread(str(tmp_path / "ref.png"), cv2.IMREAD_UNCHANGED)
        assert new.dtype == ref.dtype and np.array_equal(new, ref) and np.array_equal(new, im)
        assert np.array_equal(_py_decode((tmp_path / "new.png").read_bytes()), im)


def test_encode_rows_is_encode_png_of_the_unfiltered_rows(tmp_path):
    """encode_rows of filter_rows' (H, W + 1) layout writes encode_png's file; drive._write_png
    with rows=True decodes to the image, on the isal and the cv2 paths; bad layouts refused."""
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (37, 53), dtype=np.uint8)
    raw = png.filter_rows(img, png.FILTER_NONE)
    assert png.encode_rows(raw, 8, 1) == png.encode_png(img, png.FILTER_NONE, 1)
    for reference in (False, True):
        drive._write_png(tmp_path / "r.png", raw, drive.PNG_BAYER, reference=reference, rows=True)
        assert np.array_equal(cv2.imread(str(tmp_path / "r.png"), cv2.IMREAD_UNCHANGED), img)
    for bad in (raw[:, ::2], raw.astype(np.uint16), raw[:0], raw[:, :1]):
        with pytest.raises(ValueError):
            png.encode_rows(bad, 8, 1)
