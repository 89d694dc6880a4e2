"""What the engine may trust: calibration and pose files enter item fingerprints (so an edit
reruns exactly the affected items and changes the dataset fingerprint), a dataset whose files
were deleted, truncated or edited is rebuilt rather than called up to date, and a shard whose
compressed chunk no longer decodes is caught by ``verify --deep`` and refused by ``pull``."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import pytest
import yaml

from pipeline.config import load_config
from pipeline.engine import cli as engine_cli
from pipeline.engine.manifest import StageManifest
from pipeline.engine.plan import Plan, build_plan, select_runs
from pipeline.engine.report import status_dict
from pipeline.engine.runner import run_pipeline
from pipeline.errors import FormatError
from pipeline.shards import MANIFEST, open_dataset, sha256_of, verify_dataset, verify_main
from pipeline.sharing import pull, pull_if_available, push
from tests.toy_stages.project import make_project

REPO = Path(__file__).resolve().parents[1]
CAMERAS = ["stereo/centre", "mono_left"]


# ----------------------------------------------------------------------------- helpers
def link_copy(src: Path, dst: Path) -> None:
    """A sequence copy made of symlinks (cheap); ``edit`` replaces a link by a real file."""
    for root, _dirs, files in os.walk(src):
        out = dst / Path(root).relative_to(src)
        out.mkdir(parents=True, exist_ok=True)
        for f in files:
            os.symlink(Path(root) / f, out / f)


def tweak(path: Path, line: int, field: int, sep: str | None = None) -> None:
    """Append a digit to one number of a text file (a real edit that keeps it parseable and
    changes its size, so no cache keyed on size and mtime could miss it)."""
    lines = path.read_text().splitlines()
    line = line % len(lines)
    parts = lines[line].split(sep)
    parts[field] += "1"
    lines[line] = (sep or " ").join(parts)
    path.unlink()   # a link into the shared fixture: never write through it
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def drive(small_drive, tmp_path) -> Path:
    """A stages.yaml over a private copy of the small drive and its calibration (two cameras,
    both LiDARs); returns the config path."""
    root = tmp_path / "raw"
    seq = root / small_drive.name
    link_copy(small_drive, seq)
    for d in ("extrinsics", "models"):
        shutil.copytree(small_drive.parent / d, root / d)
    doc = yaml.safe_load((REPO / "stages.yaml").read_text())
    doc["dataset"].update(name="small", sequences=[str(seq)])
    doc["paths"] = {"work": str(tmp_path / "work"), "shards": str(tmp_path / "shards"),
                    "runs": str(tmp_path / "runs")}
    doc["stages"]["segment"].update(cameras=CAMERAS, lidars=["velodyne_left", "velodyne_right"])
    doc["stages"]["accumulate"].update(window_before_s=1.0, window_after_s=1.0)
    cfg = tmp_path / "stages.yaml"
    cfg.write_text(yaml.safe_dump(doc, sort_keys=False))
    return cfg


def set_config(cfg: Path, fn) -> None:
    doc = yaml.safe_load(cfg.read_text())
    fn(doc)
    cfg.write_text(yaml.safe_dump(doc, sort_keys=False))


def mark_done(plan: Plan) -> None:
    """Record every planned item as done with a one-byte output: a finished run, for free."""
    for stage in plan.stages:
        m = StageManifest(plan.work, stage)
        for pi in plan.items[stage]:
            pi.output.parent.mkdir(parents=True, exist_ok=True)
            pi.output.write_bytes(b"x")
            m.append({"key": pi.key, "stage": stage, "status": "done", "fingerprint": pi.fingerprint,
                      "parts": pi.parts, "output": pi.rel_output, "bytes": 1})
        m.compact()


def reruns(cfg: Path) -> tuple[dict[str, set[str]], dict[str, set[str]], Plan]:
    """(stage -> keys that would run, stage -> their reasons, the plan)."""
    plan = build_plan(load_config(cfg))
    runs, blocked = select_runs(plan)
    assert not blocked
    keys = {s: {pi.key for pi in runs if pi.stage == s} for s in plan.stages}
    why = {s: {pi.reason for pi in runs if pi.stage == s} for s in plan.stages}
    return keys, why, plan


def fingerprints(plan: Plan) -> dict[tuple[str, str], str]:
    return {(s, pi.key): pi.fingerprint for s in plan.stages for pi in plan.items[s]}


@pytest.fixture
def done(drive) -> tuple[Path, Plan]:
    """The drive's config after a (recorded) complete run: nothing left to do."""
    plan = build_plan(load_config(drive))
    mark_done(plan)
    keys, _, _ = reruns(drive)
    assert not any(keys.values())
    return drive, plan


