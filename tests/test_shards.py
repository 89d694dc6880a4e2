"""Shard writer, manifest, reader and verify on small random samples in the stack-stage format."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.__main__ import main as cli_main
from pipeline.classes import RADAR_CLASSES
from pipeline.errors import FormatError
from pipeline.shards import (
    MANIFEST, ShardReader, open_dataset, read_shard, read_shard_attrs, verify_dataset, write_dataset,
)

H = W = 24


def save_sample(path: Path, rng: np.random.Generator, *, split: str, sequence: str, timestamp: int,
                resolution_m: float = 0.5, shape: tuple[int, int] = (H, W), override: dict | None = None) -> dict:
    """One sample .npz as the stack stage writes it; returns the arrays."""
    label = rng.integers(0, 7, shape, dtype=np.uint8)
    label[rng.random(shape) < 0.1] = 255
    arrays = {
        "radar": rng.integers(0, 137, (3, *shape), dtype=np.uint8),
        "label": label,
        "timestamp": np.int64(timestamp),
        "pose": rng.normal(size=(4, 4)),
        "sequence": np.array(sequence),
        "split": np.array(split),
        "resolution_m": np.float64(resolution_m),
    }
    arrays.update(override or {})
    np.savez_compressed(path, **arrays)
    return arrays


def make_samples(folder: Path, n: int, seed: int = 0, splits=("train", "val", "test", "none")) -> list[dict]:
    """n random samples over two sequences and the given splits, file order shuffled."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        path = folder / f"s{i:04d}.npz"
        arrays = save_sample(path, rng, split=str(rng.choice(splits)), sequence=str(rng.choice(["seq-b", "seq-a"])),
                             timestamp=int(rng.integers(1_500_000_000_000_000, 1_600_000_000_000_000)))
        out.append({"path": path, **arrays})
    return out


def write(samples, out: Path, **kw) -> dict:
    args = dict(name="ds", fingerprint="fp0123", config={"seed": 0, "path": Path("/x")},
                samples_per_shard=3, progress=False)
    args.update(kw)
    return write_dataset([s["path"] for s in samples], out, **args)


@pytest.fixture()
def samples(tmp_path):
    return make_samples(tmp_path / "samples", 23, seed=1)


def test_roundtrip_order_counts_and_class_pixels(samples, tmp_path):
    out = tmp_path / "shards" / "ds"
    manifest = write(samples, out)
    assert verify_dataset(out) == []
    assert list(manifest)[:4] == ["schema_version", "name", "fingerprint", "created"]
    assert manifest["config"] == {"seed": 0, "path": "/x"}
    assert json.loads((out / MANIFEST).read_text()) == manifest
    m = open_dataset(out)
    for split in ("train", "val", "test"):
        want = sorted((s for s in samples if str(s["split"]) == split),
                      key=lambda s: (str(s["sequence"]), int(s["timestamp"])))
        assert m.splits[split] == len(want)
        entries = m.shards(split)
        n = len(entries)
        assert [e.file for e in entries] == [f"{split}-{i:05d}-of-{n:05d}.h5" for i in range(n)]
        assert [e.samples for e in entries] == [min(3, len(want) - 3 * i) for i in range(n)]
        assert all(e.path.is_absolute() and e.path.parent == out.absolute() for e in entries)
        if not want:
            continue
        got = [read_shard(e.path) for e in entries]
        cat = {k: np.concatenate([g[k] for g in got]) for k in got[0]}
        np.testing.assert_array_equal(cat["radar"], np.stack([s["radar"] for s in want]))
        np.testing.assert_array_equal(cat["label"], np.stack([s["label"] for s in want]))
        np.testing.assert_array_equal(cat["pose"], np.stack([s["pose"] for s in want]))
        assert cat["timestamp"].dtype == np.int64
        assert cat["timestamp"].tolist() == [int(s["timestamp"]) for s in want]
        assert cat["sequence"].tolist() == [str(s["sequence"]) for s in want]
        labels = np.stack([s["label"] for s in want])
        expect_pixels = [int((labels == c).sum()) for c in range(7)]
        assert m.class_pixels(split).tolist() == expect_pixels
        attrs = read_shard_attrs(entries[0].path)
        assert attrs == {"schema_version": 1, "fingerprint": "fp0123", "class_names": list(RADAR_CLASSES),
                         "resolution_m": 0.5, "width_px": W, "split": split}
        with h5py.File(entries[0].path) as f:
            assert f["radar"].chunks == (1, 3, H, W) and f["radar"].compression == "gzip"
            assert f["label"].chunks == (1, H, W)
    assert m.n_samples == sum(str(s["split"]) != "none" for s in samples)
    assert not any(p.name.startswith(".") for p in out.parent.iterdir())


