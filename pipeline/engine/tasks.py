"""What runs on a worker: one item of one stage, written atomically. Tasks take paths and
keys and return small dicts (never arrays); they never raise for a failing item."""

from __future__ import annotations

import asyncio
import importlib
import json
import os
import stat
import sys
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from pipeline.engine.fingerprint import file_digest
from pipeline.errors import PipelineError
from pipeline.stage_api import Item, RunContext

TMP_PREFIX = ".tmp-"
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
_pinned = False


@dataclass(frozen=True)
class StageSpec:
    """What every task of one stage shares (one graph node, sent to each worker once)."""

    stage: str
    module: str
    params: Any                      # the stage's Params instance
    work: str
    exts: Mapping[str, str]          # stage -> OUTPUT_EXT, for upstream_output
    seed: int
    stage_params: Mapping[str, Any]  # stage name -> validated Params (RunContext.stage_params)
    calibration: Mapping[str, str]
    pin_threads: bool = True
    token: str = field(default_factory=lambda: uuid.uuid4().hex, compare=False)

    def __dask_tokenize__(self) -> str:
        """What dask hashes for this spec when it names the graph: a token of its own. Hashing
        the fields (every stage's params) in each of the ~220 tasks that embed the spec took
        ``client.get`` 1.5-2.3 s before the first task could start."""
        return self.token


@dataclass(frozen=True)
class ItemTask:
    """One item (an opaque object, so the graph never mistakes its strings for keys)."""

    item: Item
    rel_output: str

    def __dask_tokenize__(self) -> tuple[str, str]:
        """The item's key and output (unique in a graph) instead of its inputs and meta."""
        return self.item.key, self.rel_output


@dataclass(frozen=True)
class Finished:
    """Results of upstream items that ended in an earlier chunk without their output (failed
    or skipped; an opaque object, so the graph never mistakes its strings for keys)."""

    results: tuple[dict, ...] = ()

    def __dask_tokenize__(self) -> tuple:
        return tuple((r["stage"], r["key"], r["status"]) for r in self.results)


def pin_threads() -> None:
    """One thread per worker process: BLAS pools via env, OpenCV, and torch if already imported."""
    global _pinned
    for k, v in THREAD_ENV.items():
        os.environ.setdefault(k, v)
    if "torch" in sys.modules:
        try:
            sys.modules["torch"].set_num_threads(1)
        except Exception:
            pass
    if _pinned:
        return
    try:
        import cv2
        cv2.setNumThreads(0)
    except Exception:
        pass
    _pinned = True


def import_quietly(modules: list[str]) -> None:
    """Import ``modules`` (threads pinned first); an import that fails is left for the first
    task that needs the module, which then reports the error as an item failure."""
    pin_threads()
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception:
            pass


async def warm_imports(modules: list[str]) -> None:
    """On a worker (``client.run(..., wait=False)``): import the stage modules while the client
    still plans, in a thread so the worker takes tasks meanwhile, instead of in each stage's
    first task (up to ~0.9 s a worker on the default drive, on the critical path)."""
    await asyncio.get_running_loop().run_in_executor(None, import_quietly, list(modules))


_calibration_of: dict[str, dict[str, Path]] = {}


def _calibration(spec: StageSpec) -> dict[str, Path]:
    """The spec's calibration dirs as Paths, made once per spec in a worker (not per item:
    a dataset of many drives has one entry each)."""
    cal = _calibration_of.get(spec.token)
    if cal is None:
        cal = _calibration_of[spec.token] = {k: Path(v) for k, v in spec.calibration.items()}
    return cal


def one_line(err: BaseException, item: Item) -> str:
    """The exception message on one line, naming an input file if the message does not."""
    msg = " ".join(str(err).split()) or type(err).__name__
    if not isinstance(err, PipelineError):
        msg = f"{type(err).__name__}: {msg}"
    if item.inputs and not any(p in msg or os.path.basename(p) in msg for p in item.inputs):
        more = f" (+{len(item.inputs) - 1} more)" if len(item.inputs) > 1 else ""
        msg += f" [input: {item.inputs[0]}{more}]"
    return msg[:1000]


