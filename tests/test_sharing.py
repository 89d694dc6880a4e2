"""Push / pull / reuse of datasets through a shared location: local dirs, file:// and memory://."""

from __future__ import annotations

import contextlib
import json
import uuid
from pathlib import Path
from typing import Iterator

import fsspec
import h5py
import numpy as np
import pytest

from pipeline import sharing
from pipeline.__main__ import main as cli_main
from pipeline.errors import FormatError, PipelineError
from pipeline.shards import MANIFEST, SCHEMA_VERSION, open_dataset, sha256_of, verify_dataset, write_dataset
from pipeline.sharing import find_remote, list_remote, pull, pull_if_available, push
from pipeline.sharing_cli import config_summary

REPO = Path(__file__).resolve().parents[1]


def make_dataset(tmp: Path, *, n: int = 11, seed: int = 0, fingerprint: str = "fpA1b2c3", name: str = "ds",
                 stack: dict | None = None) -> Path:
    """A small dataset of random samples (stack-stage .npz format, 16 x 16 px at 0.5 m) written
    with write_dataset; ``stack`` is the config's stack section it records (default: that grid)."""
    rng = np.random.default_rng(seed)
    folder = tmp / f"samples-{seed}"
    folder.mkdir(parents=True)
    paths = []
    for i in range(n):
        label = rng.integers(0, 7, (16, 16), dtype=np.uint8)
        label[rng.random((16, 16)) < 0.2] = 255
        p = folder / f"{i}.npz"
        np.savez(p, radar=rng.integers(0, 137, (3, 16, 16), dtype=np.uint8), label=label,
                 timestamp=np.int64(1_000 + i), pose=rng.normal(size=(4, 4)), sequence=np.array(f"seq{i % 2}"),
                 split=np.array(["train", "val", "test"][i % 3]), resolution_m=np.float64(0.5))
        paths.append(p)
    out = tmp / "local" / name
    write_dataset(paths, out, name=name, fingerprint=fingerprint,
                  config={"seed": seed, "stages": {"stack": stack or {"resolution_m": 0.5, "width_px": 16}}},
                  samples_per_shard=2, progress=False)
    return out


@pytest.fixture()
def dataset(tmp_path) -> Path:
    return make_dataset(tmp_path)


@pytest.fixture(params=["dir", "file-url", "memory"])
def location(request, tmp_path):
    """A fresh shared location of each kind."""
    if request.param == "dir":
        yield str(tmp_path / "shared")
    elif request.param == "file-url":
        yield "file://" + str(tmp_path / "shared-url")
    else:
        with memory_location("rss-test") as url:
            yield url


@contextlib.contextmanager
def memory_location(prefix: str) -> Iterator[str]:
    """A fresh fsspec ``memory://`` location (``prefix`` + a random suffix), removed afterwards."""
    url = f"memory://{prefix}-{uuid.uuid4().hex}"
    try:
        yield url
    finally:
        fs, root = sharing.open_location(url)
        if fs.exists(root):
            fs.rm(root, recursive=True)


def remote_files(url: str, fingerprint: str) -> list[str]:
    fs, root = sharing.open_location(url)
    d = f"{root}/{fingerprint}"
    return sorted(p.rsplit("/", 1)[-1] for p in fs.ls(d, detail=False)) if fs.exists(d) else []


def test_push_then_pull_gives_identical_verified_shards(dataset, location, tmp_path):
    report = push(dataset, location, progress=False)
    m = open_dataset(dataset)
    assert (report.copied, report.skipped) == (len(m.entries) + 1, 0)      # the shards and index.parquet
    assert remote_files(location, m.fingerprint) == sorted([e.file for e in m.entries] + ["index.parquet", MANIFEST])
    dest_root = tmp_path / "teammate" / "shards"
    got = pull(location, fingerprint=m.fingerprint, shards_dir=dest_root, progress=False)
    dest = dest_root / "ds"
    assert got.location == str(dest) and verify_dataset(dest) == []
    assert sorted(p.name for p in dest.iterdir()) == sorted(p.name for p in dataset.iterdir())
    for p in dataset.iterdir():
        assert (dest / p.name).read_bytes() == p.read_bytes()
    assert sorted(p.name for p in dest_root.iterdir()) == ["ds"]  # no temporary folder left
    # A second push finds everything there; a pull by name finds the same dataset.
    again = push(dataset, location, progress=False)
    assert (again.copied, again.skipped) == (0, len(m.entries) + 1)
    other = tmp_path / "third"
    pull(location, name="ds", shards_dir=other, progress=False)
    assert verify_dataset(other / "ds") == []


