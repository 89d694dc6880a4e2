"""The radar power image's numba path against its numpy reference, and the radar PNG settings."""

import numpy as np
import pytest

from pipeline.geometry.polar import N_AZIMUTHS, N_BINS
from pipeline.robotcar import load_radar
from pipeline.robotcar.radar import RadarScan, encode_radar
from pipeline.sim import drive, radar, radar_power


def _signal(seed: int) -> np.ndarray:
    """Sparse non-negative target power like simulate_scan's: clusters, isolated cells, cells
    at both row ends, a wide dynamic range (some below the live threshold after the blur)."""
    rng = np.random.default_rng(seed)
    sig = np.zeros((N_AZIMUTHS, N_BINS))
    n = 30000
    a = rng.integers(0, N_AZIMUTHS, n)
    k = np.clip((rng.integers(0, N_BINS, n) + rng.integers(0, 30, n)), 0, N_BINS - 1)
    np.add.at(sig, (a, k), 10.0 ** rng.uniform(-22, -4, n))
    sig[:, 0] += 1e-6
    sig[::3, -1] += 1e-7
    sig[5, :] = 10.0 ** rng.uniform(-20, -5, N_BINS)     # a dense row
    return sig


@pytest.mark.parametrize("seed", [0, 1])
def test_power_kernels_equal_reference(seed):
    sig = _signal(seed)
    rng = np.random.default_rng(seed + 10)
    slope = rng.uniform(-0.06, 0.06, N_AZIMUTHS)
    oz = np.full(N_AZIMUTHS, -1.84479)
    if seed:
        oz[200:] += 0.01                                         # two radar heights
    got = radar_power.to_power(sig, slope, oz, np.random.default_rng(7), kernel=True)
    ref = radar_power.to_power_reference(sig, slope, oz, np.random.default_rng(7))
    assert got.dtype == np.uint8 and got.shape == (N_AZIMUTHS, N_BINS)
    assert np.array_equal(got, ref)


def test_radar_pngs_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    power = rng.integers(0, 256, (N_AZIMUTHS, N_BINS), dtype=np.uint8)
    ts = radar.azimuth_times(1_547_121_600_300_000)
    scan = RadarScan(timestamps=ts, encoder=radar.encoder_values(), valid=np.ones(N_AZIMUTHS, bool), power=power)
    import cv2
    truth = np.repeat(np.array([0, 3, 255], np.uint8), [1000, 40, N_BINS - 1040])[None].repeat(N_AZIMUTHS, 0)
    for reference in (False, True):          # pipeline.sim.png, then the cv2 reference
        drive._write_png(tmp_path / "p.png", encode_radar(scan), drive.PNG_RADAR_POWER, reference=reference)
        back = load_radar(tmp_path / "p.png")
        assert np.array_equal(back.power, power) and np.array_equal(back.timestamps, ts)
        drive._write_png(tmp_path / "t.png", truth, drive.PNG_RADAR_TRUTH, reference=reference)
        assert np.array_equal(cv2.imread(str(tmp_path / "t.png"), cv2.IMREAD_UNCHANGED), truth)


def test_fill_truth_kernel_equals_reference():
    rng = np.random.default_rng(4)
    n = 5000
    ray = rng.integers(0, N_AZIMUTHS, n)
    cls = rng.integers(0, 7, n).astype(np.uint8)                  # 0: no class, skipped
    s_in = rng.uniform(-5, radar.MAX_RANGE_M + 5, n)
    s_out = s_in + rng.exponential(8.0, n) * (rng.random(n) > 0.05) - 0.01 * (rng.random(n) < 0.02)
    got = radar._fill_truth(ray, cls, s_in, s_out, kernel=True)
    ref = radar._fill_truth(ray, cls, s_in, s_out, kernel=False)
    assert np.count_nonzero(ref) > 100_000 and np.array_equal(got, ref)
