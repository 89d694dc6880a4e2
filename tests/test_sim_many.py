"""Several simulated drives as one dataset (``dataset.simulate``, ``stages.town.yaml``): the
drives are simulated on the engine's Dask cluster before the stages, byte-identical whatever the
worker count; a failed or killed drive leaves only ``<drive>.partial`` and the next run completes
it; the ``simulate`` section and the ``base`` merge are validated with errors naming the file,
line and key."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from pipeline.config import load_config
from pipeline.engine.runner import run_pipeline
from pipeline.engine.simulate import simulate_drives
from pipeline.engine.scheduler import SyncExecutor, open_executor
from pipeline.errors import ConfigError
from tests.toy_stages import fake_shards
from tests.toy_stages.project import TOY_STAGES

REPO = Path(__file__).resolve().parents[1]
SECONDS = 1.2


def line_of(text: str, needle: str) -> int:
    for i, line in enumerate(text.splitlines(), 1):
        if needle in line:
            return i
    raise AssertionError(needle)


def tree_digest(root: Path) -> dict[str, str]:
    """Relative path -> blake2b of every file under ``root`` (lock files left out)."""
    return {str(p.relative_to(root)): hashlib.blake2b(p.read_bytes(), digest_size=16).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


def write_config(root: Path, *, seeds="[1, 2]", stages: dict | None = None, extra: str = "") -> Path:
    """A config whose dataset is two tiny simulated drives under ``root/raw/town``."""
    stages = stages if stages is not None else {k: dict(v) for k, v in TOY_STAGES.items()}
    text = (
        "dataset:\n"
        "  name: town\n"
        "  simulate:\n"
        "    root: raw/town\n"
        f"    seeds: {seeds}\n"
        f"    seconds: {SECONDS}\n"
        "    preset: tiny\n"
        f"{extra}"
        "paths: {work: work, shards: shards, runs: runs}\n"
        + yaml.safe_dump({"stages": stages}, sort_keys=False)
    )
    path = root / "stages.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- config
def test_simulate_section_appends_drives_in_seed_order(tmp_path):
    (tmp_path / "raw" / "other").mkdir(parents=True)
    cfg = load_config(write_config(tmp_path, seeds="[7, 2, 11]", extra="  sequences: [raw/other]\n"))
    town = (tmp_path / "raw" / "town").resolve()
    assert cfg.sequences == [(tmp_path / "raw/other").resolve(), town / "seed-002", town / "seed-007",
                             town / "seed-011"]
    assert cfg.simulated == [(2, town / "seed-002"), (7, town / "seed-007"), (11, town / "seed-011")]
    assert [d for _, d in cfg.drives_to_simulate()] == cfg.sequences[1:]   # missing: not an error
    assert cfg.raw["dataset"]["sequences"] == [str(s) for s in cfg.sequences]
    assert cfg.raw["dataset"]["simulate"] == {"root": str(town), "seeds": [2, 7, 11], "seconds": SECONDS,
                                              "preset": "tiny"}
    rng = load_config(write_config(tmp_path / "r", seeds="{first: 1, count: 3}"))
    assert [s for s, _ in rng.simulated] == [1, 2, 3]
    # the resolved config written out and read back (evaluate-labels' ablations) lists each drive once
    again = tmp_path / "again.yaml"
    again.write_text(yaml.safe_dump(cfg.raw, sort_keys=False))
    assert load_config(again).sequences == cfg.sequences


@pytest.mark.parametrize("seeds, extra, needle, message", [
    ("[1, 2, 1]", "", "seeds:", "dataset.simulate.seeds[2]: seed 1 is listed twice"),
    ("[1, -3]", "", "seeds:", "dataset.simulate.seeds[1]: seeds must be non-negative, got -3"),
    ("[1, true]", "", "seeds:", "dataset.simulate.seeds[1]: expected a non-negative integer, got True"),
    ("[]", "", "seeds:", "dataset.simulate.seeds: expected at least one seed"),
    ("{first: 1, cont: 4}", "", "seeds:", "dataset.simulate.seeds.cont: unknown key (did you mean 'count'?)"),
    ("{first: 1, count: 0}", "", "seeds:", "dataset.simulate.seeds.count: must be at least 1, got 0"),
    ("7", "", "seeds:", "dataset.simulate.seeds: expected a list of seeds or {first: N, count: K}, got 7"),
])
def test_bad_seeds_name_file_line_and_key(tmp_path, seeds, extra, needle, message):
    p = write_config(tmp_path, seeds=seeds, extra=extra)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(e.value) == f"{p}:{line_of(p.read_text(), needle)}: {message}"


def test_bad_seconds_preset_and_keys_name_file_line_and_key(tmp_path):
    p = write_config(tmp_path)
    text = p.read_text()
    for old, new, needle, message in [
        (f"seconds: {SECONDS}", "seconds: 0", "seconds:", "dataset.simulate.seconds: must be > 0, got 0"),
        (f"seconds: {SECONDS}", "seconds: 0.1", "seconds:", "dataset.simulate.seconds: a 0.1 s drive holds "
                                                            "fewer than 2 radar scans; ask for at least 0.6 s"),
        ("preset: tiny", "preset: tinny", "preset:",
         "dataset.simulate.preset: expected one of default | small | tiny, got 'tinny' (did you mean 'tiny'?)"),
        ("preset: tiny", "presets: tiny", "presets:", "dataset.simulate.presets: unknown key (did you mean 'preset'?)"),
        ("root: raw/town", "root: 3", "root:", "dataset.simulate.root: expected a path (string), got 3"),
    ]:
        p.write_text(text.replace(old, new))
        with pytest.raises(ConfigError) as e:
            load_config(p)
        assert str(e.value) == f"{p}:{line_of(p.read_text(), needle)}: {message}"


def test_a_drive_named_like_a_listed_sequence_is_an_error(tmp_path):
    (tmp_path / "raw" / "seed-001").mkdir(parents=True)
    p = write_config(tmp_path, extra="  sequences: [raw/seed-001]\n")
    with pytest.raises(ConfigError, match=r"stages.yaml:\d+: dataset.sequences\[0\]: two sequences share "
                                          r"the name 'seed-001'"):
        load_config(p)


# --------------------------------------------------------------------------- base
def test_base_is_deep_merged_and_errors_name_the_file_that_set_the_key(tmp_path):
    base = tmp_path / "conf" / "base.yaml"
    base.parent.mkdir()
    (tmp_path / "conf" / "raw" / "a").mkdir(parents=True)
    base.write_text(yaml.safe_dump({
        "dataset": {"name": "base", "sequences": ["raw/a"], "poses": "vo"},
        "paths": {"work": "work", "shards": "shards"},
        "seed": 5,
        "stages": {k: dict(v) for k, v in TOY_STAGES.items()} | {"source": {**TOY_STAGES["source"], "burn_iters": 7}},
    }, sort_keys=False))
    top = tmp_path / "top.yaml"
    top.write_text("base: conf/base.yaml\n"
                   "dataset:\n"
                   "  name: top\n"
                   "  sequences: []\n"
                   "  simulate: {root: raw/town, seeds: [3], seconds: 1.2, preset: tiny}\n"
                   "paths:\n"
                   "  shards: my-shards\n")
    cfg = load_config(top)
    assert cfg.dataset.name == "top" and cfg.dataset.poses == "vo" and cfg.seed == 5
    assert cfg.sequences == [(tmp_path / "raw/town/seed-003").resolve()]   # the top file's list replaces
    assert cfg.stage_params("source").burn_iters == 7
    assert cfg.paths.work == (tmp_path / "conf/work").resolve()            # relative to the file that set it
    assert cfg.paths.shards == (tmp_path / "my-shards").resolve()
    assert "base" not in cfg.raw

    # an error in the top file names the top file and its line...
    top.write_text(top.read_text().replace("preset: tiny", "preset: huge"))
    with pytest.raises(ConfigError) as e:
        load_config(top)
    assert str(e.value).startswith(f"{top}:5: dataset.simulate.preset: expected one of")
    # ...one in a key the base set names the base file and its line
    top.write_text(top.read_text().replace("preset: huge", "preset: tiny"))
    base.write_text(base.read_text().replace("burn_iters: 7", "burn_iters: many"))
    with pytest.raises(ConfigError) as e:
        load_config(top)
    shown = os.path.normpath(os.path.join(os.path.dirname(str(top)), "conf/base.yaml"))
    assert str(e.value) == (f"{shown}:{line_of(base.read_text(), 'burn_iters')}: stages.source.burn_iters: "
                            "expected an integer, got 'many'")
    # unknown sections, a missing base and a cycle
    top.write_text("base: conf/nope.yaml\n")
    with pytest.raises(ConfigError, match=r"top.yaml:1: base: base config not found: .*nope.yaml"):
        load_config(top)
    top.write_text("base: top.yaml\n")
    with pytest.raises(ConfigError, match=r"top.yaml:1: base: top.yaml extends itself"):
        load_config(top)
    top.write_text("base: conf/base.yaml\ndatset: {}\n")
    with pytest.raises(ConfigError, match=r"top.yaml:2: datset: unknown section \(did you mean 'dataset'\?\)"):
        load_config(top)


def test_town_config_reuses_every_stage_parameter_of_stages_yaml():
    town = load_config(REPO / "stages.town.yaml", check_paths=False)
    default = load_config(REPO / "stages.yaml", check_paths=False)
    for key in ("stages", "paths", "seed", "shards", "remote"):
        assert town.raw[key] == default.raw[key], key
    own = ("run_name", "max_steps")                  # the town's run and its fixed step budget
    assert {k: v for k, v in town.raw["train"].items() if k not in own} == \
        {k: v for k, v in default.raw["train"].items() if k not in own}
    assert town.raw["train"]["run_name"] == "town" and town.dataset.name == "sim-town"
    assert town.raw["train"]["max_steps"] >= 1 and default.raw["train"].get("max_steps") is None
    sim = town.dataset.simulate
    assert sim.seeds == tuple(range(1, 17)) and sim.seconds == 50.0 and sim.preset == "default"
    assert town.sequences == [REPO / "data/raw/town" / f"seed-{s:03d}" for s in range(1, 17)]
    # the work dir is keyed by sequence name: no town drive shares a name with the default's
    assert not {s.name for s in town.sequences} & {s.name for s in default.sequences}


def test_status_and_dag_say_to_simulate(tmp_path):
    p = write_config(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    st = subprocess.run([sys.executable, "-m", "pipeline", "status", "--config", str(p)], cwd=REPO,
                        capture_output=True, text=True, env=env)
    assert st.returncode == 0, st.stderr
    assert "simulate: 2 of 2 drives to simulate (seed-001, seed-002; preset tiny, 1.2 s)" in st.stdout
    dag = subprocess.run([sys.executable, "-m", "pipeline", "dag", "--config", str(p)], cwd=REPO,
                         capture_output=True, text=True, env=env)
    assert dag.returncode == 0 and "flowchart LR" in dag.stdout and "2 of 2 drives to simulate" in dag.stderr
    lines: list[str] = []
    assert run_pipeline(load_config(p), dry_run=True, out=lines.append) == 0
    assert lines[0].startswith("simulate: 2 of 2 drives would be simulated first")


# --------------------------------------------------------------------------- simulation
def test_drives_are_byte_identical_with_one_and_two_workers(tmp_path):
    trees = {}
    for name, kw in {"sync": dict(scheduler="synchronous"), "w2": dict(scheduler="local", workers=2)}.items():
        cfg = load_config(write_config(tmp_path / name))
        lines: list[str] = []
        with open_executor(out=lines.append, **kw) as ex:
            if name == "w2":
                assert ex.n_workers == 2
            assert simulate_drives(cfg, ex, progress=False, out=lines.append) == 0, lines
        assert not cfg.drives_to_simulate()
        trees[name] = tree_digest(tmp_path / name / "raw" / "town")
    assert trees["sync"] == trees["w2"]
    names = {k.split("/")[0] for k in trees["sync"]}
    assert names == {"seed-001", "seed-002", "extrinsics", "models"}   # no .partial left, one calibration
    # different seeds: different towns
    a, b = (json.loads((tmp_path / "sync/raw/town" / d / "sim/world.json").read_text()) for d in ("seed-001", "seed-002"))
    assert a != b


def test_a_failed_drive_leaves_only_partial_and_the_next_run_completes_it(tmp_path, monkeypatch):
    ref = tmp_path / "ref"
    cfg = load_config(write_config(ref, seeds="[2]"))
    assert simulate_drives(cfg, SyncExecutor(), progress=False, out=lambda s: None) == 0

    root = tmp_path / "run"
    p = write_config(root)
    import pipeline.sim.drive as drive

    real = drive.poses.write_trajectory

    def fail_for_seed_2(path, *a, **kw):   # after every frame of the drive is written
        if "seed-002" in str(path):
            raise OSError("disk full (test)")
        return real(path, *a, **kw)

    monkeypatch.setattr(drive.poses, "write_trajectory", fail_for_seed_2)
    lines: list[str] = []
    rc = run_pipeline(load_config(p), scheduler="synchronous", progress=False, shards=fake_shards,
                      out=lines.append)
    assert rc == 1
    town = root / "raw" / "town"
    assert (town / "seed-001" / "radar.timestamps").is_file()
    assert not (town / "seed-002").exists() and (town / "seed-002.partial" / "radar").is_dir()
    assert "FAILED: simulate: 1 of 2 drives" in lines
    failure = next(ln for ln in lines if "seed-002 (seed 2)" in ln)
    assert "OSError: disk full (test)" in failure and "fail_for_seed_2" in failure
    assert not (root / "work").joinpath("source.manifest.jsonl").exists()   # the stages did not start

    monkeypatch.undo()
    lines.clear()
    assert simulate_drives(load_config(p), SyncExecutor(), progress=False, out=lines.append) == 0
    assert lines[0].startswith("simulate: 1 of 2 drives to simulate (seed-002;")
    got = {k: v for k, v in tree_digest(town).items() if not k.startswith("seed-001/")}
    assert got == tree_digest(ref / "raw" / "town")


def test_a_killed_simulation_leaves_no_half_drive(tmp_path):
    p = write_config(tmp_path, seeds="[4]")
    town = tmp_path / "raw" / "town"
    cmd = [sys.executable, "-m", "pipeline", "simulate", "--config", str(p), "--scheduler", "synchronous", "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    deadline = time.monotonic() + 60
    radar = town / "seed-004.partial" / "radar"
    while proc.poll() is None and time.monotonic() < deadline and not (radar.is_dir() and any(radar.iterdir())):
        time.sleep(0.05)
    assert proc.poll() is None, "the drive finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (town / "seed-004").exists() and (town / "seed-004.partial").is_dir()
    assert load_config(p).drives_to_simulate() == [(4, (town / "seed-004").resolve())]
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "wrote 1 drives" in done.stdout
    assert (town / "seed-004" / "radar.timestamps").is_file() and not (town / "seed-004.partial").exists()
    again = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    assert again.returncode == 0 and "all 1 drives" in again.stdout


@pytest.mark.slow
def test_run_simulates_on_its_cluster_then_labels_all_drives_as_one_dataset(tmp_path):
    """The real stages over two tiny drives on a 2-worker LocalCluster: the drives are simulated
    first, then labelled, and the dataset holds samples of both."""
    stages = yaml.safe_load((REPO / "stages.yaml").read_text())["stages"]
    p = write_config(tmp_path, stages=stages)
    text = p.read_text() + "shards: {samples_per_shard: 4}\n"
    p.write_text(text)
    lines: list[str] = []
    rc = run_pipeline(load_config(p), scheduler="local", workers=2, progress=False, out=lines.append)
    assert rc == 0, "\n".join(lines)
    assert any(ln.startswith("simulate: 2 of 2 drives to simulate") for ln in lines)
    from pipeline.shards import open_dataset, read_index
    ds = open_dataset(tmp_path / "shards" / "town")
    assert sum(ds.splits.values()) > 0
    seqs = set(read_index(tmp_path / "shards" / "town").column("sequence").to_pylist())
    assert seqs <= {"seed-001", "seed-002"} and seqs
