"""index.parquet: one row per sample beside manifest.json (pipeline/sample_index.py), written with
the shards, checked by verify, carried by push/pull, summarised by ``datasets --samples``."""

from __future__ import annotations

import json
import math
import pickle
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from pipeline import sharing
from pipeline.__main__ import main as cli_main
from pipeline.classes import RADAR_CLASSES
from pipeline.errors import FormatError, PipelineError
from pipeline.shards import MANIFEST, open_dataset, read_index, read_shard, sha256_of, verify_dataset, write_dataset
from pipeline.sharing import pull, pull_if_available, push
from tests.test_shards import H, W, _downgrade_to_schema_1, _edit_manifest, save_sample
from tests.test_sharing import memory_location

RES = 4.0            # 24 px at 4 m: pixel centres reach 46 m along an axis, so labels lie beyond 40 m too
INDEX = "index.parquet"
T0 = {"seq-a": 1_547_000_000_000_000, "seq-b": 1_547_100_000_000_000}
EXPECTED_COLUMNS = (["split", "shard", "row", "sequence", "timestamp", "x", "y", "yaw"]
                    + [f"px40_{c}" for c in RADAR_CLASSES] + [f"pxfar_{c}" for c in RADAR_CLASSES] + ["has_truth"])


def pose_of(x: float, y: float, yaw: float) -> np.ndarray:
    """A 4x4 pose at world (x, y) heading ``yaw``."""
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:2, 3] = x, y
    return pose


def sparse_label(rng: np.random.Generator) -> np.ndarray:
    """Mostly Empty, some 255, and about half of the other classes as scattered pixels (so
    samples differ in which classes they hold)."""
    label = np.zeros((H, W), np.uint8)
    for c in range(1, 7):
        if rng.random() < 0.5:
            label[rng.random((H, W)) < 0.04] = c
    label[rng.random((H, W)) < 0.1] = 255
    return label


def crafted_label() -> np.ndarray:
    """All ignored but four pixels whose distance from the centre is known (pixel i lies at
    (i - 11.5) * 4 m): Pedestrian at the centre and Construction at 38.1 m (within 40 m), Pole-like
    at 42.0 m and Vehicle in the corner at 65.1 m (beyond)."""
    label = np.full((H, W), 255, np.uint8)
    label[11, 11], label[11, 2], label[11, 1], label[0, 0] = 3, 1, 2, 4
    return label


