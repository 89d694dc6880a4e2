"""Issue 14, items 4, 6-9, 11, 12: impossible settings are load-time errors naming file, line
and key; a truncated velodyne .bin is caught by its layout; the output folders are checked
before the graph runs and a failed write leaves nothing; leftovers of killed writers and
refused pulls are cleaned up; a damaged shared dataset is reported and computed locally;
one missing input fails only its items and pose files are checked once, up front; the
simulator's radar odometry is planar; files a .timestamps does not list are reported."""

from __future__ import annotations

import errno
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.__main__ import main as pipeline_main
from pipeline.config import load_config
from pipeline.engine import preflight
from pipeline.engine.plan import build_plan
from pipeline.errors import ConfigError, FormatError, PipelineError
from pipeline.robotcar import Sequence, load_velodyne_bin, read_radar_odometry, save_velodyne_bin
from pipeline.shards import holding, open_dataset, remove_leftovers, verify_dataset
from pipeline.sharing import pull, push
from tests.test_trust import built, drive, link_copy, make_dataset, run, seq_dir, set_config  # noqa: F401
from tests.toy_stages.project import make_project

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ 4. impossible settings
def edited_config(tmp_path: Path, pattern: str, repl: str) -> tuple[Path, int]:
    """stages.yaml with one line edited; returns (path, the edited line's number)."""
    lines = (REPO / "stages.yaml").read_text().splitlines()
    n = next(i for i, line in enumerate(lines) if re.search(pattern, line))
    lines[n] = re.sub(pattern, repl, lines[n])
    path = tmp_path / "stages.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path, n + 1


@pytest.mark.parametrize("pattern,repl,key,what", [
    (r"window_before_s: [^ #]+", "window_before_s: -5", "stages.accumulate.window_before_s", "must be >= 0"),
    (r"window_after_s: [^ #]+", "window_after_s: -6", "stages.accumulate.window_after_s", "must be >= 0"),
    (r"oracle_edge_noise: [^ #]+", "oracle_edge_noise: .nan", "stages.segment.oracle_edge_noise", "nan"),
    (r"oracle_swap_prob: [^ #]+", "oracle_swap_prob: 7", "stages.segment.oracle_swap_prob", r"\[0, 1\]"),
    (r"cameras: \[.*\]", "cameras: [stereo/centre, mono_nope]", "stages.segment.cameras", "mono_nope"),
    (r"lidars: \[.*\]", "lidars: [velodyne_left, velodyne_middle]", "stages.segment.lidars", "velodyne_middle"),
    (r"lidar_stride: [^ #]+", "lidar_stride: 0", "stages.accumulate.lidar_stride", "must be >= 1"),
    (r"zbuffer_tolerance_m: [^ #]+", "zbuffer_tolerance_m: -1", "stages.fuse.zbuffer_tolerance_m", ">= 0"),
])
def test_impossible_settings_name_file_line_and_key_at_load_time(tmp_path, pattern, repl, key, what):
    path, line = edited_config(tmp_path, pattern, repl)
    with pytest.raises(ConfigError) as err:
        load_config(path, check_paths=False)
    msg = str(err.value)
    assert msg.startswith(f"{path}:{line}: {key}:"), msg
    assert re.search(what, msg), msg


def test_an_empty_window_is_an_error(tmp_path):
    path, _ = edited_config(tmp_path, r"window_before_s: [^ #]+", "window_before_s: 0")
    text = re.sub(r"window_after_s: [^ #]+", "window_after_s: 0", path.read_text())
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"stages\.accumulate\.window_before_s: the window is empty"):
        load_config(path, check_paths=False)


def test_a_plan_time_config_error_gets_file_and_line(tmp_path):
    """A stage's "stages.<stage>.<key>: ..." raised while planning is located too."""
    cfg = load_config(REPO / "stages.yaml", check_paths=False)
    err = cfg.located(ConfigError("stages.segment.device: 'cuda' but CUDA is not available"))
    assert str(err) == (f"{REPO / 'stages.yaml'}:{cfg.line_of('stages', 'segment', 'device')}: "
                        "stages.segment.device: 'cuda' but CUDA is not available")


