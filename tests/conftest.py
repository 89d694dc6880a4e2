"""Shared fixtures: the real RobotCar sample (../shared/robotcar-sample) and a small simulated
drive made once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DIR = Path(os.environ.get("RSS_SAMPLE_DIR", REPO.parent / "shared" / "robotcar-sample"))
SAMPLE_SEQUENCE = "2019-01-10-14-36-48-radar-oxford-10k-partial"


@pytest.fixture(scope="session")
def robotcar_sample() -> Path:
    """The real sample folder; skipped where it is absent, a failure when RSS_REQUIRE_SAMPLE=1 (CI)."""
    if not (SAMPLE_DIR / SAMPLE_SEQUENCE / "radar").is_dir():
        msg = (f"real RobotCar sample not found at {SAMPLE_DIR} "
               "(expected ../shared/robotcar-sample beside the repository, or set RSS_SAMPLE_DIR)")
        if os.environ.get("RSS_REQUIRE_SAMPLE") == "1":
            pytest.fail(msg + "; RSS_REQUIRE_SAMPLE=1 makes this a failure")
        pytest.skip(msg)
    return SAMPLE_DIR


@pytest.fixture(scope="session")
def sample_sequence(robotcar_sample: Path) -> Path:
    return robotcar_sample / SAMPLE_SEQUENCE


@pytest.fixture(scope="session")
def small_drive(tmp_path_factory) -> Path:
    """A small simulated drive (``--preset small``), written once per session; returns the
    sequence directory (calibration lies beside it in its parent)."""
    from pipeline.sim.drive import simulate

    root = tmp_path_factory.mktemp("sim")
    return simulate(root / "sim-small", preset="small", seed=0, progress=False)
