"""pipeline.config: every error names the file, the line and the key; values are typed and
resolved."""

from __future__ import annotations

import random
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.config import load_config
from pipeline.errors import ConfigError
from tests.toy_stages.project import make_project

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "stages.yaml"


def line_of(text: str, pattern: str) -> int:
    """1-based line of the first line matching ``pattern`` (an independent way to find it)."""
    for i, line in enumerate(text.splitlines(), 1):
        if re.search(pattern, line):
            return i
    raise AssertionError(pattern)


def write_default(tmp_path: Path, edit=lambda t: t) -> Path:
    """The repository's stages.yaml, edited, in tmp_path (with its sequence dir created)."""
    (tmp_path / "data" / "raw" / "sim-default").mkdir(parents=True)
    p = tmp_path / "stages.yaml"
    p.write_text(edit(DEFAULT.read_text()))
    return p


def test_default_config_loads_with_typed_params(tmp_path):
    cfg = load_config(write_default(tmp_path))
    assert cfg.stage_names == ["segment", "fuse", "accumulate", "stack"]
    acc = cfg.stage_params("accumulate")
    assert acc.window_before_s == 8.0 and isinstance(acc.window_before_s, float)
    assert tuple(acc.height_band_m) == (-2.0, 2.0) and acc.beam_elevation_deg == 4.6
    assert cfg.stage_module("fuse").__name__ == "pipeline.stages.fuse"
    # relative paths resolve against the config's directory, not the cwd
    assert cfg.work_dir == (tmp_path / "data" / "work").resolve()
    assert cfg.raw["dataset"]["sequences"] == [str((tmp_path / "data/raw/sim-default").resolve())]
    assert cfg.raw["stages"]["stack"]["width_px"] == 320
    assert cfg.raw["shards"] == {"samples_per_shard": 16, "compression": "gzip", "compression_level": 1}


def test_wrong_type_names_file_line_and_key(tmp_path):
    p = write_default(tmp_path, lambda t: t.replace("window_before_s: 8.0", "window_before_s: abc"))
    line = line_of(p.read_text(), r"window_before_s: abc")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(e.value) == f"{p}:{line}: stages.accumulate.window_before_s: expected a number, got 'abc'"


def test_unknown_key_says_did_you_mean(tmp_path):
    p = write_default(tmp_path, lambda t: t.replace("zbuffer_tolerance_m:", "zbufer_tolerance_m:"))
    line = line_of(p.read_text(), r"zbufer_tolerance_m")
    with pytest.raises(ConfigError, match=rf":{line}: stages\.fuse\.zbufer_tolerance_m: unknown key "
                                          r"\(did you mean 'zbuffer_tolerance_m'\?\)"):
        load_config(p)


def test_unknown_section_and_literal_choice(tmp_path):
    p = write_default(tmp_path, lambda t: t.replace("\nshards:", "\nshard:"))
    with pytest.raises(ConfigError, match=r"shard: unknown section \(did you mean 'shards'\?\)"):
        load_config(p)
    p = write_default(tmp_path / "b", lambda t: t.replace("compression: gzip", "compression: gzp"))
    line = line_of(p.read_text(), r"compression: gzp")
    with pytest.raises(ConfigError, match=rf":{line}: shards.compression: expected one of gzip \| lzf, "
                                          r"got 'gzp' \(did you mean 'gzip'\?\)"):
        load_config(p)


def test_missing_sequence_says_how_to_fix(tmp_path):
    p = tmp_path / "stages.yaml"
    p.write_text(DEFAULT.read_text())
    line = line_of(p.read_text(), r"- data/raw/sim-default")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:{line}: dataset.sequences[0]: sequence not found: ")
    assert "make simulate" in msg and str(tmp_path / "data/raw/sim-default") in msg
    assert load_config(p, check_paths=False).stage_names[0] == "segment"


@pytest.mark.parametrize("edit, key, fragment", [
    ((re.escape("samples_per_shard: 16"), "samples_per_shard: 0"), "shards.samples_per_shard", "at least 1"),
    ((r"compression_level: \d+", "compression_level: 12"), "shards.compression_level", "0..9"),
    ((r"epochs: \d+", "epochs: 0"), "train.epochs", "must be >= 1"),
    ((r"epochs: \d+", "epochs: eight"), "train.epochs", "expected an integer, got 'eight'"),
    ((re.escape("half: false"), "half: 1"), "stages.segment.half", "expected true or false, got 1"),
    ((r"lidar_stride: \d+", "lidar_stride: 2.5"), "stages.accumulate.lidar_stride", "expected an integer"),
    ((re.escape("height_band_m: [-2.0, 2.0]"), "height_band_m: [-1.0]"), "stages.accumulate.height_band_m", "got 1 values"),
])
def test_impossible_or_mistyped_values(tmp_path, edit, key, fragment):
    pattern, new = edit   # a regex, so the test does not depend on the default's value
    p = write_default(tmp_path, lambda t: re.sub(pattern, new, t, count=1))
    line = line_of(p.read_text(), re.escape(new))
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(e.value).startswith(f"{p}:{line}: {key}: ")
    assert fragment in str(e.value)


def test_int_is_accepted_for_float_and_nulls_for_optional(tmp_path):
    p = write_default(tmp_path, lambda t: t.replace("window_before_s: 8.0", "window_before_s: 8"))
    v = load_config(p).stage_params("accumulate").window_before_s
    assert v == 8.0 and type(v) is float