def test_interrupted_push_shows_nothing_and_resumes(dataset, location, tmp_path, monkeypatch):
    m = open_dataset(dataset)
    real_copy = sharing.copy_file
    calls = []

    def failing_copy(*args, **kw):
        if len(calls) == 2:
            raise OSError("network dropped")
        calls.append(args[1])
        return real_copy(*args, **kw)

    monkeypatch.setattr(sharing, "copy_file", failing_copy)
    with pytest.raises(OSError, match="network dropped"):
        push(dataset, location, progress=False)
    files = remote_files(location, m.fingerprint)
    assert MANIFEST not in files and len(files) == 2 and not any("partial" in f for f in files)
    assert find_remote(location, fingerprint=m.fingerprint) is None and list_remote(location) == []
    assert pull_if_available(location, m.fingerprint, tmp_path / "cache" / "ds") is False
    monkeypatch.setattr(sharing, "copy_file", real_copy)
    report = push(dataset, location, progress=False)
    assert (report.copied, report.skipped) == (len(m.entries) + 1 - 2, 2)
    assert [r for r, _ in list_remote(location)] and find_remote(location, fingerprint=m.fingerprint)
    assert pull_if_available(location, m.fingerprint, tmp_path / "cache" / "ds") is True
    assert verify_dataset(tmp_path / "cache" / "ds") == []


def test_interrupted_pull_leaves_no_dataset_and_resumes(dataset, tmp_path, monkeypatch):
    url = str(tmp_path / "shared")
    push(dataset, url, progress=False)
    n = len(open_dataset(dataset).files)      # the shards and index.parquet
    real_copy = sharing.copy_file
    calls = []

    def failing_copy(*args, **kw):
        if len(calls) == 3:
            raise OSError("disk went away")
        calls.append(1)
        return real_copy(*args, **kw)

    monkeypatch.setattr(sharing, "copy_file", failing_copy)
    with pytest.raises(OSError):
        pull(url, name="ds", shards_dir=tmp_path / "mine", progress=False)
    assert not (tmp_path / "mine" / "ds").exists()
    monkeypatch.setattr(sharing, "copy_file", real_copy)
    report = pull(url, name="ds", shards_dir=tmp_path / "mine", progress=False)
    assert (report.copied, report.skipped) == (n - 3, 3)
    assert verify_dataset(tmp_path / "mine" / "ds") == []


def _remote_dir(url: str, dataset: Path) -> Path:
    return Path(url) / open_dataset(dataset).fingerprint


def test_tampered_remote_shard_is_refused(dataset, tmp_path):
    url = str(tmp_path / "shared")
    push(dataset, url, progress=False)
    m = open_dataset(dataset)
    victim = _remote_dir(url, dataset) / m.entries[1].file
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    victim.write_bytes(bytes(raw))
    dest = tmp_path / "mine" / "ds"
    with pytest.raises(FormatError, match="sha256") as err:
        pull_if_available(url, m.fingerprint, dest)
    assert err.value.path == str(victim) and "refused" in err.value.reason
    assert not dest.exists()
    partial = dest.with_name(f".ds.pull-{m.fingerprint}")
    assert not (partial / m.entries[1].file).exists()  # the bad shard never lands under its name


def _edit_remote_manifest(url: str, dataset: Path, edit) -> Path:
    path = _remote_dir(url, dataset) / MANIFEST
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("bad", ["../escape.h5", "../../train-00000-of-00001.h5", "/tmp/train-00000-of-00001.h5"])
def test_remote_manifest_with_unsafe_name_is_refused(dataset, tmp_path, bad):
    url = str(tmp_path / "shared")
    push(dataset, url, progress=False)
    path = _edit_remote_manifest(url, dataset, lambda d: d["shards"][0].update(file=bad))
    with pytest.raises(FormatError, match="not a plain shard name") as err:
        pull(url, fingerprint=open_dataset(dataset).fingerprint, shards_dir=tmp_path / "mine", progress=False)
    assert err.value.path == str(path)
    assert not (tmp_path / "mine").exists() and not (tmp_path / "escape.h5").exists()