def make_index_samples(folder: Path, n: int = 15, seed: int = 0, truth: bool = False, crafted: bool = True) -> list[dict]:
    """n samples over two sequences and all splits (and ``none``), at 4 m per pixel with known
    poses, plus (``crafted``) one test sample (``crafted_label``) at (10, -5) heading 30 degrees."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        seq = ("seq-a", "seq-b")[i % 2]
        split = ("train", "val", "test", "none")[(i // 2) % 4]
        pose = pose_of(*rng.normal(scale=50, size=2), rng.uniform(-math.pi, math.pi))
        path = folder / f"s{i:03d}.npz"
        arrays = save_sample(path, rng, split=split, sequence=seq, timestamp=T0[seq] + int(rng.integers(0, 90_000_000)),
                             resolution_m=RES, override={"pose": pose, "label": sparse_label(rng)}, truth=truth)
        out.append({"path": path, **arrays})
    if not crafted:
        return out
    path = folder / "crafted.npz"
    arrays = save_sample(path, rng, split="test", sequence="seq-a", timestamp=T0["seq-a"] + 95_000_000, resolution_m=RES,
                         override={"pose": pose_of(10.0, -5.0, math.pi / 6), "label": crafted_label()}, truth=truth)
    return out + [{"path": path, **arrays}]


def write(samples: list[dict], out: Path, **kw) -> dict:
    args = dict(name="ds", fingerprint="fpIdx01", config={"seed": 0}, samples_per_shard=3, progress=False)
    args.update(kw)
    return write_dataset([s["path"] for s in samples], out, **args)


@pytest.fixture()
def samples(tmp_path) -> list[dict]:
    return make_index_samples(tmp_path / "samples")


@pytest.fixture()
def dataset(samples, tmp_path) -> Path:
    out = tmp_path / "shards" / "ds"
    write(samples, out)
    return out


def near_counts(label: np.ndarray) -> tuple[list[int], list[int]]:
    """Per class, pixels within 40 m of the grid centre and beyond, pixel by pixel."""
    near, far = [0] * 7, [0] * 7
    for i in range(H):
        for j in range(W):
            c = int(label[i, j])
            if c < 7:
                d = math.hypot((i - (H - 1) / 2) * RES, (j - (W - 1) / 2) * RES)
                (near if d <= 40.0 else far)[c] += 1
    return near, far


def kept(samples: list[dict]) -> list[dict]:
    return [s for s in samples if str(s["split"]) != "none"]


# --------------------------------------------------------------------------------------------
# What the index holds

def test_rows_agree_with_the_samples_and_the_shards(samples, dataset):
    table = read_index(dataset)
    m = open_dataset(dataset)
    assert table.column_names == EXPECTED_COLUMNS and table.num_rows == m.n_samples == len(kept(samples)) == 13
    assert m.index is not None and m.index.to_dict()["rows"] == 13 and m.index.path == dataset.absolute() / INDEX
    by_key = {(str(s["sequence"]), int(s["timestamp"])): s for s in kept(samples)}
    rows = table.to_pylist()
    assert [r["split"] for r in rows] == sorted((r["split"] for r in rows), key=("train", "val", "test").index)
    for r in rows:
        s = by_key[r["sequence"], r["timestamp"]]
        shard = read_shard(dataset / r["shard"])
        assert (shard["sequence"][r["row"]], shard["timestamp"][r["row"]]) == (r["sequence"], r["timestamp"])
        assert r["split"] == str(s["split"]) and r["has_truth"] is False
        assert (r["x"], r["y"]) == (s["pose"][0, 3], s["pose"][1, 3])
        assert r["yaw"] == pytest.approx(math.atan2(s["pose"][1, 0], s["pose"][0, 0]), abs=1e-12)
        near, far = near_counts(s["label"])
        assert [r[f"px40_{c}"] for c in RADAR_CLASSES] == near
        assert [r[f"pxfar_{c}"] for c in RADAR_CLASSES] == far
    assert sum(r[f"pxfar_{c}"] for r in rows for c in RADAR_CLASSES) > 0   # the radius splits the images
    for e in m.entries:
        part = [r for r in rows if r["shard"] == e.file]
        assert [r["row"] for r in part] == list(range(e.samples))
        assert [sum(r[f"px40_{c}"] + r[f"pxfar_{c}"] for r in part) for c in RADAR_CLASSES] == list(e.class_pixels)


def test_crafted_sample_pixels_pose_and_the_readme_query(dataset):
    table = read_index(dataset)
    (crafted,) = [r for r in table.to_pylist() if r["timestamp"] == T0["seq-a"] + 95_000_000]
    assert {k: v for k, v in crafted.items() if k.startswith("px") and v} == {
        "px40_Pedestrian": 1, "px40_Construction": 1, "pxfar_Pole-like": 1, "pxfar_Vehicle": 1}
    assert (crafted["x"], crafted["y"]) == (10.0, -5.0) and crafted["yaw"] == pytest.approx(math.pi / 6, abs=1e-12)
    # The README's example: test samples with a pedestrian within 40 m.
    t = pq.read_table(dataset / INDEX)
    hits = t.filter(pc.and_(pc.equal(t["split"], "test"), pc.greater(t["px40_Pedestrian"], 0)))
    want = [r["timestamp"] for r in table.to_pylist() if r["split"] == "test" and r["px40_Pedestrian"] > 0]
    assert hits.column("timestamp").to_pylist() == want and crafted["timestamp"] in want and len(want) < 4


def test_has_truth_follows_the_shards(tmp_path):
    with_truth = make_index_samples(tmp_path / "synthetic", 6, seed=3, truth=True)
    write(with_truth, tmp_path / "a")
    assert read_index(tmp_path / "a").column("has_truth").to_pylist() == [True] * 7
    without = make_index_samples(tmp_path / "real", 4, seed=4, crafted=False)
    write(with_truth + without, tmp_path / "b", warn=lambda _: None)     # a mix is written without truth
    assert read_index(tmp_path / "b").column("has_truth").to_pylist() == [False] * 11
    assert verify_dataset(tmp_path / "a") == verify_dataset(tmp_path / "b") == []


# --------------------------------------------------------------------------------------------
# Deterministic bytes

def _reversed_threads(fn, jobs):
    with ThreadPoolExecutor(3) as pool:
        done = dict(zip(reversed(range(len(jobs))), pool.map(fn, list(reversed(jobs)))))
    return [done[i] for i in range(len(jobs))]


def _processes(fn, jobs):
    with ProcessPoolExecutor(2) as pool:
        return list(pool.map(fn, jobs))


def test_index_is_byte_identical_whatever_the_writers(samples, tmp_path):
    """The engine passes its workers' map: serial, threads in reverse order, other processes and
    shuffled sample order all give the same index.parquet bytes."""
    base = write(samples, tmp_path / "serial")
    raw = (tmp_path / "serial" / INDEX).read_bytes()
    shuffled = [samples[i] for i in np.random.default_rng(7).permutation(len(samples))]
    for name, kw in (("threads", {"map_fn": _reversed_threads}), ("processes", {"map_fn": _processes}),
                     ("shuffled", {})):
        got = write(shuffled if name == "shuffled" else samples, tmp_path / name, **kw)
        assert (tmp_path / name / INDEX).read_bytes() == raw, name
        assert got["index"] == base["index"] and got["shards"] == base["shards"]
    meta = pq.ParquetFile(tmp_path / "serial" / INDEX).metadata
    assert meta.metadata is None and meta.num_row_groups == 1                  # no key-value metadata
    assert {meta.row_group(0).column(i).compression for i in range(meta.num_columns)} == {"ZSTD"}
    assert base["index"] == {"file": INDEX, "sha256": sha256_of(tmp_path / "serial" / INDEX), "bytes": len(raw),
                             "rows": 13}


def test_shard_results_pickle_for_cluster_writers(samples, tmp_path):
    """What a worker sends back (counts and the shard's index rows) survives pickling."""
    calls = []

    def pickling_map(fn, jobs):
        results = [pickle.loads(pickle.dumps(fn(job))) for job in pickle.loads(pickle.dumps(jobs))]
        calls.append(len(results))
        return results

    write(samples, tmp_path / "a", map_fn=pickling_map)
    write(samples, tmp_path / "b")
    assert calls and (tmp_path / "a" / INDEX).read_bytes() == (tmp_path / "b" / INDEX).read_bytes()


# --------------------------------------------------------------------------------------------
# Tampering: verify and read_index

def _column_edit(column: str, edit: Callable[[np.ndarray], None]) -> Callable[[pa.Table], pa.Table]:
    """A table edit that changes the values of one column in place (same type)."""
    def apply(table: pa.Table) -> pa.Table:
        values = table.column(column).to_numpy(zero_copy_only=False).copy()
        edit(values)
        i = table.schema.get_field_index(column)
        return table.set_column(i, table.schema.field(i), pa.array(values, type=table.schema.field(i).type))
    return apply


def _both(*edits):
    def apply(table):
        for e in edits:
            table = e(table)
        return table
    return apply


def _move_one_pixel(values: np.ndarray, delta: int) -> None:
    values[3] += delta


def _retype_timestamp(table: pa.Table) -> pa.Table:
    i = table.schema.get_field_index("timestamp")
    return table.set_column(i, pa.field("timestamp", pa.float64(), nullable=False),
                            pc.cast(table.column(i), pa.float64()))


def _swap_rows(table: pa.Table) -> pa.Table:
    order = list(range(table.num_rows))
    order[0], order[1] = 1, 0
    return table.take(order)


def rewrite_index(out: Path, edit: Callable[[pa.Table], pa.Table], fix_sha: bool = True) -> Path:
    """Rewrite out/index.parquet through ``edit``; with ``fix_sha`` record the new sha256 and
    size in the manifest (so verify reaches the content checks)."""
    path = out / INDEX
    pq.write_table(edit(pq.read_table(path)), path)
    if fix_sha:
        _edit_manifest(out, lambda d: d["index"].update(sha256=sha256_of(path), bytes=path.stat().st_size))
    return path


@pytest.mark.parametrize("edit, reasons", [
    # a pixel moved from within 40 m to beyond: per-shard sums still agree, the row does not
    (_both(_column_edit("px40_Empty", lambda v: _move_one_pixel(v, -1)),
           _column_edit("pxfar_Empty", lambda v: _move_one_pixel(v, 1))),
     ["row 3 (train-00001-of-00002.h5 sample 0): px40_Empty is", "row 3 (train-00001-of-00002.h5 sample 0): pxfar_Empty"]),
    (_column_edit("px40_Vehicle", lambda v: _move_one_pixel(v, 1)),
     ["row 3 (train-00001-of-00002.h5 sample 0): px40_Vehicle is", "pixel counts of rows 3..3 sum to"]),
    (_column_edit("timestamp", lambda v: v.__setitem__(0, v[0] + 1)), ["row 0 (train-00000-of-00002.h5 sample 0): timestamp"]),
    (_column_edit("sequence", lambda v: v.__setitem__(2, "seq-z")), ["row 2 (train-00000-of-00002.h5 sample 2): sequence"]),
    (_column_edit("split", lambda v: v.__setitem__(5, "train")), ["split is 'train', the shard gives 'val'"]),
    (_column_edit("yaw", lambda v: v.__setitem__(1, v[1] + 1e-6)), ["row 1 (train-00000-of-00002.h5 sample 1): yaw"]),
    (_column_edit("has_truth", lambda v: v.__setitem__(3, True)), ["has_truth is True, the shard gives False"]),
    (_swap_rows, ["row 0 (train-00000-of-00002.h5 sample 0): row is 1, the shard gives 0"]),
    (lambda t: t.slice(0, t.num_rows - 1), ["12 rows, the manifest says 13 (one per sample)"]),
    (_retype_timestamp, ["column 'timestamp' is double, expected int64 not null"]),
    (lambda t: t.append_column("extra", pa.array([0] * t.num_rows)), ["unexpected column 'extra'"]),
    (lambda t: t.drop_columns(["yaw"]), ["lacks column 'yaw'"]),
])
def test_verify_refuses_an_index_that_disagrees_with_the_shards(dataset, capsys, edit, reasons):
    assert verify_dataset(dataset) == []
    path = rewrite_index(dataset, edit)
    problems = verify_dataset(dataset)
    assert problems and all(p.startswith(f"{path.absolute()}: ") for p in problems), problems
    for reason in reasons:
        assert any(reason in p for p in problems), (reason, problems)
    assert cli_main(["verify", str(dataset)]) == 1 and str(path.absolute()) in capsys.readouterr().out


def _flip_a_byte(out: Path) -> None:
    path = out / INDEX
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("tamper, reason", [
    (_flip_a_byte, "sha256"),
    (lambda out: _edit_manifest(out, lambda d: d["index"].update(sha256="0" * 64)), "sha256"),
    (lambda out: rewrite_index(out, _swap_rows, fix_sha=False), "manifest says"),
    (lambda out: (out / INDEX).write_bytes((out / INDEX).read_bytes()[:-9]), "bytes, manifest says"),
    (lambda out: (out / INDEX).unlink(), "missing"),
])
def test_broken_checksum_is_refused_by_verify_and_read_index(dataset, tamper, reason):
    tamper(dataset)
    path = dataset.absolute() / INDEX
    problems = verify_dataset(dataset)
    assert problems and all(p.startswith(f"{path}: ") for p in problems) and any(reason in p for p in problems), problems
    with pytest.raises(FormatError, match=reason) as err:
        read_index(dataset)
    assert err.value.path == str(path)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("index"), "manifest lacks index (index.parquet; required from schema 2"),
    (lambda d: d["index"].update(rows=d["index"]["rows"] - 1), "index.rows 12 differs from the 13 samples"),
    (lambda d: d["index"].update(file="../index.parquet"), "index.file '../index.parquet' is not 'index.parquet'"),
    (lambda d: d["index"].update(bytes=-1), "index.bytes -1 is not a byte count"),
    (lambda d: d.update(index=[]), "index is not an object"),
])
def test_schema_2_manifest_needs_a_valid_index_record(dataset, edit, message):
    _edit_manifest(dataset, edit)
    with pytest.raises(FormatError, match=message.replace("(", r"\(").replace(".", r"\.")):
        open_dataset(dataset)
    assert message in verify_dataset(dataset)[0]