def test_same_samples_give_byte_identical_shards(samples, tmp_path):
    a = write(samples, tmp_path / "a")
    rng = np.random.default_rng(5)
    shuffled = [samples[i] for i in rng.permutation(len(samples))]
    b = write(shuffled, tmp_path / "b")
    files = sorted(p.name for p in (tmp_path / "a").glob("*.h5"))
    assert files and files == sorted(p.name for p in (tmp_path / "b").glob("*.h5"))
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert a["shards"] == b["shards"]
    for e in a["shards"]:
        assert e["sha256"] == hashlib.sha256((tmp_path / "a" / e["file"]).read_bytes()).hexdigest()
        assert e["bytes"] == (tmp_path / "a" / e["file"]).stat().st_size


def test_parallel_shard_writing_gives_the_same_dataset(samples, tmp_path):
    """map_fn (the engine passes its workers') writes shards as independent jobs, in another
    order here: same files, same manifest entries."""
    import pickle
    from concurrent.futures import ThreadPoolExecutor
    used = []

    def reversed_pool_map(fn, jobs):
        pickle.loads(pickle.dumps(fn))                # what a cluster would ship must pickle
        used.append(len(jobs))
        with ThreadPoolExecutor(2) as pool:
            done = dict(zip(reversed(range(len(jobs))), pool.map(fn, list(reversed(jobs)))))
        return [done[i] for i in range(len(jobs))]

    a = write(samples, tmp_path / "a")
    b = write(samples, tmp_path / "b", map_fn=reversed_pool_map)
    assert used and used[0] == len(a["shards"]) > 1
    assert a["shards"] == b["shards"]
    for e in a["shards"]:
        assert (tmp_path / "a" / e["file"]).read_bytes() == (tmp_path / "b" / e["file"]).read_bytes()


def test_lzf_and_empty_split(tmp_path):
    samples = make_samples(tmp_path / "samples", 7, seed=2, splits=("train", "test"))
    out = tmp_path / "ds"
    manifest = write(samples, out, compression="lzf", samples_per_shard=4)
    assert manifest["splits"]["val"] == 0
    assert not list(out.glob("val-*"))
    assert verify_dataset(out) == []
    with h5py.File(next(out.glob("train-*.h5"))) as f:
        assert f["radar"].compression == "lzf"


def test_lazy_reader_matches_read_shard_and_pickles(samples, tmp_path):
    out = tmp_path / "ds"
    write(samples, out)
    path = open_dataset(out).shards("train")[0].path
    whole = read_shard(path)
    with ShardReader(path) as reader:
        clone = pickle.loads(pickle.dumps(reader))
        assert len(reader) == len(whole["timestamp"])
        for i, sample in enumerate(reader):
            np.testing.assert_array_equal(sample["radar"], whole["radar"][i])
            np.testing.assert_array_equal(sample["label"], whole["label"][i])
            assert sample["sequence"] == whole["sequence"][i]
            assert sample["timestamp"] == whole["timestamp"][i]
        np.testing.assert_array_equal(clone[-1]["pose"], whole["pose"][-1])
        with pytest.raises(IndexError):
            reader[len(reader)]
        clone.close()


