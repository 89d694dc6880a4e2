"""Shard writer, manifest, reader and verify on small random samples in the stack-stage format
(with and without the simulator's visible truth)."""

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
from pipeline.errors import FormatError, PipelineError
from pipeline.shards import (
    MANIFEST, ShardReader, open_dataset, read_shard, read_shard_attrs, verify_dataset, write_dataset,
)

H = W = 24


def random_classes(rng: np.random.Generator, shape: tuple[int, int], ignored: float = 0.1) -> np.ndarray:
    """uint8 classes 0..6 with about ``ignored`` of the pixels 255."""
    image = rng.integers(0, 7, shape, dtype=np.uint8)
    image[rng.random(shape) < ignored] = 255
    return image


def save_sample(path: Path, rng: np.random.Generator, *, split: str, sequence: str, timestamp: int,
                resolution_m: float = 0.5, shape: tuple[int, int] = (H, W), override: dict | None = None,
                truth: bool = False) -> dict:
    """One sample .npz as the stack stage writes it (with ``truth`` as on synthetic drives when
    asked); returns the arrays."""
    label = random_classes(rng, shape)
    arrays = {
        "radar": rng.integers(0, 137, (3, *shape), dtype=np.uint8),
        "label": label,
        "timestamp": np.int64(timestamp),
        "pose": rng.normal(size=(4, 4)),
        "sequence": np.array(sequence),
        "split": np.array(split),
        "resolution_m": np.float64(resolution_m),
    }
    if truth:
        arrays["truth"] = random_classes(rng, shape, ignored=0.3)
    arrays.update(override or {})
    np.savez_compressed(path, **arrays)
    return arrays


def make_samples(folder: Path, n: int, seed: int = 0, splits=("train", "val", "test", "none"),
                 truth: bool = False) -> list[dict]:
    """n random samples over two sequences and the given splits, file order shuffled."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        path = folder / f"s{i:04d}.npz"
        arrays = save_sample(path, rng, split=str(rng.choice(splits)), sequence=str(rng.choice(["seq-b", "seq-a"])),
                             timestamp=int(rng.integers(1_500_000_000_000_000, 1_600_000_000_000_000)),
                             truth=truth)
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
        assert attrs == {"schema_version": 2, "fingerprint": "fp0123", "class_names": list(RADAR_CLASSES),
                         "resolution_m": 0.5, "width_px": W, "split": split, "has_truth": False}
        assert "truth" not in got[0] and all("truth_class_pixels" not in e.to_dict() for e in entries)
        with h5py.File(entries[0].path) as f:
            assert f["radar"].chunks == (1, 3, H, W) and f["radar"].compression == "gzip"
            assert f["label"].chunks == (1, H, W)
    assert m.n_samples == sum(str(s["split"]) != "none" for s in samples)
    assert manifest["has_truth"] is False and m.has_truth is False and m.schema_version == 2
    assert list(manifest)[-2:] == ["index", "shards"] and manifest["index"]["rows"] == m.n_samples
    assert sorted(p.name for p in out.iterdir() if not p.name.endswith(".h5")) == ["index.parquet", MANIFEST]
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


def test_source_date_epoch_makes_the_manifest_byte_identical(samples, tmp_path, monkeypatch):
    """``created`` is the one field of a manifest that depends on when it was written; with
    SOURCE_DATE_EPOCH set two writes of the same samples give the same manifest bytes."""
    epoch = int(np.random.default_rng().integers(0, 2**31))
    monkeypatch.setenv("SOURCE_DATE_EPOCH", str(epoch))
    write(samples, tmp_path / "a")
    write(samples, tmp_path / "b")
    raw = (tmp_path / "a" / MANIFEST).read_bytes()
    assert raw == (tmp_path / "b" / MANIFEST).read_bytes()
    from datetime import datetime, timezone
    assert json.loads(raw)["created"] == datetime.fromtimestamp(epoch, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "yesterday")
    with pytest.raises(PipelineError, match="SOURCE_DATE_EPOCH"):
        write(samples, tmp_path / "c")
    assert not (tmp_path / "c").exists()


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
    _edit_manifest(out, lambda d: d.update(schema_version=3))
    with pytest.raises(FormatError, match=r"schema_version 3 is not supported .*make labels"):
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
    # The shard's recount and index.parquet's rows both disagree with the edited manifest.
    assert len(problems) == 2 and "class_pixels recount" in problems[0]
    assert problems[1].startswith(f"{out.absolute() / 'index.parquet'}: pixel counts of rows 0..2 sum to")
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
    assert a["index"] == b["index"]                    # index.parquet too


# --------------------------------------------------------------------------------------------
# Truth (schema 2): the simulator's visible radar truth, carried when every sample has it

@pytest.fixture()
def truth_samples(tmp_path):
    return make_samples(tmp_path / "truth-samples", 17, seed=11, truth=True)


def _fix_checksums(out: Path) -> None:
    """Re-record every shard's sha256 and size, so verify reaches the content checks."""
    _edit_manifest(out, lambda d: [e.update(sha256=hashlib.sha256((out / e["file"]).read_bytes()).hexdigest(),
                                            bytes=(out / e["file"]).stat().st_size) for e in d["shards"]])


