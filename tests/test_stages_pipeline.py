"""The four stages end to end on the small simulated drive, checked against the simulator's
ground truth: fused point labels, accumulated range, stacked alignment of a stationary pole,
and per-item failures for bad inputs."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.classes import TRAIN_ID
from pipeline.config import Config, load_config
from pipeline.engine.item_filter import ItemFilter
from pipeline.engine.plan import build_plan
from pipeline.engine.report import StageOutcome, stage_outcomes
from pipeline.engine.runner import run_pipeline
from pipeline.stages._io import read_npz
from pipeline.stages.polar_labels import read_polar_labels

REPO = Path(__file__).resolve().parents[1]


def _config(seq: Path, root: Path, edit=None, **segment) -> Config:
    """stages.yaml on ``seq`` with ``segment`` params changed (and ``edit(raw)``), its work dir
    and shards under ``root``."""
    raw = yaml.safe_load((REPO / "stages.yaml").read_text())
    raw["dataset"]["sequences"] = [str(seq)]
    raw["paths"] = {"work": str(root / "work"), "shards": str(root / "shards"), "runs": str(root / "runs")}
    raw["stages"]["segment"].update(segment)
    if edit is not None:
        edit(raw)
    root.mkdir(parents=True, exist_ok=True)
    (root / "stages.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    return load_config(root / "stages.yaml")


def _run(cfg: Config, item_filter: ItemFilter | None = None) -> dict[str, StageOutcome]:
    """The engine in this process; what became of each stage's items."""
    run_pipeline(cfg, scheduler="synchronous", progress=False, remote=False, out=lambda s: None,
                 item_filter=item_filter)
    return stage_outcomes(build_plan(cfg, item_filter=item_filter))


@pytest.fixture(scope="module")
def clean_run(small_drive, tmp_path_factory):
    """All four stages with a noise-free oracle (the truth segmenter)."""
    root = tmp_path_factory.mktemp("stages-work")
    cfg = _config(small_drive, root, oracle_bloat_px=0, oracle_edge_noise=0.0, oracle_swap_prob=0.0)
    return small_drive, _run(cfg)


def _newest(item) -> int:
    m = item.meta
    return int(m["timestamp"]) if "timestamp" in m else int(m["timestamps"][0])


def test_every_item_of_the_clean_drive_succeeds(clean_run):
    _, runs = clean_run
    for name, r in runs.items():
        assert r.items, f"{name} planned nothing"
        assert not r.errors, f"{name}: {list(r.errors.items())[:3]}"


def test_fused_labels_agree_with_the_simulator_point_labels(clean_run):
    seq, runs = clean_run
    fuse = runs["fuse"]
    agree = total = 0
    for it in fuse.items[::5]:
        z = read_npz(fuse.output(it.key), ("label", "camera", "points", "timestamp"))
        lidar, ts = it.meta["lidar"], it.meta["timestamp"]
        truth = np.fromfile(seq / "sim" / lidar / f"{ts}.bin", dtype=np.uint8)
        assert truth.shape == z["label"].shape
        lab = z["label"] != 255
        assert ((z["camera"] >= 0) == lab).all()
        agree += int((z["label"][lab] == truth[lab]).sum())
        total += int(lab.sum())
    assert total > 1000
    assert agree / total > 0.85, f"only {agree / total:.3f} of fused labels match the truth"


def test_accumulated_labels_reach_beyond_40m(clean_run):
    _, runs = clean_run
    acc = runs["accumulate"]
    far = 0
    for it in acc.items:
        label, count = read_polar_labels(acc.output(it.key))
        z = {"label": label, "count": count}
        assert z["label"].shape == (400, 3768) and z["count"].dtype == np.uint16
        far += int((z["count"][:, int(40 / 0.0432):] > 0).sum())
    assert far > 100


def test_stack_samples_follow_the_contract(clean_run):
    _, runs = clean_run
    st = runs["stack"]
    assert st.items
    for it in st.items:
        with np.load(st.output(it.key), allow_pickle=False) as z:
            assert z["radar"].shape == (3, 320, 320) and z["radar"].dtype == np.uint8
            assert z["label"].shape == (320, 320) and z["label"].dtype == np.uint8
            assert z["pose"].shape == (4, 4) and z["timestamp"].dtype == np.int64
            assert str(z["split"]) in ("train", "val", "test", "none")
            assert str(z["sequence"]) == it.sequence
            assert float(z["resolution_m"]) == 0.5
            assert set(np.unique(z["label"])) <= set(range(7)) | {255}
        assert st.results[it.key]["split"] == str(np.load(st.output(it.key))["split"])