def test_schema_1_datasets_without_index_are_still_read(dataset):
    _downgrade_to_schema_1(dataset)
    m = open_dataset(dataset)
    assert (m.schema_version, m.index) == (1, None) and verify_dataset(dataset) == []
    assert [f.file for f in m.files] == [e.file for e in m.entries]
    with pytest.raises(FormatError, match="lists no index.parquet"):
        read_index(dataset)
    # An index.parquet the manifest does not list is refused.
    (dataset / INDEX).write_bytes(b"PAR1")
    assert verify_dataset(dataset) == [f"{dataset.absolute() / INDEX}: index.parquet not listed in manifest.json"]


# --------------------------------------------------------------------------------------------
# push / pull

@pytest.fixture(params=["dir", "memory"])
def location(request, tmp_path):
    if request.param == "dir":
        yield str(tmp_path / "shared")
    else:
        with memory_location("rss-index") as url:
            yield url


def test_index_round_trips_through_push_and_pull(dataset, location, tmp_path):
    push(dataset, location, progress=False)
    fs, root = sharing.open_location(location)
    remote = f"{root}/fpIdx01/{INDEX}"
    assert fs.cat_file(remote) == (dataset / INDEX).read_bytes()
    report = pull(location, fingerprint="fpIdx01", shards_dir=tmp_path / "mine", progress=False)
    got = tmp_path / "mine" / "ds"
    assert report.copied == len(open_dataset(dataset).entries) + 1 and verify_dataset(got) == []
    assert (got / INDEX).read_bytes() == (dataset / INDEX).read_bytes()
    assert read_index(got).equals(read_index(dataset))
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["ds"]