@pytest.mark.parametrize("override, reason", [
    ({"radar": np.zeros((3, H, W), np.float32)}, "radar"),
    ({"radar": np.zeros((4, H, W), np.uint8)}, "(3, H, W)"),
    ({"label": np.zeros((H, W + 1), np.uint8)}, "label"),
    ({"pose": np.eye(3)}, "pose"),
    ({"timestamp": np.float64(1.0)}, "timestamp"),
    ({"split": np.array("training")}, "split"),
    ({"sequence": np.array(["a", "b"])}, "sequence"),
    ({"resolution_m": np.float64(-1)}, "resolution_m"),
    ({"sequence": np.array("x", dtype=object)}, "sequence"),
    ({"label": np.full((H, W), 9, np.uint8)}, "label holds values [9]"),
])
def test_bad_sample_is_named(tmp_path, override, reason):
    samples = make_samples(tmp_path / "samples", 3, seed=3)
    bad = tmp_path / "samples" / "bad.npz"
    save_sample(bad, np.random.default_rng(0), split="train", sequence="seq-z", timestamp=1, override=override)
    with pytest.raises(FormatError) as err:
        write(samples + [{"path": bad}], tmp_path / "ds")
    assert err.value.path == str(bad) and reason in err.value.reason
    assert not (tmp_path / "ds").exists() and os.listdir(tmp_path) == ["samples"]


def test_inconsistent_and_duplicate_samples(tmp_path):
    samples = make_samples(tmp_path / "samples", 3, seed=4, splits=("train",))
    rng = np.random.default_rng(9)
    other = tmp_path / "samples" / "other.npz"
    save_sample(other, rng, split="val", sequence="q", timestamp=5, shape=(H + 2, W + 2))
    with pytest.raises(FormatError, match="differs from"):
        write(samples + [{"path": other}], tmp_path / "ds")
    save_sample(other, rng, split="val", sequence="q", timestamp=5, resolution_m=0.25)
    with pytest.raises(FormatError, match="resolution_m"):
        write(samples + [{"path": other}], tmp_path / "ds")
    dup = tmp_path / "samples" / "dup.npz"
    save_sample(dup, rng, split="test", sequence=str(samples[0]["sequence"]), timestamp=int(samples[0]["timestamp"]))
    with pytest.raises(FormatError, match="duplicate"):
        write(samples + [{"path": dup}], tmp_path / "ds")


def test_rewrite_replaces_whole_dataset_and_failure_keeps_old(samples, tmp_path):
    out = tmp_path / "ds"
    write(samples, out, samples_per_shard=2)
    old_files = sorted(p.name for p in out.iterdir())
    write(samples, out, samples_per_shard=100)
    new_files = sorted(p.name for p in out.iterdir())
    assert new_files != old_files and verify_dataset(out) == []
    assert all("-of-00001" in f for f in new_files if f.endswith(".h5"))
    # A bad label is only found while writing shards: the old dataset stays as it was.
    bad = samples[0]["path"].with_name("zz-bad.npz")
    save_sample(bad, np.random.default_rng(1), split="test", sequence="zzz", timestamp=9,
                override={"label": np.full((H, W), 100, np.uint8)})
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(FormatError):
        write(samples + [{"path": bad}], out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "samples"]


def _edit_manifest(out: Path, edit) -> None:
    data = json.loads((out / MANIFEST).read_text())
    edit(data)
    (out / MANIFEST).write_text(json.dumps(data))


@pytest.mark.parametrize("bad_name", ["../train-00000-of-00001.h5", "/etc/passwd", "sub/train-00000-of-00001.h5",
                                      "train-00000-of-00001.h5/..", "..", "evil.h5"])
def test_open_dataset_refuses_unsafe_names(samples, tmp_path, bad_name):
    out = tmp_path / "ds"
    write(samples, out)
    _edit_manifest(out, lambda d: d["shards"][0].update(file=bad_name))
    with pytest.raises(FormatError, match="not a plain shard name") as err:
        open_dataset(out)
    assert err.value.path == str((out / MANIFEST).absolute())
    assert verify_dataset(out) and "not a plain shard name" in verify_dataset(out)[0]