def _poles(seq: Path) -> np.ndarray:
    """(x, y) of static, isolated poles from sim/world.json, in the pose chain's world (the INS
    northing/easting = the simulator's utm_origin + world x, y; sim/info.json)."""
    doc = json.loads((seq / "sim" / "world.json").read_text())
    origin = np.array(json.loads((seq / "sim" / "info.json").read_text())["utm_origin"], float)
    objs = doc["objects"]
    cen = np.array([np.mean(o["polygon"], axis=0) for o in objs]) + origin
    static = np.array([np.allclose(o["velocity"], 0) for o in objs])
    pole = np.array([o["train_id"] == TRAIN_ID["pole"] for o in objs]) & static
    out = []
    for k in np.nonzero(pole)[0]:
        d = np.linalg.norm(cen - cen[k], axis=1)
        d[d < 0.5] = np.inf                  # itself, and a sign or light mounted on it
        if d.min() > 3.0:
            out.append(cen[k])
    return np.array(out)


def _peak(img: np.ndarray, i: int, j: int, r: int = 2) -> np.ndarray:
    """Position (row, col) of the brightest pixel within r px of (i, j)."""
    win = img[i - r:i + r + 1, j - r:j + r + 1]
    return np.array(np.unravel_index(np.argmax(win), win.shape)) + (i - r, j - r)


def test_a_stationary_pole_lines_up_in_all_three_channels(clean_run):
    from pipeline.geometry import se3_inverse
    from pipeline.geometry.polar import cartesian_grid, polar_to_cartesian
    from pipeline.robotcar import load_radar
    seq, runs = clean_run
    st = runs["stack"]
    poles = _poles(seq)
    assert len(poles), "no isolated static pole in the small drive"
    offsets, control = [], []
    for it in st.items:
        with np.load(st.output(it.key)) as z:
            radar, pose, res = z["radar"], z["pose"], float(z["resolution_m"])
        W = radar.shape[-1]
        prev = load_radar(it.inputs[1])      # control: the previous scan without compensation
        raw_prev = polar_to_cartesian(prev.power, prev.azimuths, res, W)
        p = np.c_[poles, np.zeros(len(poles)), np.ones(len(poles))] @ se3_inverse(pose).T
        X, Y = cartesian_grid(res, W)
        for x, y in p[:, :2]:
            if not 8.0 < np.hypot(x, y) < 40.0:
                continue
            i = int(np.argmin(np.abs(X[:, 0] - x)))
            j = int(np.argmin(np.abs(Y[0, :] - y)))
            if not (10 <= i < W - 10 and 10 <= j < W - 10):
                continue
            # the pole: the newest channel's brightest pixel within 2 px of its true pixel, a
            # clear return (top decile of its 17 x 17 px surroundings)
            p0 = _peak(radar[0], i, j)
            if np.abs(p0 - (i, j)).max() > 1 or radar[0][tuple(p0)] < np.percentile(
                    radar[0, i - 8:i + 9, j - 8:j + 9], 90):
                continue
            offsets += [int(np.abs(_peak(radar[c], *p0) - p0).max()) for c in (1, 2)]
            control.append(int(np.abs(_peak(raw_prev, *p0) - p0).max()))
    offsets, control = np.array(offsets), np.array(control)
    assert len(control) >= 5, f"only {len(control)} pole sightings"
    # within one pixel; a pole's return is ~2 px wide, so the brightest pixel of a channel may
    # sit on either half of it: a few 2 px readings, never more
    msg = f"channel offsets from the newest (px): {offsets.tolist()}"
    assert offsets.max() <= 2 and np.mean(offsets <= 1) >= 0.85, msg
    # the same measurement sees the ego-motion (~10 m/s: ~5 px between scans at 0.5 m/px) when
    # the previous scan is not compensated, so the check above can fail
    assert np.mean(control <= 1) < 0.5, f"uncompensated offsets (px): {control.tolist()}"


