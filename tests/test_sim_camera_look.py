"""The cameras' look (pipeline/sim/look.py, frame.py, decals.py): deterministic per seed, the
labels untouched by it, and images whose colours do not give the class away.

Before issue 15 every class had one colour (times 13 shade levels). On the frames below (the
small preset's four cameras at three times), a colour look-up that maps each colour (16 levels
per channel) to its majority trainId in the same frame was right for a median 0.994 of a
frame's pixels (0.987 at worst); one fitted on drives 0 and 3 was right for a median 0.988 of
drive 5's pixels. With the new look: 0.958 (0.942 at worst) and 0.342. A frame's own look-up
stays high because its road and sky are large and each of one colour in that frame; across
drives the road, sky and every object take other materials, so colour says little."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.classes import TRAIN_ID
from pipeline.robotcar import demosaic
from pipeline.sim import calib, camera, decals, look
from pipeline.sim.drive import T0_US, build_scene
from pipeline.sim.frame import NO_NOISE, Frame, bayer_from_code, label_from_code, rgb_from_code

SCALE = 0.25                                      # the small preset's images
CAMERAS = ("stereo/centre", "mono_left", "mono_right", "mono_rear")
Q = 16                                            # colour levels per channel of the look-up


def _pose(route, cam_dir: str, t: int, scale: float = SCALE):
    model, pattern, stem, w, h, _ = calib.CAMERA_RIG[cam_dir]
    pin = camera.Pinhole(*calib.camera_intrinsics(model, scale), int(round(w * scale)), int(round(h * scale)))
    return pin, pattern, route.poses(np.array([t]))[0] @ calib.T_vehicle_sensor(stem)


@pytest.fixture(scope="module")
def scenes():
    return {seed: build_scene(seed, 4.0) for seed in (0, 3, 5)}


def _frames(scenes, seed: int):
    """(label, demosaiced noisy RGB) of each camera at three times of drive `seed`: what a
    segmenter trained on the drive sees."""
    route, world = scenes[seed]
    for dt in (400_000, 1_500_000, 3_000_000):
        t = T0_US + dt
        for cam_dir in CAMERAS:
            pin, pattern, T_wc = _pose(route, cam_dir, t)
            frame = camera.render_code(world, T_wc, t, pin, obj_seed=seed)
            bayer = bayer_from_code(frame, pattern, look.sensor_noise(seed, cam_dir, t))
            yield label_from_code(frame), demosaic(bayer, pattern)


def _counts(label: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """(Q^3, 256) pixel counts per quantised colour and trainId."""
    b = (rgb // (256 // Q)).astype(np.int64)
    key = (b[..., 0] * Q + b[..., 1]) * Q + b[..., 2]
    return np.bincount(key.ravel() * 256 + label.ravel(), minlength=Q ** 3 * 256).reshape(Q ** 3, 256)


def test_colour_alone_does_not_give_the_class(scenes):
    """Within a frame, the majority trainId of each colour is right for fewer pixels than with
    one colour per class (median 0.994, worst 0.987 before; 0.958 now); across drives, a colour
    look-up fitted on two drives is wrong on most of a third's pixels (0.988 right before,
    0.342 now)."""
    within = [c.max(axis=1).sum() / c.sum() for c in (_counts(*f) for f in _frames(scenes, 0))]
    assert np.median(within) < 0.98 and min(within) < 0.97
    fit = sum(_counts(*f) for seed in (0, 3) for f in _frames(scenes, seed))
    table = fit.argmax(axis=1)
    table[fit.sum(axis=1) == 0] = fit.sum(axis=0).argmax()
    across = [c[np.arange(len(table)), table].sum() / c.sum() for c in (_counts(*f) for f in _frames(scenes, 5))]
    assert np.median(across) < 0.6


def test_cars_come_in_many_paints(scenes):
    """One frame's car pixels: several distinct colours, among them several hues."""
    route, world = scenes[0]
    t = T0_US + 1_500_000
    pin, _, T_wc = _pose(route, "stereo/centre", t, scale=1.0)
    label, rgb = camera.render(world, T_wc, t, pin)
    car = label == TRAIN_ID["car"]
    colours, n = np.unique(rgb[car], axis=0, return_counts=True)
    assert (n >= 50).sum() >= 8
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[car]
    hue = hsv[(hsv[:, 1] > 80) & (hsv[:, 2] > 40), 0] // 15              # 12 hue sectors of 30 degrees
    sectors = np.bincount(hue, minlength=12)
    assert (sectors >= 50).sum() >= 2


