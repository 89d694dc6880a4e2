"""stages.yaml -> a validated ``Config``. Every error names the file, the line and the key.

The file is parsed with ``yaml.compose`` (SafeLoader nodes) so each value keeps its line.
Sections are checked against small dataclasses (field names + type hints); each stage's
params against its module's ``Params`` dataclass (and its optional ``validate(params)``);
``train`` against ``model.config.TrainConfig`` when that module imports. Relative paths
resolve against the config file's directory. This module imports neither torch nor dask.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import importlib
import os
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml

from pipeline.errors import ConfigError

STAGE_MODULE_KEY = "module"          # reserved key in a stage's mapping: the module to import
REQUIRED_STAGE_ATTRS = ("OUTPUT_EXT", "UPSTREAM", "Params", "plan", "run")


# --------------------------------------------------------------------------- sections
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
    simulate: Any = None                # a SimulateSection or None (checked by load_config)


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


TOP_LEVEL = ("base", "dataset", "paths", "seed", "stages", "shards", "remote", "train")
REQUIRED_TOP = ("dataset", "stages")
BASE_KEY = "base"                    # a config file this one extends (deep-merged; this file wins)
_LOCATED = re.compile(r"^[^\n]*:\d+: ")   # "<file>:<line>: ...": a message that names its place


# --------------------------------------------------------------------------- parsing
class _Located:
    """Plain python values built from yaml nodes, with the line of every key path."""

    def __init__(self, file: str):
        self.file = file
        self.lines: dict[tuple, int] = {}
        self.files: dict[tuple, str] = {}   # key path -> the file that set it (``base`` merges)
        self._constructor = yaml.constructor.SafeConstructor()

    def build(self, node: yaml.Node, path: tuple) -> Any:
        self.lines.setdefault(path, node.start_mark.line + 1)
        self.files.setdefault(path, self.file)
        if isinstance(node, yaml.MappingNode):
            out: dict = {}
            for key_node, value_node in node.value:
                key = self._constructor.construct_object(key_node, deep=True)
                if not isinstance(key, (str, int, float, bool)) or isinstance(key, bool):
                    raise self.error(path, f"keys must be strings, got {key!r}",
                                     line=key_node.start_mark.line + 1)
                key = str(key)
                if key in out:
                    raise self.error(path + (key,), "duplicate key", line=key_node.start_mark.line + 1)
                # a block collection starts on the line after its key: point at the key
                on = key_node if isinstance(value_node, (yaml.MappingNode, yaml.SequenceNode)) else value_node
                self.lines[path + (key,)] = on.start_mark.line + 1
                self.lines[("__key__",) + path + (key,)] = key_node.start_mark.line + 1
                self.files[path + (key,)] = self.file
                out[key] = self.build(value_node, path + (key,))
            return out
        if isinstance(node, yaml.SequenceNode):
            return [self.build(v, path + (i,)) for i, v in enumerate(node.value)]
        return self._constructor.construct_object(node, deep=True)

    def line(self, path: tuple, key_line: bool = False) -> int:
        """Line of ``path`` (or its closest ancestor that has one)."""
        p = tuple(path)
        while p:
            if key_line and ("__key__",) + p in self.lines:
                return self.lines[("__key__",) + p]
            if p in self.lines:
                return self.lines[p]
            p = p[:-1]
        return self.lines.get((), 1)

    def file_of(self, path: tuple) -> str:
        """The file that set ``path`` (or its closest ancestor): this one unless a ``base`` gave it."""
        p = tuple(path)
        while p and p not in self.files:
            p = p[:-1]
        return self.files.get(p, self.file)

    def dir_of(self, path: tuple) -> Path:
        """Relative paths resolve against the directory of the file that set them."""
        return Path(self.file_of(path)).resolve().parent

    def error(self, path: tuple, msg: str, *, line: int | None = None, key_line: bool = False) -> ConfigError:
        return ConfigError(f"{self.file_of(path)}:{line or self.line(path, key_line)}: {dotted(path)}: {msg}")

    def merge_over(self, base: "_Located", base_doc: dict, doc: dict) -> dict:
        """``doc`` deep-merged over ``base_doc`` (mappings merge key by key, anything else in
        ``doc`` replaces); lines and files follow the value that won."""
        merged = _deep_merge(base_doc, doc, (), replaced := [])
        lines, files = dict(base.lines), dict(base.files)
        for p in replaced:   # a base value this file replaced: forget the base's lines below it
            n = len(p)
            lines = {k: v for k, v in lines.items()
                     if not (k[:n] == p or (k[:1] == ("__key__",) and k[1:n + 1] == p))}
            files = {k: v for k, v in files.items() if k[:n] != p}
        lines.update({k: v for k, v in self.lines.items() if k != ()})
        files.update({k: v for k, v in self.files.items() if k != ()})
        lines[()] = self.lines.get((), 1)
        files[()] = self.file
        self.lines, self.files = lines, files
        return merged


def _deep_merge(base: Any, over: Any, path: tuple, replaced: list) -> Any:
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = _deep_merge(base[k], v, path + (k,), replaced) if k in base else v
        return out
    replaced.append(path)
    return over


def dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "<top>"


# --------------------------------------------------------------------------- type checks
def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    if hint is Path:
        return "a path (string)"
    if origin is Literal:
        return "one of " + " | ".join(str(a) for a in typing.get_args(hint))
    if origin in (Union, types.UnionType):
        args = typing.get_args(hint)
        parts = [_describe(a) for a in args if a is not type(None)]
        return " or ".join(parts) + (" or null" if type(None) in args else "")
    if origin in (list, tuple) or hint in (list, tuple):
        args = typing.get_args(hint)
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})"
        return "a list" + (f" of {_describe(args[0])}" if args else "")
    if origin is dict or hint is dict:
        return "a mapping"
    return getattr(hint, "__name__", str(hint))


def _got(value: Any) -> str:
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    if value is None:
        return "null"
    return repr(value)


class _Checker:
    def __init__(self, loc: _Located, base_dir: Path):
        self.loc = loc
        self.base_dir = base_dir   # the config file's directory (defaults resolve against it)

    def value(self, value: Any, hint: Any, path: tuple) -> Any:
        """``value`` converted to ``hint`` (int -> float, list -> tuple, str -> resolved Path)."""
        origin = typing.get_origin(hint)
        args = typing.get_args(hint)
        bad = lambda: self.loc.error(path, f"expected {_describe(hint)}, got {_got(value)}")  # noqa: E731
        if hint is Any or hint is object:
            return value
        if hint is type(None):
            if value is None:
                return None
            raise bad()
        if origin in (Union, types.UnionType):
            if value is None and type(None) in args:
                return None
            for a in args:
                if a is type(None):
                    continue
                try:
                    return self.value(value, a, path)
                except ConfigError:
                    continue
            raise bad()
        if origin is Literal:
            if value in args and not (isinstance(value, bool) and not any(isinstance(a, bool) for a in args)):
                return value
            near = difflib.get_close_matches(str(value), [str(a) for a in args], n=1)
            hint_txt = f" (did you mean {near[0]!r}?)" if near else ""
            raise self.loc.error(path, f"expected {_describe(hint)}, got {_got(value)}{hint_txt}")
        if hint is bool:
            if isinstance(value, bool):
                return value
            raise bad()
        if hint is int:
            if isinstance(value, int) and not isinstance(value, bool):
                return value
            raise bad()
        if hint is float:
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                if value != value:                      # .nan: never a setting
                    raise self.loc.error(path, "expected a number, got .nan")
                return float(value)
            raise bad()
        if hint is str:
            if isinstance(value, str):
                return value
            raise bad()
        if hint is Path:
            if isinstance(value, str) and value:
                p = Path(value).expanduser()
                return p if p.is_absolute() else (self.loc.dir_of(path) / p).resolve()
            raise bad()
        if origin in (list, tuple) or hint in (list, tuple):
            if not isinstance(value, list):
                raise bad()
            if origin is tuple and args and args[-1] is not Ellipsis:
                if len(value) != len(args):
                    raise self.loc.error(path, f"expected {_describe(hint)}, got {len(value)} values")
                return tuple(self.value(v, a, path + (i,)) for i, (v, a) in enumerate(zip(value, args)))
            item = args[0] if args else Any
            out = [self.value(v, item, path + (i,)) for i, v in enumerate(value)]
            return tuple(out) if (origin is tuple or hint is tuple) else out
        if origin is dict or hint is dict:
            if not isinstance(value, dict):
                raise bad()
            kt, vt = args if args else (Any, Any)
            return {self.value(k, kt, path): self.value(v, vt, path + (k,)) for k, v in value.items()}
        if dataclasses.is_dataclass(hint):
            return self.dataclass(value, hint, path)
        if isinstance(hint, type):
            if isinstance(value, hint):
                return value
            raise bad()
        return value

    def dataclass(self, value: Any, cls: type, path: tuple, *, ignore: tuple[str, ...] = ()) -> Any:
        """An instance of dataclass ``cls`` from mapping ``value``: unknown keys, missing required
        keys and wrong types are errors naming the line."""
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise self.loc.error(path, f"expected a mapping, got {_got(value)}")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
        for key in value:
            if key in ignore:
                continue
            if key not in fields:
                raise self.loc.error(path + (key,), f"unknown key{did_you_mean(key, fields)}", key_line=True)
        kwargs = {}
        for name, f in fields.items():
            if name in value:
                kwargs[name] = self.value(value[name], hints.get(name, Any), path + (name,))
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise self.loc.error(path, f"missing key {name!r}", key_line=True)
            elif isinstance(f.default, Path) and not f.default.is_absolute():
                kwargs[name] = (self.base_dir / f.default).resolve()
        try:
            return cls(**kwargs)
        except (ValueError, TypeError) as err:  # a __post_init__ check
            raise _stage_value_error(self.loc, path, str(err), cls) from None


def did_you_mean(key: str, choices) -> str:
    near = difflib.get_close_matches(key, list(choices), n=1)
    allowed = ", ".join(sorted(choices))
    return f" (did you mean {near[0]!r}?)" if near else f" (allowed: {allowed})"


def to_plain(value: Any) -> Any:
    """Dataclasses, tuples and Paths -> JSON-able dicts, lists and strings."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


