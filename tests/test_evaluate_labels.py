"""The label score: strict and tolerant metrics on hand-made polar grids whose answers are known."""

from __future__ import annotations

import numpy as np

from pipeline.classes import CONSTRUCTION, EMPTY, POLE, VEHICLE
from pipeline.label_eval import evaluate as ev
from pipeline.label_eval import report as label_report
from pipeline.robotcar import RadarScan, save_radar
from pipeline.stages._io import write_label_png
from pipeline.stages.polar_labels import write_polar_labels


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
    table = label_report.format_label_table(r)
    assert "Construction" in table and "80m+" in table
    label_report.plot_summary(r, tmp_path / "fig.png", {"a": r, "b": r})
    assert (tmp_path / "fig.png").stat().st_size > 1000


def _visible():
    """A wall at bins 500.. on azimuths 100-109: Empty in front, Construction for 23 bins
    (~1 m), hidden (255) beyond; every other ray Empty."""
    t = np.zeros((400, 3768), np.uint8)
    t[100:110, 500:523] = CONSTRUCTION
    t[100:110, 523:] = 255
    return t


def test_labels_on_hidden_cells_are_not_judged_but_wrong_seen_labels_are():
    t = _visible()
    pred = np.zeros_like(t)
    count = np.zeros(t.shape, np.uint16)
    pred[100:110, 500] = CONSTRUCTION          # the wall's face: right
    pred[100:110, 900] = CONSTRUCTION          # a building behind it: hidden, not judged
    count[100:110, 500] = count[100:110, 900] = 2
    s = ev.LabelScore()
    s.add(pred, count, t)
    assert s.summary()["classes"]["Construction"]["precision_tol"] == 1.0
    pred[300, 400] = CONSTRUCTION              # on a seen, truly Empty cell: wrong
    count[300, 400] = 1
    s = ev.LabelScore()
    s.add(pred, count, t)
    assert s.summary()["classes"]["Construction"]["precision_tol"] == round(10 / 11, 4)


def test_strong_return_audit_counts_object_echoes_labelled_empty():
    t = _visible()
    power = np.zeros(t.shape, np.uint8)
    power[100:110, 500:504] = 200               # the wall's echo: 40 strong object cells
    power[200:205, 1000] = 90                   # clutter on truly Empty cells: 5 strong Empty
    pred = np.zeros_like(t)                     # 'unlabelled: empty': everything Empty
    count = np.zeros(t.shape, np.uint16)
    s = ev.LabelScore()
    s.add(pred, count, t, power)
    a = s.summary()["audit"]
    assert a["object_as_empty"] == 1.0 and a["empty_precision"] == round(5 / 45, 4)
    assert a["bands"]["20-40m"]["strong_object_cells"] == 40
    pred[100:110, 500:504] = CONSTRUCTION       # the wall's echo labelled: no object is Empty
    pred[:, 1500:] = 255                        # far cells unobserved: not Empty either
    s = ev.LabelScore()
    s.add(pred, count, t, power)
    a = s.summary()["audit"]
    assert a["object_as_empty"] == 0.0 and a["empty_precision"] == 1.0
    # over all cells: the wall's depth behind its face (10 x 19 cells) is labelled Empty, wrongly
    n_empty = 10 * (500 + 19) + 390 * 1500
    assert s.summary()["empty_precision"] == round((n_empty - 190) / n_empty, 4)


def test_cartesian_score_counts_ignore_as_empty_and_where_labelled():
    from pipeline.label_eval.audit import CartesianScore

    truth = np.zeros((8, 8), np.uint8)
    truth[2:4, 2:4] = VEHICLE
    truth[7] = 255
    label = truth.copy()
    s = CartesianScore()
    s.add(label, truth)
    r = s.summary()
    assert r["ignore_as_empty"]["miou_non_empty"] == 1.0 and r["where_labelled"]["miou"] == 1.0
    label[2:4, 2:4] = 255                        # the vehicle unlabelled
    s = CartesianScore()
    s.add(label, truth)
    r = s.summary()
    assert r["ignore_as_empty"]["iou"][VEHICLE] == 0.0          # taught as Empty
    assert r["where_labelled"]["iou"][VEHICLE] is None          # not scored where unlabelled
    assert r["labelled_fraction"] == round((56 - 4) / 56, 4)


def test_object_pixels_kept_counts_what_the_cartesian_sampling_keeps():
    from pipeline.geometry.polar import PolarResampler
    from pipeline.stages.stack import _object_pixels

    az = np.arange(400) * (2 * np.pi / 400)
    sampler = PolarResampler(az, 0.5, 320)
    polar = np.zeros((400, 3768), np.uint8)
    rng = np.random.default_rng(3)
    polar[rng.integers(0, 400, 60), rng.integers(100, 1800, 60)] = VEHICLE   # single cells
    foot = sampler.footprint(polar, fill=255)
    c = _object_pixels(sampler, polar, foot)
    assert c["object_pixels_held"] >= 50 and c["object_pixels_kept"] == c["object_pixels_held"]
    near = sampler.nearest(polar, fill=255)
    c = _object_pixels(sampler, polar, near)
    assert c["object_pixels_kept"] < 0.6 * c["object_pixels_held"]     # nearest misses most single cells


def test_visible_beam_truth_gets_its_own_table_where_the_drive_has_it(tmp_path):
    """score_work/score_all score the beam-width visible truth (sim/radar_visible_beam) beside the
    visible and occupancy ones; a drive without it gets None and the report says so."""
    seq, work = tmp_path / "seq", tmp_path / "work"
    centre = _visible()
    beam = centre.copy()
    beam[100:110, 480:500] = CONSTRUCTION       # a side sub-ray meets the wall ~0.9 m nearer
    pred = np.zeros_like(centre)
    count = np.zeros(centre.shape, np.uint16)
    pred[100:110, 480] = CONSTRUCTION           # a label on the nearer part of the wall
    count[100:110, 480] = 2
    (work / "seq" / "accumulate" / "radar").mkdir(parents=True)
    write_polar_labels(work / "seq" / "accumulate" / "radar" / "7.npz", pred, count)
    for d, t in (("radar", _truth()), ("radar_visible", centre), ("radar_visible_beam", beam)):
        (seq / "sim" / d).mkdir(parents=True)
        write_label_png(seq / "sim" / d / "7.png", t)
    save_radar(seq / "radar" / "7.png", RadarScan(timestamps=np.arange(400, dtype=np.int64),
                                                  encoder=np.arange(400, dtype=np.uint16),
                                                  valid=np.ones(400, bool), power=np.zeros(centre.shape, np.uint8)))
    doc = ev.score_work(work, [seq])
    assert set(doc) == {"visible", "occupancy", "visible_beam"}
    assert doc["visible"]["classes"]["Construction"]["precision_tol"] == 0.0     # Empty on the centre ray
    assert doc["visible_beam"]["classes"]["Construction"]["precision_tol"] == 1.0
    text = label_report.format_report(doc)
    assert "== weak labels vs VISIBLE truth (what the radar can see) ==" in text
    assert "== weak labels vs VISIBLE truth over the beam" in text and "OCCUPANCY" in text
    assert text.count("strict mIoU") == 3
    for p in (seq / "sim" / "radar_visible_beam").iterdir():
        p.unlink()
    doc = ev.score_work(work, [seq])
    assert doc["visible_beam"] is None and doc["visible"] is not None
    text = label_report.format_report(doc)
    assert "no visible truth over the beam under <drive>/sim/radar_visible_beam" in text
    assert text.count("strict mIoU") == 2