def test_sky_lightens_towards_the_horizon(scenes):
    """Sky rows of a forward frame: brightness rises monotonically with the row, by a clear step
    between the top of the image and the horizon."""
    route, world = scenes[0]
    t = T0_US + 400_000
    pin, _, T_wc = _pose(route, "stereo/centre", t, scale=0.5)
    label, rgb = camera.render(world, T_wc, t, pin)
    lum = rgb.astype(np.float64).sum(axis=2)
    sky = label == TRAIN_ID["sky"]
    rows = [i for i in range(len(sky)) if sky[i].sum() >= 20]
    mean = np.array([lum[i][sky[i]].mean() for i in rows])
    assert len(rows) > 50 and np.all(np.diff(mean) >= 0) and mean[-1] - mean[0] > 30


def test_noise_is_present_but_small():
    """A flat grey frame through the sensor noise: a std of 1-2.5 levels around the grey, no
    bias; the noise is the same for the same (seed, camera, time) and moves with the time."""
    H, W = 240, 320
    flat = Frame(code=np.full((H, W), 1, np.uint16), label=np.zeros(2, np.uint8),
                 colour=np.full((2, 3), 128, np.uint8), ground=1, fade=np.zeros(H, np.int64),
                 horizon=np.zeros(3, np.uint8), sky_slot=0, sky=np.zeros((H, 3), np.uint8))
    noise = look.sensor_noise(7, "stereo/centre", T0_US)
    img = bayer_from_code(flat, "gbrg", noise).astype(np.float64)
    assert 1.0 < img.std() < 2.5 and abs(img.mean() - 128) < 0.5
    assert np.array_equal(bayer_from_code(flat, "gbrg", look.sensor_noise(7, "stereo/centre", T0_US)), img)
    later = [bayer_from_code(flat, "gbrg", look.sensor_noise(7, "stereo/centre", T0_US + k * 62_500)) for k in range(1, 5)]
    assert any(not np.array_equal(x, img) for x in later)
    assert not np.array_equal(bayer_from_code(flat, "gbrg", look.sensor_noise(7, "mono_left", T0_US)), img)
    assert np.array_equal(bayer_from_code(flat, "gbrg", NO_NOISE), np.full((H, W), 128, np.uint8))


def test_the_look_is_deterministic_per_seed():
    """The same seed from scratch (a new world, new caches): the same slots, tables and Bayer
    bytes; another seed's look on the same world: other colours, the same labels."""
    out = []
    for _ in range(2):
        route, world = build_scene(3, 2.0)
        pin, pattern, T_wc = _pose(route, "mono_left", T0_US + 500_000)
        frame = camera.render_code(world, T_wc, T0_US + 500_000, pin, obj_seed=3)
        out.append((frame, bayer_from_code(frame, pattern, look.sensor_noise(3, "mono_left", T0_US + 500_000))))
    (a, ba), (b, bb) = out
    for f in ("code", "label", "colour", "fade", "horizon", "sky"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    np.testing.assert_array_equal(ba, bb)
    other = camera.render_code(world, T_wc, T0_US + 500_000, pin, obj_seed=4)
    np.testing.assert_array_equal(label_from_code(other), label_from_code(b))
    assert not np.array_equal(rgb_from_code(other), rgb_from_code(b))


def test_labels_are_the_faces_whatever_the_look(scenes, monkeypatch):
    """The label image is the code's trainIds, and windows change colours only: without them
    the code differs where they were and the labels do not."""
    route, world = scenes[0]
    t = T0_US + 1_500_000
    pin, _, T_wc = _pose(route, "mono_right", t, scale=0.5)
    frame = camera.render_code(world, T_wc, t, pin)
    np.testing.assert_array_equal(label_from_code(frame), frame.label[frame.code])
    monkeypatch.setattr(decals, "MAX_DECALS", 0)
    bare = camera.render_code(world, T_wc, t, pin)
    assert (bare.code != frame.code).sum() > 500
    np.testing.assert_array_equal(label_from_code(bare), label_from_code(frame))