# --------------------------------------------------------------------------- config
@dataclass
class Config:
    """A validated stages.yaml. ``raw`` is the resolved plain dict (absolute paths, defaults
    filled in), what stages and the dataset manifest see."""

    path: Path
    raw: dict[str, Any]
    dataset: DatasetSection
    paths: PathsSection
    seed: int
    shards: ShardsSection
    remote: RemoteSection
    train: Any
    stage_names: list[str]
    _params: dict[str, Any] = field(repr=False, default_factory=dict)
    _modules: dict[str, str] = field(repr=False, default_factory=dict)
    _lines: dict[tuple, int] = field(repr=False, default_factory=dict)
    _files: dict[tuple, str] = field(repr=False, default_factory=dict)

    def stage_params(self, name: str) -> Any:
        """The stage's validated ``Params`` instance."""
        self._known(name)
        return self._params[name]

    def stage_module_name(self, name: str) -> str:
        self._known(name)
        return self._modules[name]

    def stage_module(self, name: str) -> types.ModuleType:
        """The imported stage module."""
        return importlib.import_module(self.stage_module_name(name))

    def line_of(self, *path: str | int) -> int:
        """The line in the file where ``path`` (e.g. ``"stages", "fuse"``) is set (0 if unknown)."""
        p = tuple(path)
        while p and p not in self._lines:
            p = p[:-1]
        return self._lines.get(p, 0)

    def file_of(self, *path: str | int) -> str:
        """The config file that set ``path`` (this one unless a ``base`` gave it)."""
        p = tuple(path)
        while p and p not in self._files:
            p = p[:-1]
        return self._files.get(p, str(self.path))

    def located(self, err: Exception) -> ConfigError:
        """A stage's ``"stages.<stage>.<key>: ..."`` message (raised while planning) as a
        ConfigError naming the file and line of that key; anything else unchanged in text."""
        msg = str(err)
        head, sep, rest = msg.partition(":")
        parts = head.strip().split(".")
        if isinstance(err, ConfigError) and _LOCATED.match(msg):
            return err
        if sep and len(parts) >= 2 and parts[0] in ("stages", "dataset", "paths", "shards", "remote", "train"):
            path = tuple(parts)
            line = self.line_of(*path)
            if line:
                return ConfigError(f"{self.file_of(*path)}:{line}: {dotted(path)}:{rest}")
        return err if isinstance(err, ConfigError) else ConfigError(msg)

    @property
    def work_dir(self) -> Path:
        return self.paths.work

    @property
    def shards_dir(self) -> Path:
        return self.paths.shards

    @property
    def dataset_dir(self) -> Path:
        return self.paths.shards / self.dataset.name

    @property
    def sequences(self) -> list[Path]:
        return list(self.dataset.sequences)

    @property
    def simulated(self) -> list[tuple[int, Path]]:
        """(seed, drive directory) of every ``dataset.simulate`` drive, in seed order (they are
        in ``sequences`` too, after the listed ones)."""
        sim = self.dataset.simulate
        return [] if sim is None else [(int(s), sim.drive(s)) for s in sim.seeds]

    def drives_to_simulate(self) -> list[tuple[int, Path]]:
        """The ``simulated`` drives not there yet (a drive appears only once complete)."""
        return [(s, d) for s, d in self.simulated if not d.is_dir()]

    def without_sequences(self, drop) -> "Config":
        """This config with the sequences ``drop`` left out (``status`` of the drives there
        while others are still to simulate)."""
        drop = {Path(d) for d in drop}
        seqs = [s for s in self.dataset.sequences if s not in drop]
        raw = dict(self.raw)
        raw["dataset"] = dict(raw["dataset"], sequences=[str(s) for s in seqs])
        return dataclasses.replace(self, dataset=dataclasses.replace(self.dataset, sequences=seqs), raw=raw)

    def calibration(self) -> dict[str, Path]:
        """Sequence name -> directory holding extrinsics/ and models/."""
        return {s.name: (self.dataset.calibration or s.parent) for s in self.dataset.sequences}

    def _known(self, name: str) -> None:
        if name not in self._params:
            raise KeyError(f"no stage {name!r} in {self.path} (stages: {', '.join(self.stage_names)})")


