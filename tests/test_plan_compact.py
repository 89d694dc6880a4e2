"""Planning's compact per-item state (issue 16): the prepared PortablePaths rewrites exactly as
the plain recursive rewrite did, compact_items shares equal values without changing any value
or type, and PlannedItem derives its output path and parts from compact fields."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from pipeline.engine.fingerprint import PortablePaths, canonical_json, item_parts, portable_paths
from pipeline.engine.plan import PART_NAMES, PlannedItem, compact_items
from pipeline.stage_api import Item


def reference_portable(value, roots):
    """The rewrite as it was before PortablePaths (one recursive function per value)."""
    ordered = sorted(roots, key=lambda r: len(r[0]), reverse=True)

    def fix(v):
        if isinstance(v, str):
            for prefix, token in ordered:
                if v == prefix:
                    return token
                if v.startswith(prefix.rstrip(os.sep) + os.sep):
                    return token + "/" + Path(v[len(prefix.rstrip(os.sep)) + 1:]).as_posix()
            return v
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [fix(x) for x in v]
        return v

    return fix(value)


class Tagged(str):
    pass


VALUES = [
    {"sequence": "/a/proj/data/raw/seq1", "calibration": "/a/proj/data/raw", "n": 3, "x": 1.5, "b": True,
     "none": None, "files": ["/a/proj/data/raw/seq1/radar/1.png", "/a/projX/y", "radar", 7, -0.0, float("nan")],
     "nested": {"deep": [("/a/proj/cfg//x/./y.txt", "rel/path"), ["/a/proj"]]}, "tagged": Tagged("/a/proj/t")},
    ["/", "//a/proj/z", "/a/proj/", "seq1/radar", ""],
    "/a/proj/data/raw/seq1",
    12,
]
ROOTS = [
    [("/a/proj", "@config"), ("/a/proj/data/raw/seq1", "@seq/seq1"), ("/a/proj/data/raw", "@calib/seq1")],
    [("/a/proj", "@config"), ("/a/proj", "@seq/twice")],      # equal prefixes: the first listed wins
    [("relative/root", "@rel"), ("/a/proj", "@config")],      # not every root absolute
    [("/", "@root")],
    [],
]


def test_portable_paths_equals_the_plain_rewrite():
    for roots in ROOTS:
        prepared = PortablePaths(roots)
        for value in VALUES:
            want = reference_portable(value, roots)
            for got in (portable_paths(value, roots), prepared(value), prepared(value)):   # memo: same again
                assert canonical_json(got) == canonical_json(want), (roots, value)
                assert json.dumps(got) == json.dumps(want)


def test_compact_items_shares_equal_values_and_keeps_values_and_types():
    def make(i):
        return Item(key=f"s/radar/{i}", inputs=(f"/d/s/radar/{i}.png",),
                    deps=tuple(("fuse", f"s/velodyne_left/{t}") for t in range(i, i + 5)),
                    meta={"sequence": "/d/s", "timestamp": 10 ** 15 + i, "scan_timestamps": [10 ** 15 + t for t in
                          range(i, i + 5)], "scan_lidars": ["velodyne_" + "left" for _ in range(5)],
                          "flags": (True, 1, 1.0, -0.0), "periods": {"velodyne_left": 49800}, "np": np.int64(3)})

    items = [make(i) for i in range(4)]
    shared = {int: {}, str: {}}
    out = compact_items(items, shared)
    for a, b in zip(items, out):
        assert a == b
        assert repr([b.key, b.inputs, b.deps, dict(b.meta)]) == repr([a.key, a.inputs, a.deps, dict(a.meta)])
        assert [type(v) for v in a.meta.values()] == [type(v) for v in b.meta.values()]
        assert [type(v) for v in a.meta["flags"]] == [type(v) for v in b.meta["flags"]]
    # one object per equal value across items
    assert out[0].deps[1] is out[1].deps[0]
    assert out[0].meta["scan_timestamps"][1] is out[1].meta["scan_timestamps"][0]
    assert out[0].meta["scan_lidars"][0] is out[3].meta["scan_lidars"][4]
    assert out[0].meta["sequence"] is out[2].meta["sequence"]
    # a second stage's items share with the first's (the table is kept across stages)
    later = compact_items([Item(key="s/stack/1", deps=(("fuse", "s/velodyne_left/2"),))], shared)
    assert later[0].deps[0] is out[0].deps[2]


def test_planned_item_derives_output_and_parts():
    parts = item_parts(stage="fuse", key="s/velodyne_left/7", params_json="{}", code="c", input_digests=["d"],
                       upstream=[("segment", "s/mono_left/1", "f")], meta={"a": 1}, seed=0)
    assert tuple(parts) == PART_NAMES
    assert item_parts(stage="fuse", key="k", params_json="{}", code="c", input_digests=[], upstream=[],
                      meta={"a": 1}, seed=0, meta_json=canonical_json({"a": 1}))["meta"] == parts["meta"]
    work = Path("/w")
    pi = PlannedItem(stage="fuse", item=Item(key="s/velodyne_left/7"), work=work, ext=".npz",
                     part_values=tuple(parts.values()), fingerprint="fp")
    assert pi.output == Path("/w/s/fuse/velodyne_left/7.npz")
    assert pi.rel_output == "s/fuse/velodyne_left/7.npz"
    assert pi.parts == parts and pi.key == "s/velodyne_left/7"
    assert not hasattr(pi, "__dict__")      # slots: no per-item dict
