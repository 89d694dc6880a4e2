"""The files of one training run (``<paths.runs>/<run_name>/``), and moving a run aside when
the dataset it was trained on is not the one there now."""

from __future__ import annotations

import os
from pathlib import Path

LAST, BEST, METRICS = "last.pt", "best.pt", "metrics.json"
RUN_FILES = (LAST, BEST, METRICS, "eval.json", "figures")     # what train and evaluate write


def set_aside_other_dataset(run_dir: Path, trained_on: str | None, fingerprint: str) -> Path | None:
    """Where the run's ``last.pt`` was trained on another dataset than ``fingerprint`` (``make
    labels`` changed the labels since), move the run's files into ``previous-<that dataset>/``
    so that ``make train`` trains on the new one from scratch instead of calling the old run
    finished (nothing is deleted); returns that folder, or None where the dataset is the same
    or the checkpoint does not say."""
    if trained_on is None or str(trained_on) == fingerprint:
        return None
    dest = Path(run_dir) / f"previous-{str(trained_on)[:12]}"
    dest.mkdir(exist_ok=True)
    for name in RUN_FILES:
        if (Path(run_dir) / name).exists():
            os.replace(Path(run_dir) / name, dest / name)
    print(f"{Path(run_dir) / LAST} was trained on dataset {trained_on}, the dataset is now {fingerprint}: "
          f"that run moved to {dest}, training from scratch")
    return dest