def test_a_velodyne_bin_cut_to_a_multiple_of_16_bytes_is_refused(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(2000, 3)).astype(np.float32) * 20
    inten = rng.integers(0, 102, 2000).astype(np.float32)
    path = save_velodyne_bin(tmp_path / "1.bin", pts, inten)
    load_velodyne_bin(path)                                   # whole: reads
    data = path.read_bytes()
    path.write_bytes(data[: 16 * 1500])                       # 1500 of 2000 points' worth
    with pytest.raises(FormatError, match=r"1\.bin: velodyne \.bin: .*intensities are not whole.*truncated"):
        load_velodyne_bin(path)


# ------------------------------------------------------------------ 6. writing the dataset
def toy(tmp_path: Path, **paths) -> Path:
    cfg = make_project(tmp_path, n_items=4)
    if paths:
        set_config(cfg, lambda d: d["paths"].update(paths))
    return cfg


def test_an_unwritable_shards_folder_is_named_before_anything_runs(tmp_path, capsys):
    (tmp_path / "blocker").write_text("a file, not a folder")
    cfg = toy(tmp_path, shards=str(tmp_path / "blocker" / "shards"))
    with pytest.raises(PipelineError, match=r"stages\.yaml:\d+: paths\.shards: .* is not writable.*is a file"):
        run(cfg)
    assert not list((tmp_path / "work").glob("*/*/**/*.npz"))          # nothing computed
    rc = pipeline_main(["run", "--config", str(cfg), "--scheduler", "synchronous", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("error: ") and "Traceback" not in err


def test_a_work_path_that_is_a_file_is_named(tmp_path):
    (tmp_path / "work-file").write_text("x")
    cfg = toy(tmp_path, work=str(tmp_path / "work-file"))
    with pytest.raises(PipelineError, match=r"paths\.work: .*work-file is not writable.*is a file"):
        run(cfg)
    with pytest.raises(PipelineError, match="work-file: cannot use as a working directory.*is a file"):
        with preflight.work_lock(tmp_path / "work-file"):
            pass


def test_too_little_free_space_stops_before_the_graph(built, monkeypatch):
    dataset = built.parent / "shards" / "toy"
    shutil.rmtree(dataset)
    gone = next((built.parent / "work").glob("*/sample/**/*.npz"))
    gone.unlink()                                            # one item to recompute
    before = {p: p.stat().st_mtime_ns for p in (built.parent / "work").glob("*/*/**/*.npz")}
    real = shutil.disk_usage
    monkeypatch.setattr(preflight.shutil, "disk_usage",
                        lambda p: real(p)._replace(free=1000))
    with pytest.raises(PipelineError, match=r"shards: not enough free space for the dataset: 0\.0 MB free"):
        run(built)
    assert not gone.exists()                                  # the graph did not run
    assert {p: p.stat().st_mtime_ns for p in before} == before
    assert not dataset.exists()


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES])
def test_a_failed_shard_write_is_one_named_error_and_leaves_nothing(built, monkeypatch, capsys, code):
    import pipeline.shards.writer as shards

    dataset = built.parent / "shards" / "toy"
    shutil.rmtree(dataset)

    def fail(path, *a, **k):
        Path(path).write_bytes(b"half a shard")
        raise OSError(code, os.strerror(code), str(path))

    monkeypatch.setattr(shards, "_write_shard", fail)
    want = "no space left on the device" if code == errno.ENOSPC else os.strerror(code)
    with pytest.raises(PipelineError, match=f"toy: cannot write the dataset: {want}.*nothing was installed"):
        run(built)
    assert not dataset.exists()
    assert [p.name for p in dataset.parent.iterdir()] == []          # no .toy.tmp-* either
    rc = pipeline_main(["run", "--config", str(built), "--scheduler", "synchronous", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("error: ") and "Traceback" not in err and want in err


# ------------------------------------------------------------------ 7. leftovers
def test_a_killed_writers_tmp_folder_is_removed_at_the_next_run_but_not_a_live_one(built):
    shards = built.parent / "shards"
    stale = shards / ".toy.tmp-deadbeef"
    (stale / "sub").mkdir(parents=True)
    (stale / "train-00000-of-00001.h5").write_bytes(b"half")
    live = shards / ".toy.tmp-c0ffee00"
    live.mkdir()
    with holding(live):                                       # a writer still at work
        rc, out = run(built)
        assert rc == 0 and out[-1].endswith("nothing to do")
        assert any("removed 1 temporary dataset folder" in line for line in out), out
        assert not stale.exists() and live.is_dir()
    assert remove_leftovers(shards / "toy") == [live]         # once released it is stale too


def test_a_refused_pull_leaves_nothing_and_stale_pull_folders_go(tmp_path):
    dataset = make_dataset(tmp_path)
    fp = open_dataset(dataset).fingerprint
    shared = tmp_path / "shared"
    shutil.copytree(dataset, shared / fp)
    shard = next((shared / fp).glob("*.h5"))
    data = bytearray(shard.read_bytes())
    data[-100] ^= 0xFF                                       # the manifest's sha256 no longer holds
    shard.write_bytes(bytes(data))
    mine = tmp_path / "mine"
    old_pull = mine / ".ds.pull-0123abcd"                    # a killed pull of another dataset
    old_pull.mkdir(parents=True)
    (old_pull / "x.h5").write_bytes(b"x")
    with pytest.raises(FormatError, match="sha256"):
        pull(str(shared), fingerprint=fp, dest=mine / "ds", progress=False)
    assert list(mine.iterdir()) == []


def test_writing_a_dataset_removes_the_obsolete_pull_folder_of_its_fingerprint(tmp_path):
    from tests.test_sharing import make_dataset as make

    half = tmp_path / "local" / ".ds.pull-fpA1b2c3"          # a killed pull of this dataset
    other = tmp_path / "local" / ".ds.pull-fpOther1"         # another dataset's: may still resume
    for d in (half, other):
        d.mkdir(parents=True)
    out = make(tmp_path, fingerprint="fpA1b2c3")
    assert sorted(p.name for p in out.parent.iterdir()) == [".ds.pull-fpOther1", "ds"]


# ------------------------------------------------------------------ 8. a damaged shared copy
def test_a_damaged_shared_dataset_is_reported_and_computed_locally(built):
    dataset = built.parent / "shards" / "toy"
    fp = open_dataset(dataset).fingerprint
    shared = built.parent / "shared"
    push(dataset, str(shared), progress=False)
    shard = next((shared / fp).glob("*.h5"))
    data = bytearray(shard.read_bytes())
    data[-100] ^= 0xFF
    shard.write_bytes(bytes(data))
    remote_before = {p.name: p.read_bytes() for p in (shared / fp).iterdir()}
    shutil.rmtree(dataset)
    set_config(built, lambda d: d.update(remote={"url": str(shared), "reuse": True}))
    rc, out = run(built)
    assert rc == 0, out
    warn = [line for line in out if line.startswith("warning: the shared dataset")]
    assert warn and fp in warn[0] and "damaged" in warn[0] and shard.name in warn[0]
    assert verify_dataset(dataset) == [] and open_dataset(dataset).fingerprint == fp
    assert {p.name: p.read_bytes() for p in (shared / fp).iterdir()} == remote_before   # never overwritten
    assert [p.name for p in dataset.parent.iterdir()] == ["toy"]                         # no .pull- left


# ------------------------------------------------------------------ 9. one bad input
def test_a_missing_camera_image_fails_only_its_items(drive, tmp_path):
    import torch

    model = torch.jit.script(torch.nn.Conv2d(3, 19, 1))
    ckpt = tmp_path / "tiny.ts"
    model.save(str(ckpt))
    set_config(drive, lambda d: d["stages"]["segment"].update(
        backend="torchscript", checkpoint=str(ckpt), cameras=["mono_left"], lidars=["velodyne_left"]))
    plan = build_plan(load_config(drive))                       # planning does not stop
    items = plan.items["segment"]
    victim = Path(items[len(items) // 2].item.inputs[0])
    victim.unlink()
    build_plan(load_config(drive))                             # still plans
    rc, out = run(drive, stages=["segment"])
    assert rc == 1
    assert any(line.startswith("FAILED: segment: 1 failed") for line in out), out
    assert any(str(victim) in line for line in out), out
    done = [p for p in (tmp_path / "work").glob("*/segment/**/*.png")]
    assert len(done) == len(items) - 1


def _edit_ins(seq: Path, fn) -> tuple[Path, int]:
    ins = seq / "gps" / "ins.csv"
    lines = ins.read_text().splitlines()
    n = len(lines) // 2
    lines[n] = fn(lines[n])
    ins.unlink()                                             # a link into the shared fixture
    ins.write_text("\n".join(lines) + "\n")
    return ins, n + 1


@pytest.mark.parametrize("how,what", [
    ("nan", r"line {n}, column 'easting': nan is not a finite number"),
    ("short", r"line {n}: 14 fields, the header has 15"),
])
def test_a_bad_pose_row_is_named_at_planning_before_anything_runs(drive, how, what):
    def edit(line: str) -> str:
        parts = line.split(",")
        if how == "nan":
            parts[6] = "nan"
        else:
            parts = parts[:-1]
        return ",".join(parts)

    ins, n = _edit_ins(seq_dir(drive), edit)
    with pytest.raises(FormatError, match=f"{re.escape(str(ins))}: " + what.format(n=n)):
        build_plan(load_config(drive))



def test_a_pose_file_found_sound_before_is_read_again_once_changed(drive, monkeypatch):
    """The plan cache remembers pose files it read whole (by content): one unchanged is not
    read again, one edited since is, and its bad row named."""
    from pipeline.engine.plan import Planner, check_pose_files
    from pipeline.robotcar import Sequence

    build_plan(load_config(drive))
    reads: list[str] = []
    real = Sequence.pose_chain
    monkeypatch.setattr(Sequence, "pose_chain", lambda self, *a, **kw: reads.append(self.root) or real(self, *a, **kw))
    cfg = load_config(drive)
    check_pose_files(cfg, Planner(cfg))
    assert reads == []
    check_pose_files(cfg)                        # without the run's planner: read
    assert len(reads) == 1
    ins, n = _edit_ins(seq_dir(drive), lambda line: ",".join(line.split(",")[:-1]))
    with pytest.raises(FormatError, match=f"{re.escape(str(ins))}: line {n}: 14 fields, the header has 15"):
        build_plan(load_config(drive))

# ------------------------------------------------------------------ 11. planar radar odometry
def test_the_simulated_radar_odometry_is_planar_and_still_chains(small_drive):
    ro = read_radar_odometry(small_drive / "gt" / "radar_odometry.csv")
    for c in ("z", "roll", "pitch"):
        assert np.all(ro[c] == 0.0), c
    assert np.abs(ro["x"]).max() > 1.0                        # it moves
    from pipeline.geometry import se3_inverse
    seq = Sequence(small_drive)
    ts = seq.timestamps("radar")
    ins, rad = seq.pose_chain("ins").at(ts), seq.pose_chain("radar_odometry").at(ts)
    aligned = ins[0] @ se3_inverse(rad[0]) @ rad
    assert np.linalg.norm(aligned[:, :3, 3] - ins[:, :3, 3], axis=1).max() < 0.01


# ------------------------------------------------------------------ 12. unlisted sensor files
def test_files_not_in_the_timestamps_are_reported_once_per_sensor(small_drive, tmp_path, capsys):
    seq = tmp_path / small_drive.name
    link_copy(small_drive, seq)
    listed = Sequence(small_drive).timestamps("velodyne_left")
    src = seq / "velodyne_left" / f"{listed[0]}.bin"
    for k in (1, 2, 3):
        shutil.copy(src, seq / "velodyne_left" / f"{int(listed[-1]) + 1000 * k}.bin")
    s = Sequence(seq)
    capsys.readouterr()
    assert np.array_equal(s.timestamps("velodyne_left"), listed)
    s.timestamps("velodyne_left", existing=True)
    Sequence(seq).timestamps("velodyne_left")
    s.timestamps("velodyne_right")
    err = capsys.readouterr().err
    assert err.count("warning:") == 1, err
    assert "velodyne_left: 3 file(s) not listed in velodyne_left.timestamps are ignored" in err