def _remote(url: str) -> Path:
    return Path(url) / "fpIdx01"


def test_pull_refuses_index_content_that_disagrees_with_the_shards(dataset, tmp_path):
    """Changed rows with the remote manifest's sha256 made to match: the copy arrives, verify
    refuses it, and nothing is left behind."""
    url = str(tmp_path / "shared")
    push(dataset, url, progress=False)
    rewrite_index(_remote(url), _column_edit("px40_Empty", lambda v: _move_one_pixel(v, -1)))
    dest = tmp_path / "mine" / "ds"
    with pytest.raises(FormatError, match="fails verify") as err:
        pull_if_available(url, "fpIdx01", dest, progress=False)
    assert "index.parquet: row 3 (train-00001-of-00002.h5 sample 0): px40_Empty" in str(err.value)
    assert not (tmp_path / "mine").exists() or list((tmp_path / "mine").iterdir()) == []


def test_pull_refuses_an_index_that_fails_its_checksum(dataset, tmp_path):
    url = str(tmp_path / "shared")
    push(dataset, url, progress=False)
    _flip_a_byte(_remote(url))
    dest = tmp_path / "mine" / "ds"
    with pytest.raises(FormatError, match="sha256") as err:
        pull(url, fingerprint="fpIdx01", dest=dest, progress=False)
    assert err.value.path == str(_remote(url) / INDEX) and "refused" in err.value.reason
    assert not dest.exists()
    partial = dest.with_name(".ds.pull-fpIdx01")
    assert not partial.exists()                       # a refused pull keeps nothing (issue 14 item 7)