def test_schema_version_mismatch_is_refused(dataset, tmp_path):
    url = str(tmp_path / "shared")
    push(dataset, url, progress=False)
    fp = open_dataset(dataset).fingerprint
    future = SCHEMA_VERSION + 1
    _edit_remote_manifest(url, dataset, lambda d: d.update(schema_version=future))
    with pytest.raises(FormatError, match=f"schema_version {future} is not supported"):
        pull(url, fingerprint=fp, shards_dir=tmp_path / "mine", progress=False)
    # A shard whose own attrs carry another schema version (checksums made to match) is refused too.
    _edit_remote_manifest(url, dataset, lambda d: d.update(schema_version=SCHEMA_VERSION))
    m = open_dataset(dataset)
    shard = _remote_dir(url, dataset) / m.entries[0].file
    with h5py.File(shard, "a") as f:
        f.attrs["schema_version"] = 7
    _edit_remote_manifest(url, dataset, lambda d: d["shards"][0].update(sha256=sha256_of(shard),
                                                                         bytes=shard.stat().st_size))
    with pytest.raises(FormatError, match="schema_version attribute 7"):
        pull(url, fingerprint=fp, shards_dir=tmp_path / "mine", progress=False)
    assert not (tmp_path / "mine" / "ds").exists()


def test_pull_if_available_only_for_matching_fingerprint(tmp_path, capsys):
    url = str(tmp_path / "shared")
    a = make_dataset(tmp_path / "a", seed=1, fingerprint="fpaaaa")
    b = make_dataset(tmp_path / "b", seed=2, fingerprint="fpbbbb")
    push(a, url, progress=False)
    dest = tmp_path / "cache" / "ds"
    assert pull_if_available(url, "fpbbbb", dest) is False and not dest.exists()
    assert pull_if_available(url, "fpaaaa", dest) is True
    assert open_dataset(dest).fingerprint == "fpaaaa" and verify_dataset(dest) == []
    assert [p.read_bytes() for p in sorted(dest.glob("*.h5"))] == [p.read_bytes() for p in sorted(a.glob("*.h5"))]
    push(b, url, progress=False)
    assert pull_if_available(url, "fpbbbb", dest) is True  # replaces the older dataset of that name
    assert open_dataset(dest).fingerprint == "fpbbbb"
    assert pull_if_available(str(tmp_path / "nowhere"), "fpaaaa", tmp_path / "x") is False
    assert pull_if_available("", "fpaaaa", tmp_path / "x") is False
    capsys.readouterr()
    assert pull_if_available("nosuchprotocol://bucket/x", "fpaaaa", tmp_path / "x") is False
    assert "warning" in capsys.readouterr().err
    with pytest.raises(PipelineError):
        pull_if_available(url, "../fpaaaa", tmp_path / "x")


def test_push_refuses_to_overwrite_a_different_dataset(tmp_path):
    url = str(tmp_path / "shared")
    push(make_dataset(tmp_path / "a", seed=1, fingerprint="same"), url, progress=False)
    other = make_dataset(tmp_path / "b", seed=2, fingerprint="same")
    with pytest.raises(PipelineError, match="already holds a different dataset"):
        push(other, url, progress=False)


def test_push_refuses_a_broken_local_dataset(dataset, tmp_path):
    shard = next(dataset.glob("*.h5"))
    shard.write_bytes(shard.read_bytes()[:-10])
    with pytest.raises(FormatError, match="fails verify"):
        push(dataset, str(tmp_path / "shared"), progress=False)
    assert not (tmp_path / "shared").exists() or not any((tmp_path / "shared").rglob(MANIFEST))