def seq_dir(cfg: Path) -> Path:
    return Path(yaml.safe_load(cfg.read_text())["dataset"]["sequences"][0])


def downstream(plan: Plan, stage: str, changed: set[str]) -> set[str]:
    """Keys of ``stage`` that depend on one of the ``changed`` (stage, key)s."""
    return {pi.key for pi in plan.items[stage] if any(d in changed for d in pi.item.deps)}


# ------------------------------------------------------------------- 1. calibration and poses
def test_lidar_extrinsics_rerun_that_lidars_fuse_items_and_downstream_only(done):
    cfg, before = done
    tweak(seq_dir(cfg).parent / "extrinsics" / "velodyne_left.txt", 0, 0)
    keys, why, plan = reruns(cfg)
    left = {pi.key for pi in plan.items["fuse"] if pi.item.meta["lidar"] == "velodyne_left"}
    assert left and keys["fuse"] == left            # velodyne_right's scans stay done
    assert why["fuse"] == {"stale: calibration changed"}
    assert keys["segment"] == set()                 # the cameras' labels do not depend on it
    assert keys["accumulate"] == downstream(plan, "accumulate", {("fuse", k) for k in left})
    # accumulate reads the LiDAR extrinsics itself: its own fingerprint holds them, not only via fuse
    assert {pi.reason for pi in plan.items["accumulate"]} == {"stale: upstream changed, calibration changed"}
    assert keys["stack"] == downstream(plan, "stack", {("accumulate", k) for k in keys["accumulate"]})
    assert keys["stack"]
    assert plan.dataset_fingerprint() != before.dataset_fingerprint()


def test_radar_extrinsics_rerun_accumulate_and_stack_only(done):
    cfg, before = done
    tweak(seq_dir(cfg).parent / "extrinsics" / "radar.txt", 0, 2)
    keys, why, plan = reruns(cfg)
    assert keys["segment"] == keys["fuse"] == set()
    assert keys["accumulate"] == {pi.key for pi in plan.items["accumulate"]}
    assert keys["stack"] == {pi.key for pi in plan.items["stack"]}
    assert "stale: calibration changed" in why["accumulate"]


@pytest.mark.parametrize("edit", ["model", "lut"])
def test_camera_model_and_lut_rerun_that_cameras_items(done, edit):
    cfg, before = done
    models = seq_dir(cfg).parent / "models"
    if edit == "model":
        tweak(models / "mono_left.txt", 0, 0)
    else:  # a distortion LUT appearing beside the model changes every undistorted label
        (models / "mono_left_distortion_lut.bin").write_bytes(b"\0" * 64)
    keys, why, plan = reruns(cfg)
    mono = {pi.key for pi in plan.items["segment"] if pi.item.meta["camera"] == "mono_left"}
    assert mono and keys["segment"] == mono
    assert why["segment"] == {"stale: calibration changed"}
    users = {pi.key for pi in plan.items["fuse"] if "mono_left" in pi.item.meta["cameras"]}
    assert users and keys["fuse"] == users
    assert plan.dataset_fingerprint() != before.dataset_fingerprint()
    changed = fingerprints(plan).items() - fingerprints(before).items()
    assert all(s != "segment" or k in mono for (s, k), _ in changed)


@pytest.mark.parametrize("source,rel,field", [("ins", "gps/ins.csv", 2), ("vo", "vo/vo.csv", 2),
                                              ("radar_odometry", "gt/radar_odometry.csv", 2)])