def _json_default(value: Any) -> Any:
    """numpy scalars / arrays of a few values -> python values; anything else is an error."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"run returned a value that is not JSON-able: {value!r:.80}")


def run_item(spec: StageSpec, task: ItemTask, upstream: list[dict]) -> dict:
    """Run one item; return {stage, key, status, ...}. ``upstream`` = results of the items it
    depends on that ran in this graph (cached ones are not in the graph)."""
    item = task.item
    base = {"stage": spec.stage, "key": item.key}
    bad = [u for u in upstream if u.get("status") != "done"]
    if bad:
        u = bad[0]
        return base | {"status": "skipped", "error": f"upstream failed: {u['stage']}/{u['key']}",
                       "duration_s": 0.0}
    if spec.pin_threads:
        pin_threads()
    work = Path(spec.work)
    final = os.path.join(spec.work, task.rel_output)
    parent, name = os.path.split(final)
    if not os.path.isdir(parent):           # one stat an item, not mkdir's two and an exception
        os.makedirs(parent, exist_ok=True)
    tmp = Path(parent, f"{TMP_PREFIX}{uuid.uuid4().hex}-{name}")   # same dir: os.replace is atomic

    def upstream_output(stage: str, key: str) -> Path:
        seq, _, sub = key.partition("/")
        return work / seq / stage / f"{sub}{spec.exts[stage]}"

    ctx = RunContext(output_path=tmp, seed=spec.seed, upstream_output=upstream_output,
                     calibration=_calibration(spec), stage_params=spec.stage_params)
    t0 = time.perf_counter()
    try:
        module = importlib.import_module(spec.module)
        info = module.run(item, spec.params, ctx)
        info = {} if info is None else info
        if not isinstance(info, dict):
            raise TypeError(f"{spec.module}.run returned {type(info).__name__}, expected a dict")
        info = json.loads(json.dumps(info, default=_json_default))
        try:
            st = os.stat(tmp)
        except FileNotFoundError:
            st = None
        if st is None or not stat.S_ISREG(st.st_mode):
            raise RuntimeError(f"{spec.module}.run wrote no output at ctx.output_path ({tmp.name})")
        digest = file_digest(tmp)
        size = st.st_size
        os.replace(tmp, final)
    except Exception as err:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        return base | {"status": "failed", "error": one_line(err, item), "traceback": traceback.format_exc(),
                       "duration_s": round(time.perf_counter() - t0, 6)}
    return base | {"status": "done", "blake2b": digest, "bytes": size, "info": info,
                   "duration_s": round(time.perf_counter() - t0, 6)}


def run_batch(spec: StageSpec, tasks: list[ItemTask], upstream: list[list[dict]],
              finished: Finished = Finished()) -> list[dict]:
    """One graph task: a few items of one stage in a row (``--batch``; usually one). ``upstream``
    = the result lists of the tasks holding the items they depend on; ``finished``: those of
    upstream items that failed in an earlier chunk."""
    results = {(r["stage"], r["key"]): r for batch in upstream for r in batch}
    results.update(((r["stage"], r["key"]), r) for r in finished.results)
    return [run_item(spec, t, [results[d] for d in t.item.deps if d in results]) for t in tasks]


def clean_stale_tmp(work: Path) -> int:
    """Remove ``.tmp-*`` files under ``work`` left by a killed run; returns how many."""
    n = 0
    if not Path(work).is_dir():
        return 0
    for dirpath, _, files in os.walk(work):
        for name in files:
            if name.startswith(TMP_PREFIX):
                try:
                    os.unlink(os.path.join(dirpath, name))
                    n += 1
                except FileNotFoundError:
                    pass
    return n