def test_cli_with_flags(dataset, tmp_path, capsys):
    url = "memory://rss-cli-" + uuid.uuid4().hex
    try:
        assert cli_main(["push", "--to", url, "--dataset", str(dataset), "--no-progress"]) == 0
        assert "pushed ds" in capsys.readouterr().out
        assert cli_main(["datasets", "--remote", url]) == 0
        table = capsys.readouterr().out
        assert "fpA1b2c3" in table and "ds" in table and "grid=16px@0.5m" in table and "seed=0" in table
        assert cli_main(["pull", "--from", url, "--fingerprint", "fpA1b2c3", "--into", str(tmp_path / "got"),
                         "--no-progress"]) == 0
        assert "verified" in capsys.readouterr().out
        assert cli_main(["datasets", "--shards", str(tmp_path / "got"), "--json"]) == 0
        listed = json.loads(capsys.readouterr().out)
        assert [d["fingerprint"] for d in listed] == ["fpA1b2c3"]
        assert listed[0]["splits"] == {"train": 4, "val": 4, "test": 3}
        assert listed[0]["config"]["stages"]["stack"]["width_px"] == 16
        assert cli_main(["pull", "--from", url, "--fingerprint", "nothere", "--into", str(tmp_path / "x")]) == 1
        assert "no dataset" in capsys.readouterr().err
    finally:
        fs, root = sharing.open_location(url)
        fs.rm(root, recursive=True)


def test_cli_reads_remote_url_and_paths_from_stages_yaml(tmp_path, capsys):
    text = (REPO / "stages.yaml").read_text()
    assert "  url: null" in text and "name: sim-default" in text
    cfg = tmp_path / "stages.yaml"
    cfg.write_text(text.replace("  url: null", "  url: shared").replace("name: sim-default", "name: ds"))
    make_dataset(tmp_path / "tmp", fingerprint="fpcfg")
    (tmp_path / "data" / "shards").mkdir(parents=True)
    (tmp_path / "tmp" / "local" / "ds").rename(tmp_path / "data" / "shards" / "ds")
    assert cli_main(["push", "--config", str(cfg), "--no-progress"]) == 0
    assert (tmp_path / "shared" / "fpcfg" / MANIFEST).is_file()
    assert cli_main(["datasets", "--config", str(cfg)]) == 0
    assert "fpcfg" in capsys.readouterr().out
    (tmp_path / "data" / "shards" / "ds" / MANIFEST).unlink()
    assert cli_main(["pull", "--config", str(cfg), "--no-progress"]) == 0  # by dataset.name
    assert verify_dataset(tmp_path / "data" / "shards" / "ds") == []


def test_datasets_table_shows_the_grid_the_shards_hold_not_the_raw_stack_settings(tmp_path, capsys):
    # With stack.preset: paper the preset chooses the grid and the raw resolution_m / width_px
    # (here 0.2 m, 640 px) are not what the shards hold (16 px at 0.5 m): the manifest says.
    dataset = make_dataset(tmp_path, stack={"preset": "paper", "resolution_m": 0.2, "width_px": 640})
    assert config_summary(open_dataset(dataset)).endswith("grid=16px@0.5m")
    assert cli_main(["datasets", "--shards", str(dataset.parent)]) == 0
    table = capsys.readouterr().out
    assert "grid=16px@0.5m" in table and "640px" not in table and "0.2m" not in table


def test_memory_location_is_reachable_through_fsspec():
    # The memory filesystem the tests use behaves like a remote one (no local paths).
    fs, root = sharing.open_location("memory://rss-probe")
    assert not isinstance(fs, fsspec.implementations.local.LocalFileSystem) and root == "/rss-probe"


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(name="../../evil"), "not a plain folder name"),
    (lambda d: d.update(name=".hidden"), "not a plain folder name"),
    (lambda d: d.update(fingerprint="someoneelse"), "differs from its folder"),
])
def test_remote_manifest_name_and_fingerprint_are_checked(dataset, tmp_path, edit, message):
    url = str(tmp_path / "shared")
    push(dataset, url, progress=False)
    path = _edit_remote_manifest(url, dataset, edit)
    with pytest.raises(FormatError, match=message) as err:
        pull(url, fingerprint=open_dataset(dataset).fingerprint, shards_dir=tmp_path / "mine" / "shards",
             progress=False)
    assert err.value.path == str(path)
    assert not (tmp_path / "mine").exists() and not (tmp_path / "evil").exists()