def test_the_selected_pose_file_reruns_every_pose_user_and_the_others_nothing(drive, source, rel, field):
    set_config(drive, lambda d: d["dataset"].update(poses=source))
    plan = build_plan(load_config(drive))
    mark_done(plan)
    seq = seq_dir(drive)
    for other in {"gps/ins.csv", "vo/vo.csv", "gt/radar_odometry.csv"} - {rel}:
        tweak(seq / other, len((seq / other).read_text().splitlines()) // 2, field, ",")
    keys, _, _ = reruns(drive)
    assert not any(keys.values()), f"a pose file that {source} does not read reran {keys}"
    tweak(seq / rel, len((seq / rel).read_text().splitlines()) // 2, field, ",")
    keys, why, after = reruns(drive)
    assert keys["segment"] == set()
    for stage in ("fuse", "accumulate", "stack"):
        assert keys[stage] == {pi.key for pi in after.items[stage]}, stage
        assert any("poses changed" in w for w in why[stage]), (stage, why[stage])
    assert after.dataset_fingerprint() != plan.dataset_fingerprint()


def test_ins_extrinsics_enter_the_ins_pose_chain(done):
    cfg, before = done
    tweak(seq_dir(cfg).parent / "extrinsics" / "ins.txt", 0, 0)
    keys, why, plan = reruns(cfg)
    assert keys["segment"] == set()
    assert keys["fuse"] == {pi.key for pi in plan.items["fuse"]}
    assert "stale: poses changed" in why["fuse"]


def test_simulator_truth_files_enter_segment_and_stack(done):
    cfg, before = done
    seq = seq_dir(cfg)
    seg = before.items["segment"][0]
    label = Path(seg.item.inputs[0])
    assert label.parent.parent.name == "sim"        # the oracle reads the simulator's label image
    data = label.read_bytes()
    label.unlink()
    label.write_bytes(data + b"\0")
    st = before.items["stack"][0]
    truth = Path(st.item.meta["truth"])
    assert truth.is_relative_to(seq / "sim" / "radar_visible")
    data = truth.read_bytes()
    truth.unlink()
    truth.write_bytes(data + b"\0")
    keys, why, plan = reruns(cfg)
    assert keys["segment"] == {seg.key}
    assert st.key in keys["stack"] and "inputs changed" in plan.index[("stack", st.key)].reason


def test_a_checkpoint_named_in_params_enters_by_content(drive, tmp_path):
    ckpt = tmp_path / "segmenter.pt"
    ckpt.write_bytes(b"weights v1")
    set_config(drive, lambda d: d["stages"]["segment"].update(backend="torchscript", checkpoint=str(ckpt)))
    plan = build_plan(load_config(drive))
    mark_done(plan)
    ckpt.write_bytes(b"weights v2, retrained")
    keys, why, after = reruns(drive)
    assert keys["segment"] == {pi.key for pi in after.items["segment"]}
    assert why["segment"] == {"stale: a file named in params changed"}
    assert after.dataset_fingerprint() != plan.dataset_fingerprint()


def test_fresh_work_dirs_agree_only_when_calibration_agrees(drive, tmp_path):
    fp = build_plan(load_config(drive)).dataset_fingerprint()
    set_config(drive, lambda d: d["paths"].update(work=str(tmp_path / "work2")))
    assert build_plan(load_config(drive)).dataset_fingerprint() == fp       # same inputs: shareable
    tweak(seq_dir(drive).parent / "extrinsics" / "velodyne_right.txt", 0, 1)
    set_config(drive, lambda d: d["paths"].update(work=str(tmp_path / "work3")))
    assert build_plan(load_config(drive)).dataset_fingerprint() != fp      # other calibration: not


# ------------------------------------------------------------------- 2. the dataset's own files
def run(cfg: Path, **kw) -> tuple[int, list[str]]:
    lines: list[str] = []
    rc = run_pipeline(load_config(cfg), scheduler="synchronous", progress=False, out=lines.append,
                      shards="pipeline.shards", **kw)
    return rc, lines


def work_mtimes(root: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in (root / "work").glob("*/*/**/*.*")}


@pytest.fixture
def built(tmp_path) -> Path:
    """A toy project run once with the real shard writer; returns the config path."""
    cfg = make_project(tmp_path, n_items=4)
    rc, out = run(cfg)
    assert rc == 0, out
    return cfg


def damage(dataset: Path, how: str) -> Path:
    """Damage one listed file of the dataset; returns it."""
    manifest = json.loads((dataset / MANIFEST).read_text())
    target = dataset / (manifest["index"]["file"] if how == "index" else manifest["shards"][0]["file"])
    data = target.read_bytes()
    if how in ("delete", "index"):
        target.unlink()
    elif how == "truncate":
        target.write_bytes(data[: len(data) // 2])
    elif how == "flip":
        target.write_bytes(data[:-100] + bytes([data[-100] ^ 0xFF]) + data[-99:])
    return target


@pytest.mark.parametrize("how", ["delete", "truncate", "index"])
def test_a_missing_or_truncated_file_is_reported_and_rebuilt_from_the_stage_outputs(built, how, capsys):
    dataset = built.parent / "shards" / "toy"
    target = damage(dataset, how)
    st = status_dict(build_plan(load_config(built)))
    assert st["dataset"].startswith("damaged: ") and str(target) in st["dataset"]
    assert engine_cli.status_main(["--config", str(built)]) == 0
    assert "damaged" in capsys.readouterr().out
    before = work_mtimes(built.parent)
    rc, out = run(built)
    assert rc == 0, out
    assert any("is damaged" in line for line in out) and not any("up to date" in line for line in out)
    assert work_mtimes(built.parent) == before        # rewritten from the stage outputs, nothing recomputed
    assert target.is_file() and verify_dataset(dataset) == []
    rc, out = run(built)
    assert rc == 0 and out[-1].endswith("nothing to do")


def test_a_flipped_byte_needs_verify_to_be_seen_and_is_then_rebuilt(built):
    dataset = built.parent / "shards" / "toy"
    damage(dataset, "flip")
    assert status_dict(build_plan(load_config(built)))["dataset"] == "up to date"   # same size: the cheap check
    st = status_dict(build_plan(load_config(built)), verify=True)
    assert st["dataset"].startswith("damaged: ") and "sha256" in st["dataset"]
    rc, out = run(built, dry_run=True, verify=True)
    assert rc == 0 and any("is damaged" in line for line in out)
    assert verify_dataset(dataset) != []              # a dry run changes nothing
    rc, out = run(built, verify=True)
    assert rc == 0, out
    assert verify_dataset(dataset) == []
    rc, out = run(built, verify=True)
    assert rc == 0 and out[-1].endswith("nothing to do")


def test_a_damaged_dataset_whose_stage_output_is_gone_reruns_that_item(built):
    dataset = built.parent / "shards" / "toy"
    damage(dataset, "delete")
    gone = next((built.parent / "work").glob("*/sample/**/*.npz"))
    gone.unlink()
    rc, out = run(built)
    assert rc == 0, out
    assert any(line.startswith("sample: 1 of") for line in out)
    assert gone.is_file() and verify_dataset(dataset) == []


# ------------------------------------------------------------------- 3. verify --deep and pull
def make_dataset(tmp: Path) -> Path:
    from tests.test_sharing import make_dataset as make

    return make(tmp)


def corrupt_radar_chunk(dataset: Path) -> Path:
    """Overwrite bytes inside the first shard's first compressed radar chunk, then fix the
    manifest's sha256 and size: only decompression can tell."""
    manifest = json.loads((dataset / MANIFEST).read_text())
    entry = manifest["shards"][0]
    path = dataset / entry["file"]
    with h5py.File(path, "r") as f:
        info = f["radar"].id.get_chunk_info(0)
    data = bytearray(path.read_bytes())
    mid = info.byte_offset + info.size // 2
    data[mid:mid + 16] = bytes(b ^ 0x5A for b in data[mid:mid + 16])
    path.write_bytes(bytes(data))
    entry["sha256"], entry["bytes"] = sha256_of(path), path.stat().st_size
    (dataset / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def test_verify_deep_catches_a_chunk_that_plain_verify_misses(tmp_path, capsys):
    dataset = make_dataset(tmp_path)
    assert verify_dataset(dataset, deep=True) == []
    shard = corrupt_radar_chunk(dataset)
    assert verify_dataset(dataset) == []
    problems = verify_dataset(dataset, deep=True)
    assert problems and all(str(shard) in p and "radar" in p and "decompress" in p for p in problems)
    assert verify_main([str(dataset)]) == 0
    capsys.readouterr()
    assert verify_main([str(dataset), "--deep"]) == 1
    assert "does not decompress" in capsys.readouterr().out


def test_pull_refuses_an_undecodable_dataset_and_leaves_nothing_behind(tmp_path):
    dataset = make_dataset(tmp_path)
    fp = open_dataset(dataset).fingerprint
    shared = tmp_path / "shared"
    shutil.copytree(dataset, shared / fp)            # as a push before --deep would have published it
    corrupt_radar_chunk(shared / fp)
    dest = tmp_path / "mine" / "ds"
    with pytest.raises(FormatError, match="does not decompress"):
        pull(str(shared), fingerprint=fp, dest=dest, progress=False)
    assert not (tmp_path / "mine").exists() or list((tmp_path / "mine").iterdir()) == []
    with pytest.raises(FormatError, match="does not decompress"):
        pull_if_available(str(shared), fp, dest, progress=False)
    assert not (tmp_path / "mine").exists() or list((tmp_path / "mine").iterdir()) == []
    corrupt_radar_chunk(dataset)
    with pytest.raises(FormatError, match="refusing to push"):
        push(dataset, str(tmp_path / "other"), progress=False)