def test_truth_roundtrip_counts_and_reader(truth_samples, tmp_path):
    out = tmp_path / "ds"
    manifest = write(truth_samples, out)
    assert manifest["has_truth"] is True and verify_dataset(out) == []
    m = open_dataset(out)
    assert m.has_truth
    for split in ("train", "val", "test"):
        want = sorted((s for s in truth_samples if str(s["split"]) == split),
                      key=lambda s: (str(s["sequence"]), int(s["timestamp"])))
        if not want:
            continue
        got = [read_shard(e.path) for e in m.shards(split)]
        truth = np.concatenate([g["truth"] for g in got])
        np.testing.assert_array_equal(truth, np.stack([s["truth"] for s in want]))
        np.testing.assert_array_equal(np.concatenate([g["label"] for g in got]), np.stack([s["label"] for s in want]))
        assert m.truth_class_pixels(split).tolist() == [int((truth == c).sum()) for c in range(7)]
        assert m.truth_class_pixels(split).tolist() != m.class_pixels(split).tolist()
        for e in m.shards(split):
            assert read_shard_attrs(e.path)["has_truth"] is True
            with h5py.File(e.path) as f:
                assert f["truth"].dtype == np.uint8 and f["truth"].chunks == (1, H, W)
                assert (f["truth"].compression, f["truth"].compression_opts) == \
                       (f["label"].compression, f["label"].compression_opts) == ("gzip", 1)
            with ShardReader(e.path) as reader:
                assert reader.has_truth
                for i, sample in enumerate(reader):
                    np.testing.assert_array_equal(sample["truth"], read_shard(e.path)["truth"][i])
    write(make_samples(tmp_path / "plain", 4, seed=3), tmp_path / "plain-ds")
    with pytest.raises(ValueError, match="no truth"):
        open_dataset(tmp_path / "plain-ds").truth_class_pixels("train")


