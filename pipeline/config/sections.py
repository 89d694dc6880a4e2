"""The sections of stages.yaml other than ``stages`` and ``train``: their dataclasses (field
names, types and defaults) and the checks across their fields."""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional

from pipeline.config.checker import Checker
from pipeline.config.located import Located, did_you_mean, got


@dataclass(frozen=True)
class SimulateSection:
    """``dataset.simulate``: synthetic drives the run makes first where missing; drive ``s`` is
    ``<root>/seed-<s:03d>``, appended to ``dataset.sequences`` in seed order."""
    root: Path
    seeds: Any                          # [1, 2, ...] or {first: 1, count: 16}; -> tuple of ints
    seconds: Optional[float] = None     # null = the preset's
    preset: str = "default"

    def drive(self, seed: int) -> Path:
        return self.root / f"seed-{int(seed):03d}"


@dataclass(frozen=True)
class DatasetSection:
    name: str
    sequences: list[Path] = field(default_factory=list)
    calibration: Optional[Path] = None
    poses: Literal["ins", "vo", "radar_odometry"] = "ins"
    simulate: Any = None                # a SimulateSection or None (checked by check_dataset_section)


@dataclass(frozen=True)
class PathsSection:
    work: Path = Path("data/work")
    shards: Path = Path("data/shards")
    runs: Path = Path("data/runs")


@dataclass(frozen=True)
class ShardsSection:
    samples_per_shard: int = 16
    compression: Literal["gzip", "lzf"] = "gzip"
    compression_level: int = 1


@dataclass(frozen=True)
class RemoteSection:
    url: Optional[str] = None
    reuse: bool = True


def check_dataset_section(chk: Checker, loc: Located, body: Any, *, check_paths: bool) -> DatasetSection:
    """``dataset``: a plain name, at least one sequence (listed or simulated), unique sequence
    names, and (``check_paths``) the listed drives and the calibration directory exist."""
    dataset = chk.dataclass(body, DatasetSection, ("dataset",))
    if not dataset.name or "/" in dataset.name or dataset.name in (".", ".."):
        raise loc.error(("dataset", "name"), f"expected a plain directory name, got {dataset.name!r}")
    simulated: set[Path] = set()     # drives the run makes: not there yet is no error
    n_listed = len(dataset.sequences)
    if dataset.simulate is not None:
        sim = chk.dataclass(dataset.simulate, SimulateSection, ("dataset", "simulate"))
        sim = check_simulate(loc, sim)
        drives = [sim.drive(x) for x in sim.seeds]
        simulated = set(drives)
        listed = set(dataset.sequences)  # a resolved config read back lists its drives already
        dataset = dataclasses.replace(dataset, simulate=sim,
                                      sequences=list(dataset.sequences) + [d for d in drives if d not in listed])
    if not dataset.sequences:
        raise loc.error(("dataset", "sequences"), "expected at least one sequence directory "
                                                  "(or a dataset.simulate section)")
    names = [s.name for s in dataset.sequences]
    for i, s in enumerate(dataset.sequences):
        where = ("dataset", "sequences", i) if i < n_listed else ("dataset", "simulate", "root")
        if names.count(s.name) > 1:
            raise loc.error(where, f"two sequences share the name {s.name!r}")
        if check_paths and s not in simulated and not s.is_dir():
            raise loc.error(where, f"sequence not found: {s} (run `make simulate` or fix dataset.sequences)")
    if check_paths and dataset.calibration is not None and not dataset.calibration.is_dir():
        raise loc.error(("dataset", "calibration"), f"calibration directory not found: {dataset.calibration}")
    return dataset


