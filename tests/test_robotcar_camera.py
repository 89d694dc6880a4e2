"""Cameras: Bayer mosaic/demosaic keeps colours (the OpenCV naming trap), camera models,
LUT undistortion, projection exactly as FORMATS.md, scaling, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest

import cv2

from pipeline.errors import FormatError
from pipeline.robotcar import (CAMERAS, CameraModel, load_camera_model, load_image, mosaic,
                               save_bayer_image)
from pipeline.robotcar.camera import save_camera_model

G = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


@pytest.mark.parametrize("pattern", ["gbrg", "rggb", "grbg", "bggr"])
@pytest.mark.parametrize("colour", [(255, 0, 0), (0, 255, 0), (0, 0, 255), (200, 120, 30)])
def test_flat_colours_survive_mosaic_and_demosaic(tmp_path, pattern, colour):
    rgb = np.empty((48, 64, 3), np.uint8)
    rgb[:] = colour
    path = save_bayer_image(tmp_path / "img.png", rgb, pattern)
    stored = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert stored.ndim == 2 and stored.shape == (48, 64)
    out = load_image(path, pattern)
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8
    inner = out[2:-2, 2:-2].reshape(-1, 3).astype(int)
    assert np.abs(inner - np.array(colour)).max() <= 1


def test_mosaic_puts_each_channel_where_the_pattern_says():
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 10, 20, 30        # R, G, B
    assert mosaic(rgb, "gbrg")[:2, :2].tolist() == [[20, 30], [10, 20]]
    assert mosaic(rgb, "rggb")[:2, :2].tolist() == [[10, 20], [20, 30]]
    assert [CAMERAS[c][1] for c in ("stereo/centre", "mono_left", "mono_right", "mono_rear")] == \
        ["gbrg", "rggb", "rggb", "rggb"]


def test_smooth_image_round_trip_is_close(tmp_path):
    yy, xx = np.mgrid[0:96, 0:128]
    rgb = np.stack([xx * 2, yy * 2, 255 - xx], -1).clip(0, 255).astype(np.uint8)
    for pattern in ("gbrg", "rggb"):
        out = load_image(save_bayer_image(tmp_path / f"{pattern}.png", rgb, pattern), pattern)
        assert np.abs(out[2:-2, 2:-2].astype(int) - rgb[2:-2, 2:-2]).mean() < 2


def test_real_models_load(robotcar_sample):
    models = robotcar_sample / "models"
    m = load_camera_model(models, "stereo_narrow_left")
    assert (m.fx, m.fy, m.cx, m.cy) == (964.828979, 964.828979, 643.788025, 484.407990)
    assert (m.width, m.height) == (1280, 960) and m.lut is None
    np.testing.assert_allclose(m.G_camera_image, G, atol=1e-12)
    ml = load_camera_model(models, "mono_left")
    assert (ml.width, ml.height, ml.cx) == (1024, 1024, 500.107605)
    assert load_camera_model(models, "stereo/centre").name == "stereo_narrow_left"
    with pytest.raises(FormatError, match="fisheye_front.txt.*unknown camera"):
        load_camera_model(models, "fisheye_front")


def test_project_follows_formats_md():
    m = CameraModel("mono_left", 400.0, 410.0, 500.0, 510.0, G, 1024, 1024)
    rng = np.random.default_rng(0)
    p = rng.uniform(-20, 20, (2000, 3))                      # camera frame: x fwd, y right, z down
    uv, depth, valid = m.project(p)
    img = (np.linalg.inv(G) @ np.c_[p, np.ones(len(p))].T).T  # image frame
    assert np.allclose(img[:, 2], p[:, 0]) and np.allclose(depth, p[:, 0])
    front = img[:, 2] > 0
    u = 400.0 * img[:, 0] / img[:, 2] + 500.0
    v = 410.0 * img[:, 1] / img[:, 2] + 510.0
    np.testing.assert_allclose(uv[front, 0], u[front])
    np.testing.assert_allclose(uv[front, 1], v[front])
    expect = front & (u >= 0.5) & (u <= 1024) & (v >= 0.5) & (v <= 1024)
    np.testing.assert_array_equal(valid, expect)
    assert valid.sum() > 100 and (~front).sum() > 100
    # a point straight ahead projects onto the principal point; right of it -> larger u
    uv0, _, ok = m.project(np.array([[10.0, 0, 0], [10.0, 1.0, 0], [10.0, 0, 1.0], [-5.0, 0, 0]]))
    np.testing.assert_allclose(uv0[0], [500, 510])
    assert uv0[1, 0] > 500 and uv0[2, 1] > 510 and ok.tolist() == [True, True, True, False]


def test_lut_is_applied_when_present(tmp_path):
    w, h = 64, 48
    m = CameraModel("mono_rear", 40.0, 40.0, 32.0, 24.0, G, w, h)
    save_camera_model(tmp_path, m)
    assert load_camera_model(tmp_path, "mono_rear", w, h).lut is None
    # a LUT that shifts every pixel by (+3, +2): undistorted(y, x) = distorted(y + 2, x + 3)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    lut = np.stack([(xx + 3).ravel(), (yy + 2).ravel()], 0)  # (2, H*W), as stored
    (tmp_path / "mono_rear_distortion_lut.bin").write_bytes(lut.astype("<f8").tobytes())
    ml = load_camera_model(tmp_path, "mono_rear", w, h)
    assert ml.lut.shape == (w * h, 2)
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    und = ml.undistort(img)
    np.testing.assert_array_equal(und[:h - 2, :w - 3], img[2:, 3:])
    labels = rng.integers(0, 19, (h, w), dtype=np.uint8)
    np.testing.assert_array_equal(ml.undistort(labels, "nearest")[:h - 2, :w - 3], labels[2:, 3:])
    # wrong size LUT
    (tmp_path / "mono_rear_distortion_lut.bin").write_bytes(b"\0" * 80)
    with pytest.raises(FormatError, match="mono_rear_distortion_lut.bin.*80 bytes"):
        load_camera_model(tmp_path, "mono_rear", w, h)


def test_model_round_trip_and_scaled(tmp_path):
    m = CameraModel("stereo_narrow_left", 964.828979, 964.828979, 643.788025, 484.40799, G, 1280, 960)
    save_camera_model(tmp_path, m)
    back = load_camera_model(tmp_path, "stereo_narrow_left")
    assert (back.fx, back.fy, back.cx, back.cy, back.width, back.height) == \
        (m.fx, m.fy, m.cx, m.cy, 1280, 960)
    s = m.scaled(0.25)
    assert (s.width, s.height) == (320, 240) and s.fx == pytest.approx(m.fx / 4)
    p = np.array([[10.0, 2.0, -1.0]])
    # OpenCV resizing keeps the grid edges aligned: u' = (u + 0.5) f - 0.5
    np.testing.assert_allclose(s.project(p)[0], (m.project(p)[0] + 0.5) * 0.25 - 0.5)


def test_scaled_model_predicts_where_cv2_resize_puts_a_feature():
    """Independent check of the scaling convention: a bright 4x4 block rendered at full size
    and area-resized by 1/4 lands where the scaled model projects the same point."""
    m = CameraModel("mono_left", 400.0, 400.0, 501.5, 509.5, G, 1024, 1024)
    img = np.zeros((1024, 1024), np.float32)
    p = np.array([[10.0, 1.3, -0.7]])
    u, v = m.project(p)[0][0]
    c, r = int(round(u)), int(round(v))
    img[r - 2:r + 2, c - 2:c + 2] = 1.0          # centred at (c - 0.5, r - 0.5) in pixel coordinates
    small = cv2.resize(img, (256, 256), interpolation=cv2.INTER_AREA)
    rows, cols = np.nonzero(small)
    w = small[rows, cols]
    centre = np.array([(cols * w).sum() / w.sum(), (rows * w).sum() / w.sum()])
    s = m.scaled(0.25)
    expect = (np.array([c - 0.5, r - 0.5]) + 0.5) * 0.25 - 0.5
    np.testing.assert_allclose(centre, expect, atol=1e-6)
    su, sv = s.project(p)[0][0]
    np.testing.assert_allclose([su, sv], (np.array([u, v]) + 0.5) * 0.25 - 0.5)


def test_scaled_lut_undistorts_like_the_full_size_one():
    w, h = 128, 96
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    # a smooth radial-ish distortion about the centre
    dx, dy = xx - w / 2, yy - h / 2
    k = 1 + 2e-5 * (dx ** 2 + dy ** 2)
    lut = np.stack([(w / 2 + dx * k).ravel(), (h / 2 + dy * k).ravel()], 1)
    m = CameraModel("mono_left", 60.0, 60.0, w / 2, h / 2, G, w, h, lut=lut)
    s = m.scaled(0.5)
    assert s.lut.shape == (64 * 48, 2)
    rng = np.random.default_rng(3)
    base = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 4)
    full_then_small = cv2.resize(m.undistort(base), (64, 48), interpolation=cv2.INTER_AREA)
    small_then_und = s.undistort(cv2.resize(base, (64, 48), interpolation=cv2.INTER_AREA))
    inner = (slice(6, -6), slice(6, -6))
    # (naive value scaling, lut * f, is off by ~0.056 of the range here)
    assert np.abs(full_then_small[inner] - small_then_und[inner]).max() < 0.03 * np.ptp(base)


def test_bad_images(tmp_path):
    bad = tmp_path / "deep.png"
    cv2.imwrite(str(bad), np.zeros((8, 8), np.uint16))
    with pytest.raises(FormatError, match="deep.png.*8-bit"):
        load_image(bad, "gbrg")
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(FormatError, match="colour.png.*single-channel Bayer"):
        load_image(colour, "rggb")
    good = save_bayer_image(tmp_path / "good.png", np.zeros((32, 32, 3), np.uint8), "rggb")
    (tmp_path / "cut.png").write_bytes(good.read_bytes()[:50])
    with pytest.raises(FormatError, match="cut.png"):
        load_image(tmp_path / "cut.png", "rggb")
    with pytest.raises(ValueError, match="Bayer pattern"):
        save_bayer_image(tmp_path / "x.png", np.zeros((4, 4, 3), np.uint8), "rgbg")