def test_truth_shards_are_byte_identical_whatever_the_order_and_workers(truth_samples, tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    def pool_map(fn, jobs):
        with ThreadPoolExecutor(3) as pool:
            return list(pool.map(fn, jobs))

    a = write(truth_samples, tmp_path / "a")
    shuffled = [truth_samples[i] for i in np.random.default_rng(2).permutation(len(truth_samples))]
    b = write(shuffled, tmp_path / "b", map_fn=pool_map)
    assert a["shards"] == b["shards"] and len(a["shards"]) > 2
    for e in a["shards"]:
        assert (tmp_path / "a" / e["file"]).read_bytes() == (tmp_path / "b" / e["file"]).read_bytes()


def test_mixed_truth_is_written_without_truth_and_warns(tmp_path, capsys):
    """Some samples with truth, some without (a synthetic and a real drive in one dataset): the
    dataset has no truth, and a warning names one sample of each kind."""
    with_truth = make_samples(tmp_path / "synthetic", 5, seed=6, splits=("train", "test"), truth=True)
    without = make_samples(tmp_path / "real", 4, seed=7, splits=("train", "test"))
    for s in without:
        s["path"] = s["path"].rename(s["path"].with_name("real-" + s["path"].name))
    warnings: list[str] = []
    manifest = write(with_truth + without, tmp_path / "ds", warn=warnings.append)
    assert len(warnings) == 1 and "5 of 9 samples carry truth" in warnings[0]
    assert "WITHOUT truth" in warnings[0] and "real-" in warnings[0] and "synthetic" in warnings[0]
    assert manifest["has_truth"] is False and verify_dataset(tmp_path / "ds") == []
    for e in open_dataset(tmp_path / "ds").shards():
        assert "truth" not in read_shard(e.path) and e.truth_class_pixels is None
    # The default warning goes to stderr.
    capsys.readouterr()
    write(with_truth + without, tmp_path / "ds2")
    assert "WITHOUT truth" in capsys.readouterr().err
    # Only written samples count: truth-less samples of split "none" leave the truth in.
    left_out = tmp_path / "real" / "left-out.npz"
    save_sample(left_out, np.random.default_rng(0), split="none", sequence="real", timestamp=3)
    warnings.clear()
    manifest = write(with_truth + [{"path": left_out}], tmp_path / "ds3", warn=warnings.append)
    assert manifest["has_truth"] is True and warnings == []


@pytest.mark.parametrize("truth, reason", [
    (np.zeros((H, W), np.int16), "'truth' has dtype int16"),
    (np.zeros((H, W + 1), np.uint8), "sample truth has shape"),
    (np.zeros((2, H, W), np.uint8), "expected 2 dimensions"),
    (np.full((H, W), 7, np.uint8), "truth holds values [7]"),
])
def test_bad_truth_in_a_sample_is_named(tmp_path, truth, reason):
    samples = make_samples(tmp_path / "samples", 3, seed=3, splits=("train",), truth=True)
    bad = tmp_path / "samples" / "bad.npz"
    save_sample(bad, np.random.default_rng(0), split="train", sequence="seq-z", timestamp=1,
                override={"truth": truth})
    with pytest.raises(FormatError) as err:
        write(samples + [{"path": bad}], tmp_path / "ds")
    assert err.value.path == str(bad) and reason in err.value.reason
    assert not (tmp_path / "ds").exists()


def _set_truth_value(f: h5py.File) -> None:
    truth = f["truth"][()]
    truth[0, 0, 0] = 9
    f["truth"][...] = truth


def _reshape_truth(f: h5py.File) -> None:
    k = f["truth"].shape[0]
    del f["truth"]
    f.create_dataset("truth", data=np.zeros((k, H, W - 1), np.uint8))


def _retype_truth(f: h5py.File) -> None:
    data = f["truth"][()]
    del f["truth"]
    f.create_dataset("truth", data=data.astype(np.int16))


def _drop_truth(f: h5py.File) -> None:
    del f["truth"]


def _clear_has_truth(f: h5py.File) -> None:
    f.attrs["has_truth"] = np.bool_(False)


@pytest.mark.parametrize("tamper, reason", [
    (_set_truth_value, "truth holds values [9]"),
    (_reshape_truth, f"expected uint8 (3, {H}, {W}) (like label)"),
    (_retype_truth, "truth is int16"),
    (_drop_truth, "missing dataset truth (the manifest says has_truth is true)"),
    (_clear_has_truth, "attribute has_truth = False, manifest says True"),
])
def test_verify_catches_tampered_or_missing_truth(truth_samples, tmp_path, tamper, reason):
    out = tmp_path / "ds"
    write(truth_samples, out)
    path = open_dataset(out).shards("train")[0].path
    with h5py.File(path, "a") as f:
        tamper(f)
    _fix_checksums(out)
    problems = verify_dataset(out)
    assert len(problems) == 1 and problems[0].startswith(f"{path}: ") and reason in problems[0], problems
    if tamper in (_drop_truth, _clear_has_truth):
        with pytest.raises(FormatError, match="has_truth"):
            read_shard(path)


def test_verify_recounts_truth_pixels_and_refuses_stray_truth(truth_samples, samples, tmp_path):
    out = tmp_path / "ds"
    write(truth_samples, out)
    _edit_manifest(out, lambda d: d["shards"][1]["truth_class_pixels"].__setitem__(3, 0))
    problems = verify_dataset(out)
    assert len(problems) == 1 and "truth_class_pixels recount" in problems[0]
    _edit_manifest(out, lambda d: d["shards"][1].pop("truth_class_pixels"))
    with pytest.raises(FormatError, match=r"shards\[1\].truth_class_pixels must be 7"):
        open_dataset(out)
    # A dataset without truth whose shard gained one is refused by verify and the reader.
    plain = tmp_path / "plain"
    write(samples, plain)
    path = open_dataset(plain).shards()[0].path
    with h5py.File(path, "a") as f:
        f.create_dataset("truth", data=f["label"][()])
    _fix_checksums(plain)
    problems = verify_dataset(plain)
    assert len(problems) == 1 and "holds a truth dataset but the manifest says has_truth is false" in problems[0]
    with pytest.raises(FormatError, match="truth dataset but has_truth is false"):
        read_shard(path)
    _edit_manifest(plain, lambda d: d.pop("has_truth"))
    with pytest.raises(FormatError, match="has_truth None is not true or false"):
        open_dataset(plain)


def _downgrade_to_schema_1(out: Path) -> None:
    """Turn a truth-less schema-2 dataset into what the schema-1 writer made (no index either)."""
    for p in out.glob("*.h5"):
        with h5py.File(p, "a") as f:
            f.attrs["schema_version"] = np.int64(1)
            del f.attrs["has_truth"]
    (out / "index.parquet").unlink()
    _edit_manifest(out, lambda d: (d.update(schema_version=1), d.pop("has_truth"), d.pop("index")))
    _fix_checksums(out)


def test_schema_1_datasets_still_read_as_without_truth(samples, tmp_path):
    out = tmp_path / "ds"
    write(samples, out)
    before = {e.path: read_shard(e.path) for e in open_dataset(out).shards()}
    _downgrade_to_schema_1(out)
    m = open_dataset(out)
    assert (m.schema_version, m.has_truth) == (1, False) and verify_dataset(out) == []
    for path, arrays in before.items():
        again = read_shard(path)
        assert set(again) == set(arrays) and "truth" not in again
        np.testing.assert_array_equal(again["label"], arrays["label"])
        with ShardReader(path) as reader:
            assert not reader.has_truth and "truth" not in reader[0]
    # Schema 1 never had truth: a manifest or shard claiming it is wrong.
    with h5py.File(m.shards()[0].path, "a") as f:
        f.attrs["has_truth"] = np.bool_(False)
    _fix_checksums(out)
    assert any("attribute has_truth in a schema-1 shard" in p for p in verify_dataset(out))
    _edit_manifest(out, lambda d: d.update(has_truth=False))
    with pytest.raises(FormatError, match="schema_version 1 manifest has has_truth"):
        open_dataset(out)
