"""The label score: strict and tolerant metrics on hand-made polar grids whose answers are known."""

from __future__ import annotations

import numpy as np

from pipeline.classes import CONSTRUCTION, EMPTY, POLE, VEHICLE
from pipeline.stages import evaluate_labels as ev
from pipeline.stages._io import write_label_png
from pipeline.stages.accumulate import write_polar_labels


def _truth():
    t = np.zeros((400, 3768), np.uint8)
    t[100:110, 500:700] = CONSTRUCTION          # a building ~21.6-30.2 m, 10 azimuths wide
    t[200:202, 1200:1204] = POLE                # a pole at ~52 m
    return t


def test_perfect_surface_labels_score_full_tolerant_precision_and_recall():
    t = _truth()
    pred = np.zeros_like(t)
    count = np.zeros(t.shape, np.uint16)
    pred[100:110, 500] = CONSTRUCTION           # the building's sensor-facing face only
    pred[200:202, 1200] = POLE
    count[100:110, 500] = count[200:202, 1200] = 3
    s = ev.LabelScore()
    s.add(pred, count, t)
    r = s.summary()
    c = r["classes"]
    assert c["Construction"]["precision_tol"] == 1.0 and c["Construction"]["recall_tol"] == 1.0
    assert c["Pole-like"]["f1_tol"] == 1.0 and r["coverage"] == 1.0 and r["accuracy_labelled"] == 1.0
    # strict recall is small: the building's interior (200 bins deep) never gets a label
    assert c["Construction"]["recall"] == 10 / 2000
    assert r["bands"]["20-40m"]["coverage"] == 1.0 and r["bands"]["40-80m"]["coverage"] == 1.0


def test_labels_off_by_more_than_the_tolerance_are_wrong():
    t = _truth()
    s_near, s_far = ev.LabelScore(), ev.LabelScore()
    for s, shift in ((s_near, -2), (s_far, -10)):
        pred = np.zeros_like(t)
        count = np.zeros(t.shape, np.uint16)
        pred[100:110, 500 + shift] = VEHICLE if shift == -10 else CONSTRUCTION
        count[100:110, 500 + shift] = 1
        s.add(pred, count, t)
    near, far = s_near.summary(), s_far.summary()
    assert near["classes"]["Construction"]["precision_tol"] == 1.0       # 2 bins = 0.09 m: fine
    assert far["classes"]["Vehicle"]["precision_tol"] == 0.0             # wrong class, 0.43 m off
    assert far["classes"]["Construction"]["recall_tol"] == 0.0
    assert far["accuracy_labelled"] == 0.0
    # boundary cells of the building are 10 cells, of the pole 2
    assert near["classes"]["Construction"]["true_boundary_cells"] == 10


def test_score_outputs_reads_files_and_ignores_255(tmp_path):
    t = _truth()
    pred = np.full_like(t, 255)
    pred[:, :300] = EMPTY
    count = np.zeros(t.shape, np.uint16)
    write_polar_labels(tmp_path / "p.npz", pred, count)
    write_label_png(tmp_path / "t.png", t)
    r = ev.score_outputs([(tmp_path / "p.npz", tmp_path / "t.png")])
    assert r["classes"]["Empty"]["true_cells"] == 400 * 300     # only non-ignored cells scored
    assert r["classes"]["Empty"]["precision"] == 1.0 and r["coverage"] == 0.0
    table = ev.format_table(r)
    assert "Construction" in table and "80m+" in table
    ev.plot_summary(r, tmp_path / "fig.png", {"a": r, "b": r})
    assert (tmp_path / "fig.png").stat().st_size > 1000