def test_push_refuses_a_bad_local_index_and_a_remote_with_another(dataset, samples, tmp_path):
    url = str(tmp_path / "shared")
    rewrite_index(dataset, _column_edit("timestamp", lambda v: v.__setitem__(0, v[0] + 1)))
    with pytest.raises(FormatError, match="fails verify"):
        push(dataset, url, progress=False)
    assert not (_remote(url) / MANIFEST).exists()
    write(samples, dataset)                                    # the good dataset again
    push(dataset, url, progress=False)
    # Same shards, another index (e.g. other writer settings): not the same dataset.
    rewrite_index(_remote(url), lambda t: t)
    remote_index = json.loads((_remote(url) / MANIFEST).read_text())["index"]
    assert remote_index != open_dataset(dataset).index.to_dict()
    with pytest.raises(PipelineError, match="already holds a different dataset"):
        push(dataset, url, progress=False)


# --------------------------------------------------------------------------------------------
# python -m pipeline datasets --samples NAME

def _line(out: str, *cells: str) -> list[str]:
    """The split lines of the output whose first cells are ``cells``."""
    return [line.split() for line in out.splitlines() if line.split()[:len(cells)] == list(cells)]


def _utc(us: int) -> str:
    return datetime.fromtimestamp(us // 1_000_000, timezone.utc).strftime("%Y-%m-%d %H:%M:%S")


def test_datasets_samples_prints_the_summary(samples, dataset, capsys):
    assert cli_main(["datasets", "--shards", str(dataset.parent), "--samples", "ds"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"ds (fpIdx01) at {dataset.absolute()}: 13 samples, no truth")
    by_split = {s: [x for x in kept(samples) if str(x["split"]) == s] for s in ("train", "val", "test")}
    counts = {s: [near_counts(x["label"]) for x in xs] for s, xs in by_split.items()}
    for split, got in counts.items():
        assert _line(out, split, str(len(got))) and _line(out, split, str(len(got)))[0] == [split, str(len(got))]
        near = np.sum([n for n, _ in got], axis=0)
        far = np.sum([f for _, f in got], axis=0)
        assert _line(out, split, "<=40", "m")[0][3:] == [f"{100 * v / near.sum():.1f}" for v in near]
        assert _line(out, split, ">40", "m")[0][3:] == [f"{100 * v / far.sum():.1f}" for v in far]
        holding = [str(sum(n[c] > 0 for n, _ in got)) for c in range(7)]
        assert _line(out, split, str(len(got)), *holding), (split, holding, out)
    assert "samples holding each class within 40 m:" in out
    test_pedestrians = sum(n[3] > 0 for n, _ in counts["test"])
    assert 0 < test_pedestrians < len(counts["test"])            # the summary tells samples apart
    for seq in ("seq-a", "seq-b"):
        ts = sorted(int(x["timestamp"]) for x in kept(samples) if str(x["sequence"]) == seq)
        (row,) = _line(out, seq)
        assert row[1] == str(len(ts)) and " ".join(row[3:5]) == _utc(ts[0]) and " ".join(row[5:7]) == _utc(ts[-1])
        assert row[7] == f"{(ts[-1] - ts[0]) / 1e6:.3f}"
    # A folder path works too; a missing dataset or a schema-1 one is a one-line error.
    assert cli_main(["datasets", "--samples", str(dataset)]) == 0 and capsys.readouterr().out == out
    assert cli_main(["datasets", "--shards", str(dataset.parent), "--samples", "nothere"]) == 1
    assert "no manifest.json" in capsys.readouterr().err
    _downgrade_to_schema_1(dataset)
    assert cli_main(["datasets", "--samples", str(dataset)]) == 1
    assert "lists no index.parquet" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["datasets", "--samples", "ds", "--json"])