def _seed_range(loc: Located, path: tuple, seeds: dict) -> tuple[int, ...]:
    """``{first: N, count: K}`` -> (N, ..., N + K - 1)."""
    for k in seeds:
        if k not in ("first", "count"):
            raise loc.error(path + (k,), f"unknown key{did_you_mean(k, ('first', 'count'))}", key_line=True)
    for k in ("first", "count"):
        v = seeds.get(k)
        if not isinstance(v, int) or isinstance(v, bool):
            raise loc.error(path + (k,) if k in seeds else path,
                            f"expected an integer {k}, got {got(v)}" if k in seeds else f"missing key {k!r}",
                            key_line=k not in seeds)
    if seeds["first"] < 0:
        raise loc.error(path + ("first",), f"seeds must be non-negative, got {seeds['first']}")
    if seeds["count"] < 1:
        raise loc.error(path + ("count",), f"must be at least 1, got {seeds['count']}")
    return tuple(range(seeds["first"], seeds["first"] + seeds["count"]))


def _seed_list(loc: Located, path: tuple, seeds: list) -> tuple[int, ...]:
    """``[3, 1, 2]`` -> (1, 2, 3): unique non-negative integers."""
    if not seeds:
        raise loc.error(path, "expected at least one seed")
    for i, v in enumerate(seeds):
        if not isinstance(v, int) or isinstance(v, bool):
            raise loc.error(path + (i,), f"expected a non-negative integer, got {got(v)}")
        if v < 0:
            raise loc.error(path + (i,), f"seeds must be non-negative, got {v}")
        if v in seeds[:i]:
            raise loc.error(path + (i,), f"seed {v} is listed twice")
    return tuple(sorted(seeds))


def check_simulate(loc: Located, sim: SimulateSection) -> SimulateSection:
    """``dataset.simulate`` checked: seeds -> a tuple of unique non-negative ints, seconds > 0,
    a known preset."""
    path = ("dataset", "simulate")
    if isinstance(sim.seeds, dict):
        seeds = _seed_range(loc, path + ("seeds",), sim.seeds)
    elif isinstance(sim.seeds, list):
        seeds = _seed_list(loc, path + ("seeds",), sim.seeds)
    else:
        raise loc.error(path + ("seeds",), f"expected a list of seeds or {{first: N, count: K}}, got {got(sim.seeds)}")
    if sim.seconds is not None and not sim.seconds > 0:
        raise loc.error(path + ("seconds",), f"must be > 0, got {sim.seconds:g}")
    from pipeline.sim.drive import PRESETS, resolve_args   # only for configs that simulate
    if sim.preset not in PRESETS:
        near = difflib.get_close_matches(sim.preset, list(PRESETS), n=1)
        raise loc.error(path + ("preset",), f"expected one of {' | '.join(PRESETS)}, got {sim.preset!r}"
                                            + (f" (did you mean {near[0]!r}?)" if near else ""))
    try:
        resolve_args(sim.preset, sim.seconds, 1)
    except ValueError as err:                      # e.g. too short for two radar scans
        raise loc.error(path + ("seconds",), str(err)) from None
    return dataclasses.replace(sim, seeds=seeds)


def check_shards(chk: Checker, loc: Located, body: Any) -> ShardsSection:
    shards = chk.dataclass(body, ShardsSection, ("shards",))
    if shards.samples_per_shard < 1:
        raise loc.error(("shards", "samples_per_shard"), f"must be at least 1, got {shards.samples_per_shard}")
    if shards.compression == "gzip" and not 0 <= shards.compression_level <= 9:
        raise loc.error(("shards", "compression_level"),
                        f"gzip level must be 0..9, got {shards.compression_level}")
    return shards


def check_remote(chk: Checker, loc: Located, body: Any) -> RemoteSection:
    """``remote``: a URL stays as it is, a local directory resolves against the config file."""
    remote = chk.dataclass(body, RemoteSection, ("remote",))
    if remote.url is not None and "://" not in remote.url:
        p = Path(remote.url).expanduser()
        remote = dataclasses.replace(remote, url=str(p if p.is_absolute() else (loc.dir_of(("remote", "url")) / p).resolve()))
    return remote
