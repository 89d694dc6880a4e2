"""Issue 14 item 10: the simulator writes every camera's ``models/<model>_distortion_lut.bin`` in
the real format (FORMATS.md; the SDK reads it as ``np.fromfile(path, np.double).reshape([2, H*W])
.transpose()``: for each undistorted pixel, row-major, the distorted (x, y), pixel centres at
integer coordinates). The simulator's cameras are pinhole, so the table is the identity and the
pipeline's undistortion leaves every image and label exactly as it was; a non-identity table is
still applied (the identity shortcut cannot hide one)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import PipelineError
from pipeline.robotcar import CAMERAS, CameraModel, identity_lut, load_camera_model, load_image, save_camera_model
from pipeline.sim import calib


def sdk_lut(path: Path) -> np.ndarray:
    """The Oxford SDK's camera_model.CameraModel.__load_lut (with // for Python 3)."""
    lut = np.fromfile(path, np.double)
    lut = lut.reshape([2, lut.size // 2])
    return lut.transpose()


def sdk_undistort(image: np.ndarray, bilinear_lut: np.ndarray) -> np.ndarray:
    """The SDK's CameraModel.undistort (scipy map_coordinates, order 1)."""
    from scipy.ndimage import map_coordinates

    assert image.shape[0] * image.shape[1] == bilinear_lut.shape[0]
    lut = bilinear_lut[:, 1::-1].T.reshape((2, image.shape[0], image.shape[1]))
    return np.rollaxis(np.array([map_coordinates(image[:, :, c], lut, order=1)
                                 for c in range(image.shape[2])]), 0, 3).astype(image.dtype)


def _sizes(drive: Path) -> dict[str, tuple[int, int]]:
    info = json.loads((drive / "sim" / "info.json").read_text())
    return {cam: tuple(wh) for cam, wh in info["camera_sizes"].items()}


def test_simulated_drive_has_real_format_identity_luts(small_drive: Path):
    from pipeline.robotcar import Sequence

    models = small_drive.parent / "models"
    seq = Sequence(small_drive)
    for cam, (model_name, pattern, _) in CAMERAS.items():
        w, h = _sizes(small_drive)[cam]
        path = models / f"{model_name}_distortion_lut.bin"
        assert path.is_file(), f"{path} missing: the SDK's CameraModel refuses the camera"
        assert path.stat().st_size == 2 * w * h * np.dtype(np.float64).itemsize
        lut = sdk_lut(path)
        assert lut.dtype == np.float64 and lut.shape == (w * h, 2)
        # every pixel centre (row i, column j) maps to itself: x = j, y = i
        k = np.arange(w * h)
        np.testing.assert_array_equal(lut[:, 0], k % w)
        np.testing.assert_array_equal(lut[:, 1], k // w)
        # on disk: all x first, then all y (the SDK's (2, H*W) reshape), little-endian float64
        raw = np.frombuffer(path.read_bytes(), "<f8")
        np.testing.assert_array_equal(raw[:w * h], k % w)
        np.testing.assert_array_equal(raw[w * h:], k // w)

        model = seq.camera_model(cam)             # the project's reader, size from the images
        assert (model.width, model.height) == (w, h)
        assert model.lut is not None and model.lut.shape == (w * h, 2) and model.lut_is_identity
        np.testing.assert_array_equal(model.lut, lut)
        np.testing.assert_array_equal(load_camera_model(models, cam, w, h).lut, lut)

        t = seq.timestamps(cam)[0]
        rgb = load_image(seq.path(cam, t), pattern)
        label = cv2.imread(str(small_drive / "sim" / cam / f"{t}.png"), cv2.IMREAD_UNCHANGED)
        # the pipeline's undistortion: the same pixels (labels of synthetic drives unchanged) ...
        np.testing.assert_array_equal(model.undistort(rgb), rgb)
        np.testing.assert_array_equal(model.undistort(label, "nearest"), label)
        # ... which is what remapping through the table really gives (the skip is honest) ...
        np.testing.assert_array_equal(model._remap(rgb, "linear"), rgb)
        np.testing.assert_array_equal(model._remap(label, "nearest"), label)
        # ... and what the SDK's own undistort gives
        np.testing.assert_array_equal(sdk_undistort(rgb, lut), rgb)


def test_segment_stage_labels_unchanged_with_identity_and_moved_with_other_lut(small_drive: Path, tmp_path: Path):
    from pipeline.stages import segment

    cam, model_name = "mono_left", "mono_left"
    w, h = _sizes(small_drive)[cam]
    t = int(sorted(os.listdir(small_drive / "sim" / cam))[0].split(".")[0])
    label = cv2.imread(str(small_drive / "sim" / cam / f"{t}.png"), cv2.IMREAD_UNCHANGED)
    src = small_drive / cam / f"{t}.png"
    meta = {"sequence": str(small_drive), "calibration": str(small_drive.parent), "camera": cam, "timestamp": t}
    np.testing.assert_array_equal(segment._undistorted_label(label, meta), label)
    np.testing.assert_array_equal(segment.load_rgb(src, meta), load_image(src, CAMERAS[cam][1]))

    # the same drive with a LUT that samples one pixel to the right: undistorted(i, j) = raw(i, j + 1)
    cal = tmp_path / "cal"
    shutil.copytree(small_drive.parent / "extrinsics", cal / "extrinsics")
    shutil.copytree(small_drive.parent / "models", cal / "models")
    shifted = identity_lut(w, h)
    shifted[:, 0] += 1.0
    m = load_camera_model(cal / "models", model_name, w, h)
    save_camera_model(cal / "models", CameraModel(m.name, m.fx, m.fy, m.cx, m.cy, m.G_camera_image, w, h,
                                                  lut=shifted))
    meta2 = dict(meta, calibration=str(cal))
    got = segment._undistorted_label(label, meta2)
    np.testing.assert_array_equal(got[:, :-1], label[:, 1:])
    assert (got[:, -1] == 0).all() and not np.array_equal(got, label)
    rgb = load_image(src, CAMERAS[cam][1])
    np.testing.assert_array_equal(segment.load_rgb(src, meta2)[:, :-1], rgb[:, 1:])


def test_nearly_identity_lut_is_remapped(tmp_path: Path):
    """One entry off by one pixel: not the identity, so undistort remaps (no tolerance)."""
    w, h = 40, 30
    G = calib.G_CAMERA_IMAGE
    lut = identity_lut(w, h)
    lut[5 * w + 7] = (8.0, 5.0)            # undistorted (5, 7) samples distorted (5, 8)
    save_camera_model(tmp_path, CameraModel("mono_rear", 20.0, 20.0, 20.0, 15.0, G, w, h, lut=lut))
    m = load_camera_model(tmp_path, "mono_rear", w, h)
    assert not m.lut_is_identity
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    img[5, 8] = (1, 2, 3)
    img[5, 7] = (200, 201, 202)
    und = m.undistort(img)
    expect = img.copy()
    expect[5, 7] = img[5, 8]
    np.testing.assert_array_equal(und, expect)
    np.testing.assert_array_equal(sdk_undistort(img, sdk_lut(tmp_path / "mono_rear_distortion_lut.bin")), expect)
    # a sub-pixel shift everywhere is applied too
    lut2 = identity_lut(w, h) + 0.5
    m2 = CameraModel("mono_rear", 20.0, 20.0, 20.0, 15.0, G, w, h, lut=lut2)
    assert not m2.lut_is_identity and not np.array_equal(m2.undistort(img), img)
    # the identity, written and read back, is recognised; scaling keeps it exact
    save_camera_model(tmp_path, CameraModel("mono_rear", 20.0, 20.0, 20.0, 15.0, G, w, h, lut=identity_lut(w, h)))
    mi = load_camera_model(tmp_path, "mono_rear", w, h)
    assert mi.lut_is_identity and mi.undistort(img) is img
    s = mi.scaled(2.0)
    np.testing.assert_array_equal(s.lut, identity_lut(2 * w, 2 * h))
    # a LUT of the wrong size for the image is refused, identity or not
    with pytest.raises(ValueError, match="model is"):
        mi.undistort(img[:-2])


def test_calibration_fingerprint_and_install_see_the_lut(tmp_path: Path):
    from pipeline.engine.calibration import CalibrationDigests, sensor_files
    from pipeline.engine.fingerprint import FileHashCache
    from pipeline.sim import drive

    assert "models/mono_left_distortion_lut.bin" in sensor_files("mono_left")
    assert "models/stereo_narrow_left_distortion_lut.bin" in sensor_files("stereo/centre")

    scale = drive.PRESETS["tiny"].camera_scale
    parent = tmp_path / "parent"
    parent.mkdir()
    drive._write_calibration(tmp_path / "c1", scale)
    models_tmp = tmp_path / "c1" / "models"
    assert sorted(p.name for p in models_tmp.glob("*_distortion_lut.bin")) == sorted(
        f"{m}_distortion_lut.bin" for m, _, _ in CAMERAS.values())
    drive._install_calibration(tmp_path / "c1", parent)
    lut_file = parent / "models" / "mono_left_distortion_lut.bin"
    before = lut_file.read_bytes()

    def digest() -> str:
        return CalibrationDigests([parent / "d"], {"d": parent}, FileHashCache(tmp_path / "h.json")
                                  ).calibration_part("d", ("mono_left",))

    d0 = digest()
    # the same calibration again: accepted
    drive._write_calibration(tmp_path / "c2", scale)
    drive._install_calibration(tmp_path / "c2", parent)
    assert lut_file.read_bytes() == before and digest() == d0
    # a calibration differing only in one LUT: refused, nothing replaced
    drive._write_calibration(tmp_path / "c3", scale)
    other = tmp_path / "c3" / "models" / "mono_left_distortion_lut.bin"
    data = bytearray(other.read_bytes())
    data[8:16] = np.float64(0.25).tobytes()
    other.write_bytes(bytes(data))
    with pytest.raises(PipelineError, match="different calibration"):
        drive._install_calibration(tmp_path / "c3", parent)
    assert lut_file.read_bytes() == before
    # and the fingerprint of mono_left items follows the LUT's content
    lut_file.write_bytes(bytes(data))
    assert digest() != d0
    lut_file.write_bytes(before)
    assert digest() == d0