def test_path_params_resolve_against_the_config_dir(tmp_path):
    p = write_default(tmp_path, lambda t: t.replace("checkpoint: null", "checkpoint: nets/seg.pt"))
    cfg = load_config(p)
    assert cfg.stage_params("segment").checkpoint == (tmp_path / "nets/seg.pt").resolve()
    assert cfg.raw["stages"]["segment"]["checkpoint"] == str((tmp_path / "nets/seg.pt").resolve())
    assert cfg.stage_params("segment").precomputed_dir is None


def test_stage_validate_error_points_at_the_field(tmp_path):
    p = make_project(tmp_path, stages={"sample": {"split_fractions": {"train": 0.5, "val": 0.2, "test": 0.2}}})
    line = line_of(p.read_text(), r"split_fractions")
    with pytest.raises(ConfigError, match=rf"{re.escape(str(p))}:{line}: stages.sample.split_fractions: "
                                          r"must sum to 1, got 0.9"):
        load_config(p)


def test_stage_module_errors(tmp_path):
    p = make_project(tmp_path, stages={"window": {"module": "tests.toy_stages.nope"}})
    with pytest.raises(ConfigError, match=r"stages.window: stage module 'tests.toy_stages.nope' not found"):
        load_config(p)
    p = make_project(tmp_path / "b", stages={"window": {"module": "tests.toy_stages.project"}})
    with pytest.raises(ConfigError, match=r"stages.window: tests.toy_stages.project is not a stage module"):
        load_config(p)
    # a stage whose UPSTREAM stage comes after it
    doc = yaml.safe_load(p.read_text())
    doc["stages"] = {"window": {"module": "tests.toy_stages.window"}, "source": {"module": "tests.toy_stages.source"}}
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(ConfigError, match=r"stages.window: upstream stage 'source' .* must come before it"):
        load_config(p)


def test_yaml_syntax_error_names_line(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("dataset:\n  name: x\n  sequences: [a\nseed: 1\n")
    with pytest.raises(ConfigError, match=rf"{re.escape(str(p))}:\d+: invalid YAML"):
        load_config(p)


def test_duplicate_key_is_an_error(tmp_path):
    p = make_project(tmp_path)
    p.write_text(p.read_text() + "seed: 4\n")
    with pytest.raises(ConfigError, match=r"seed: duplicate key"):
        load_config(p)


def _leaves(doc, path=()):
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _leaves(v, path + (k,))
    elif not isinstance(doc, list):
        yield path, doc


@pytest.mark.parametrize("trial", range(12))
def test_random_mistyped_leaf_is_reported_at_its_line(tmp_path, trial):
    """Property: put a wrongly-typed value at a random scalar of the default config; the error
    names exactly that key and the line where the value sits."""
    rng = random.Random(trial)
    doc = yaml.safe_load(DEFAULT.read_text())
    leaves = [(p, v) for p, v in _leaves(doc)
              if p[0] != "remote" and not (p[:3] == ("stages", "accumulate", "class_map")) and v is not None
              and not isinstance(v, str)]
    path, value = rng.choice(leaves)
    wrong = {"bool": "maybe", "int": "many", "float": "lots"}[type(value).__name__]
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = wrong
    (tmp_path / "data" / "raw" / "sim-default").mkdir(parents=True)
    p = tmp_path / "stages.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False, width=1000))
    line = line_of(p.read_text(), rf"^\s*{re.escape(path[-1])}: {wrong}$")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(e.value).startswith(f"{p}:{line}: {'.'.join(path)}: expected "), str(e.value)
    assert repr(wrong) in str(e.value)


def test_importing_config_pulls_in_neither_torch_nor_dask():
    code = ("import sys; import pipeline.config as c; c.load_config('stages.yaml', check_paths=False); "
            "bad = [m for m in ('torch', 'dask', 'distributed') if m in sys.modules]; print(bad); "
            "sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("pattern, new, key, fragment", [
    (r"split_fractions: \{[^}]*\}", "split_fractions: {train: 0.7, val: 0.2, test: 0.2}",
     "stages.stack.split_fractions", "sum to 1"),
    (r"split_fractions: \{[^}]*\}", "split_fractions: {train: 0.9, valid: 0.1}",
     "stages.stack.split_fractions", "unknown split 'valid'"),
    (r"split_region_m: [0-9.]+", "split_region_m: 0", "stages.stack.split_region_m", "must be > 0"),
])
def test_stage_validate_rejects_impossible_values_at_their_line(tmp_path, pattern, new, key, fragment):
    p = write_default(tmp_path, lambda t: re.sub(pattern, new, t, count=1))
    line = line_of(p.read_text(), re.escape(new))
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(e.value).startswith(f"{p}:{line}: {key}: ") and fragment in str(e.value)


def test_a_broken_model_config_is_an_error_not_a_plain_mapping(tmp_path, monkeypatch):
    """train: is checked against model.config.TrainConfig; a model module that does not import
    is an error naming it, never a train section silently left unchecked."""
    p = write_default(tmp_path)
    monkeypatch.setitem(sys.modules, "model.config", None)      # importing it raises ImportError
    with pytest.raises(ConfigError, match=r"train: cannot import model.config"):
        load_config(p)


def test_train_section_is_a_checked_train_config(tmp_path):
    from model.config import TrainConfig
    train = load_config(write_default(tmp_path)).train
    assert isinstance(train, TrainConfig) and train.epochs == 100 and train.crop_px == 160 and train.unlabelled_weight == 0.05