def load_config(path: str | Path, *, check_paths: bool = True) -> Config:
    """Read and validate ``path``. ``check_paths=False`` skips the existence check of the
    sequence directories (``dag`` of a config whose drive is not simulated yet)."""
    path = Path(path)
    file = str(path)
    loc, doc = _read_doc(file, ())
    base_dir = path.resolve().parent
    chk = _Checker(loc, base_dir)

    for key in REQUIRED_TOP:
        if key not in doc:
            raise ConfigError(f"{file}:1: missing section {key!r}")

    dataset = chk.dataclass(doc["dataset"], DatasetSection, ("dataset",))
    if not dataset.name or "/" in dataset.name or dataset.name in (".", ".."):
        raise loc.error(("dataset", "name"), f"expected a plain directory name, got {dataset.name!r}")
    simulated: set[Path] = set()     # drives the run makes: not there yet is no error
    n_listed = len(dataset.sequences)
    if dataset.simulate is not None:
        sim = chk.dataclass(dataset.simulate, SimulateSection, ("dataset", "simulate"))
        sim = _simulate_section(loc, sim)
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

    paths = chk.dataclass(doc.get("paths"), PathsSection, ("paths",))
    seed = chk.value(doc.get("seed", 0), int, ("seed",))

    shards = chk.dataclass(doc.get("shards"), ShardsSection, ("shards",))
    if shards.samples_per_shard < 1:
        raise loc.error(("shards", "samples_per_shard"), f"must be at least 1, got {shards.samples_per_shard}")
    if shards.compression == "gzip" and not 0 <= shards.compression_level <= 9:
        raise loc.error(("shards", "compression_level"),
                        f"gzip level must be 0..9, got {shards.compression_level}")
    remote = chk.dataclass(doc.get("remote"), RemoteSection, ("remote",))
    if remote.url is not None and "://" not in remote.url:
        p = Path(remote.url).expanduser()
        remote = dataclasses.replace(remote, url=str(p if p.is_absolute() else (loc.dir_of(("remote", "url")) / p).resolve()))

    stages_doc = doc["stages"]
    if not isinstance(stages_doc, dict) or not stages_doc:
        raise loc.error(("stages",), "expected a mapping of stage name -> params (at least one stage)")
    params: dict[str, Any] = {}
    modules: dict[str, str] = {}
    raw_stages: dict[str, Any] = {}
    for name, body in stages_doc.items():
        spath = ("stages", name)
        body = {} if body is None else body
        if not isinstance(body, dict):
            raise loc.error(spath, f"expected a mapping of params, got {_got(body)}")
        mod_name = body.get(STAGE_MODULE_KEY, f"pipeline.stages.{name}")
        if not isinstance(mod_name, str):
            raise loc.error(spath + (STAGE_MODULE_KEY,), f"expected a module name, got {_got(mod_name)}")
        module = _import_stage(loc, spath, mod_name, name)
        for up in module.UPSTREAM:
            if up not in params:
                where = "is not in stages" if up not in stages_doc else "must come before it"
                raise loc.error(spath, f"upstream stage {up!r} (UPSTREAM of {mod_name}) {where}", key_line=True)
        p = chk.dataclass(body, module.Params, spath, ignore=(STAGE_MODULE_KEY,))
        validate = getattr(module, "validate", None)
        if callable(validate):
            try:
                validate(p)
            except ValueError as err:
                raise _stage_value_error(loc, spath, str(err), module.Params) from None
        params[name] = p
        modules[name] = mod_name
        raw_stages[name] = ({STAGE_MODULE_KEY: mod_name} if STAGE_MODULE_KEY in body else {}) | to_plain(p)

    train, train_raw = _train(loc, chk, doc.get("train"))

    raw_dataset = to_plain(dataset)
    if dataset.simulate is None:
        del raw_dataset["simulate"]
    raw = {
        "dataset": raw_dataset,
        "paths": to_plain(paths),
        "seed": seed,
        "stages": raw_stages,
        "shards": to_plain(shards),
        "remote": to_plain(remote),
        "train": train_raw,
    }
    lines = {k: v for k, v in loc.lines.items() if k[:1] != ("__key__",)}
    return Config(path=path.resolve(), raw=raw, dataset=dataset, paths=paths, seed=seed, shards=shards,
                  remote=remote, train=train, stage_names=list(params), _params=params,
                  _modules=modules, _lines=lines, _files=dict(loc.files))