def _link_copy(src: Path, dst: Path) -> None:
    """A sequence copy made of symlinks (cheap), with real directories so files can be swapped."""
    for root, dirs, files in os.walk(src):
        r = Path(root)
        out = dst / r.relative_to(src)
        out.mkdir(parents=True, exist_ok=True)
        for f in files:
            os.symlink(r / f, out / f)


def test_bad_inputs_fail_only_their_items_with_a_message_naming_the_file(small_drive, tmp_path):
    from pipeline.robotcar import read_timestamps, write_timestamps
    root = tmp_path / "bad"
    seq = root / small_drive.name
    _link_copy(small_drive, seq)
    for d in ("extrinsics", "models"):
        os.symlink(small_drive.parent / d, root / d)
    cfg = _config(seq, tmp_path, edit=lambda raw: raw["stages"]["accumulate"].update(window_before_s=0.3,
                                                                                   window_after_s=0.3))
    # narrow the run to five radar scans around the middle (and what they need)
    radar_ts = read_timestamps(seq / "radar.timestamps")
    mid = len(radar_ts) // 2
    keep_radar = set(int(t) for t in radar_ts[mid - 2:mid + 3])

    # plan once to pick the victims among the items those radar scans need
    plan = build_plan(cfg)
    seg_items, fuse_items = ([pi.item for pi in plan.items[s]] for s in ("segment", "fuse"))
    acc_items = [pi.item for pi in plan.items["accumulate"] if pi.item.meta["timestamp"] in keep_radar]
    acc_items.sort(key=lambda i: i.meta["timestamp"])
    deps = [{k for _, k in i.deps} for i in acc_items]
    by_key = {i.key: i for i in fuse_items}
    only_first = sorted(deps[0] - set().union(*deps[1:]))
    only_last = sorted(deps[-1] - set().union(*deps[:-1]))
    bad_fuse = only_first[0]                       # a LiDAR scan only the first radar scan uses
    bad_seg = by_key[only_last[-1]].deps[0][1]     # an image a scan of only the last one uses
    assert not any(("segment", bad_seg) in by_key[k].deps for d in deps[:-1] for k in d)
    # 1. a corrupt camera label image (the oracle's input) that a needed LiDAR scan uses
    img = Path(next(i for i in seg_items if i.key == bad_seg).inputs[0])
    img.unlink()
    img.write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    # 2. a LiDAR file missing
    lid = Path(by_key[bad_fuse].inputs[0])
    lid.unlink()
    # 3. a radar scan with no pose coverage: a copy of the last scan, 30 s after the drive
    last = int(radar_ts[-1])
    late = last + 30_000_000
    from pipeline.robotcar import load_radar, save_radar
    scan = load_radar(seq / "radar" / f"{last}.png")
    scan.timestamps = scan.timestamps + 30_000_000
    (seq / "radar.timestamps").unlink()
    write_timestamps(seq / "radar.timestamps", np.append(radar_ts, late))
    save_radar(seq / "radar" / f"{late}.png", scan)
    keep_radar.add(late)

    runs = _run(cfg, item_filter=lambda s, items: [i for i in items if s not in ("accumulate", "stack")
                                                   or _newest(i) in keep_radar])
    seg_err = runs["segment"].errors
    assert list(seg_err) == [bad_seg] and str(img) in seg_err[bad_seg]
    fuse_err = runs["fuse"].errors
    assert str(lid) in fuse_err[bad_fuse]
    users_of_bad_seg = {i.key for i in runs["fuse"].items if ("segment", bad_seg) in i.deps}
    assert set(fuse_err) == {bad_fuse} | users_of_bad_seg
    acc_err = runs["accumulate"].errors
    late_key = f"{seq.name}/radar/{late}"
    assert f"{late}.png" in acc_err[late_key] and "pose" in acc_err[late_key]
    bad_fuse_keys = set(fuse_err)
    for it in runs["accumulate"].items:
        if it.key == late_key:
            continue
        depends_on_bad = any(k in bad_fuse_keys for _, k in it.deps)
        assert (it.key in acc_err) == depends_on_bad, it.key
    assert len(acc_err) < len(runs["accumulate"].items)
    for it in runs["stack"].items:
        assert (it.key in runs["stack"].errors) == (it.deps[0][1] in acc_err)