def test_open_dataset_refuses_schema_version_and_link_outside(samples, tmp_path):
    out = tmp_path / "ds"
    write(samples, out)
    _edit_manifest(out, lambda d: d.update(schema_version=2))
    with pytest.raises(FormatError, match="schema_version 2 is not supported"):
        open_dataset(out)
    write(samples, out)
    first = open_dataset(out).shards()[0].path
    outside = tmp_path / "elsewhere.h5"
    first.rename(outside)
    first.symlink_to(outside)
    with pytest.raises(FormatError, match="link resolving outside"):
        open_dataset(out)


def test_verify_catches_truncation_edit_missing_stray_and_counts(samples, tmp_path, capsys):
    out = tmp_path / "ds"
    write(samples, out)
    assert cli_main(["verify", str(out)]) == 0
    assert capsys.readouterr().out.startswith("OK")
    entries = open_dataset(out).shards()
    truncated, edited, missing = entries[0].path, entries[1].path, entries[2].path
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    raw = bytearray(edited.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    edited.write_bytes(bytes(raw))
    missing.unlink()
    (out / "train-00099-of-00100.h5").write_bytes(b"stray")
    problems = verify_dataset(out)
    text = "\n".join(problems)
    assert f"{truncated}: {len(data) // 2} bytes" in text
    assert f"{edited}: sha256" in text
    assert f"{missing}: missing" in text
    assert "train-00099-of-00100.h5: .h5 file not listed" in text
    assert cli_main(["verify", str(out)]) == 1
    assert str(truncated) in capsys.readouterr().out


def test_verify_recounts_class_pixels_and_checks_attrs(samples, tmp_path):
    out = tmp_path / "ds"
    write(samples, out)
    _edit_manifest(out, lambda d: d["shards"][0]["class_pixels"].__setitem__(0, d["shards"][0]["class_pixels"][0] + 1))
    problems = verify_dataset(out)
    assert len(problems) == 1 and "class_pixels recount" in problems[0]
    write(samples, out)
    _edit_manifest(out, lambda d: d.update(fingerprint="other"))
    problems = verify_dataset(out)
    assert problems and all("attribute fingerprint = 'fp0123', manifest says 'other'" in p for p in problems)
    write(samples, out)
    path = open_dataset(out).shards()[0].path
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 3
    assert any("schema_version attribute 3" in p for p in verify_dataset(out))
    with pytest.raises(FormatError, match="schema_version 3 is not supported"):
        read_shard(path)


def test_manifest_count_mismatch_is_refused(samples, tmp_path):
    out = tmp_path / "ds"
    write(samples, out)
    _edit_manifest(out, lambda d: d["splits"].update(train=d["splits"]["train"] + 1))
    with pytest.raises(FormatError, match="splits.train"):
        open_dataset(out)


def test_shard_bytes_identical_across_processes(samples, tmp_path):
    """No timestamps or process state leak into the files: a fresh interpreter writes the same bytes."""
    import subprocess
    import sys

    a = write(samples, tmp_path / "a")
    listing = tmp_path / "paths.json"
    listing.write_text(json.dumps([str(s["path"]) for s in samples]))
    code = ("import json, sys; from pathlib import Path; from pipeline.shards import write_dataset; "
            "write_dataset(json.loads(Path(sys.argv[1]).read_text()), sys.argv[2], name='ds', fingerprint='fp0123', "
            "config={'seed': 0, 'path': '/x'}, samples_per_shard=3, progress=False)")
    subprocess.run([sys.executable, "-c", code, str(listing), str(tmp_path / "b")], check=True,
                   cwd=Path(__file__).resolve().parents[1])
    b = json.loads((tmp_path / "b" / MANIFEST).read_text())
    assert [(e["file"], e["sha256"]) for e in a["shards"]] == [(e["file"], e["sha256"]) for e in b["shards"]]