def _read_doc(file: str, chain: tuple[str, ...]) -> tuple[_Located, dict]:
    """Parse ``file`` (and the ``base`` files it extends, deep-merged under it) into a plain
    mapping and a ``_Located`` that knows the file and line of every key."""
    try:
        text = Path(file).read_text()
    except OSError as err:
        raise ConfigError(f"{file}: cannot read config: {err.strerror or err}") from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = f"{mark.line + 1}:" if mark is not None else ""
        raise ConfigError(f"{file}:{line} invalid YAML: {getattr(err, 'problem', None) or err}") from None
    loc = _Located(file)
    doc = loc.build(node, ()) if node is not None else {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{file}:1: expected a mapping of sections ({', '.join(TOP_LEVEL)}), got {_got(doc)}")
    for key in doc:
        if key not in TOP_LEVEL:
            raise loc.error((key,), f"unknown section{did_you_mean(key, TOP_LEVEL)}", key_line=True)
    if BASE_KEY not in doc:
        return loc, doc
    ref = doc.pop(BASE_KEY)
    if not isinstance(ref, str) or not ref:
        raise loc.error((BASE_KEY,), f"expected the path of a config file to extend, got {_got(ref)}")
    base_file = ref if Path(ref).expanduser().is_absolute() else os.path.normpath(
        os.path.join(os.path.dirname(file), ref))
    base_file = os.path.expanduser(base_file)
    me = str(Path(file).resolve())
    if str(Path(base_file).resolve()) in chain + (me,):
        raise loc.error((BASE_KEY,), f"{ref} extends itself (base chain: "
                                     f"{' -> '.join(chain + (me, str(Path(base_file).resolve())))})")
    if not Path(base_file).is_file():
        raise loc.error((BASE_KEY,), f"base config not found: {base_file}")
    base_loc, base_doc = _read_doc(base_file, chain + (me,))
    return loc, loc.merge_over(base_loc, base_doc, doc)


def _simulate_section(loc: _Located, sim: SimulateSection) -> SimulateSection:
    """``dataset.simulate`` checked: seeds -> a tuple of unique non-negative ints, seconds > 0,
    a known preset."""
    path = ("dataset", "simulate")
    seeds = sim.seeds
    if isinstance(seeds, dict):
        for k in seeds:
            if k not in ("first", "count"):
                raise loc.error(path + ("seeds", k), f"unknown key{did_you_mean(k, ('first', 'count'))}",
                                key_line=True)
        for k in ("first", "count"):
            v = seeds.get(k)
            if not isinstance(v, int) or isinstance(v, bool):
                raise loc.error(path + ("seeds", k) if k in seeds else path + ("seeds",),
                                f"expected an integer {k}, got {_got(v)}" if k in seeds else f"missing key {k!r}",
                                key_line=k not in seeds)
        if seeds["first"] < 0:
            raise loc.error(path + ("seeds", "first"), f"seeds must be non-negative, got {seeds['first']}")
        if seeds["count"] < 1:
            raise loc.error(path + ("seeds", "count"), f"must be at least 1, got {seeds['count']}")
        seeds = tuple(range(seeds["first"], seeds["first"] + seeds["count"]))
    elif isinstance(seeds, list):
        if not seeds:
            raise loc.error(path + ("seeds",), "expected at least one seed")
        for i, v in enumerate(seeds):
            if not isinstance(v, int) or isinstance(v, bool):
                raise loc.error(path + ("seeds", i), f"expected a non-negative integer, got {_got(v)}")
            if v < 0:
                raise loc.error(path + ("seeds", i), f"seeds must be non-negative, got {v}")
            if v in seeds[:i]:
                raise loc.error(path + ("seeds", i), f"seed {v} is listed twice")
        seeds = tuple(sorted(seeds))
    else:
        raise loc.error(path + ("seeds",), f"expected a list of seeds or {{first: N, count: K}}, got {_got(seeds)}")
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


def _import_stage(loc: _Located, spath: tuple, mod_name: str, name: str) -> types.ModuleType:
    try:
        module = importlib.import_module(mod_name)
    except ModuleNotFoundError as err:
        if err.name and mod_name.startswith(err.name):
            raise loc.error(spath, f"stage module {mod_name!r} not found (set `module:` or add "
                                   f"pipeline/stages/{name}.py)", key_line=True) from None
        raise loc.error(spath, f"cannot import stage module {mod_name!r}: {err}", key_line=True) from None
    except Exception as err:  # a broken stage module: say which and why
        raise loc.error(spath, f"cannot import stage module {mod_name!r}: {type(err).__name__}: {err}",
                        key_line=True) from None
    missing = [a for a in REQUIRED_STAGE_ATTRS if not hasattr(module, a)]
    if missing or not dataclasses.is_dataclass(getattr(module, "Params", None)):
        raise loc.error(spath, f"{mod_name} is not a stage module (missing {', '.join(missing) or 'a Params dataclass'}; "
                               "see pipeline/stage_api.py)", key_line=True)
    return module


def _stage_value_error(loc: _Located, spath: tuple, msg: str, params_cls: type) -> ConfigError:
    """A stage's ``validate`` message -> ConfigError at the line of the field it names first."""
    names = {f.name for f in dataclasses.fields(params_cls)}
    prefix = ".".join(str(p) for p in spath) + "."
    if msg.startswith(prefix):          # "stages.<stage>.<key>: ..." (the plan-time wording)
        msg = msg[len(prefix):]
    head = msg.split(":", 1)[0].strip().split(".")[0].split()[0] if msg.strip() else ""
    if head in names:
        rest = msg.split(":", 1)[1].strip() if ":" in msg else msg
        return loc.error(spath + (head,), rest)
    for word in msg.replace(",", " ").replace(":", " ").split():
        if word in names:
            return loc.error(spath + (word,), msg)
    return loc.error(spath, msg, key_line=True)


def _train(loc: _Located, chk: _Checker, body: Any) -> tuple[Any, dict]:
    """``train`` against model.config.TrainConfig when importable, else a plain mapping."""
    path = ("train",)
    if body is None:
        body = {}
    if not isinstance(body, dict):
        raise loc.error(path, f"expected a mapping, got {_got(body)}")
    try:
        train_cls = importlib.import_module("model.config").TrainConfig
    except Exception:  # model/ not written yet, or broken: train stays a plain mapping
        return dict(body), dict(body)
    if not dataclasses.is_dataclass(train_cls):
        return dict(body), dict(body)
    value = chk.dataclass(body, train_cls, path)
    validate = getattr(value, "validate", None)
    if callable(validate):
        try:
            validate()
        except ValueError as err:
            raise _stage_value_error(loc, path, str(err), train_cls) from None
    return value, to_plain(value)


if __name__ == "__main__":  # python -m pipeline.config stages.yaml: check a config
    cfg = load_config(sys.argv[1] if len(sys.argv) > 1 else "stages.yaml", check_paths=False)
    print(f"{cfg.path}: ok ({', '.join(cfg.stage_names)})")
