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
import importlib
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
class DatasetSection:
    name: str
    sequences: list[Path]
    calibration: Optional[Path] = None
    poses: Literal["ins", "vo", "radar_odometry"] = "ins"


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


TOP_LEVEL = ("dataset", "paths", "seed", "stages", "shards", "remote", "train")
REQUIRED_TOP = ("dataset", "stages")


# --------------------------------------------------------------------------- parsing
class _Located:
    """Plain python values built from yaml nodes, with the line of every key path."""

    def __init__(self, file: str):
        self.file = file
        self.lines: dict[tuple, int] = {}
        self._constructor = yaml.constructor.SafeConstructor()

    def build(self, node: yaml.Node, path: tuple) -> Any:
        self.lines.setdefault(path, node.start_mark.line + 1)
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

    def error(self, path: tuple, msg: str, *, line: int | None = None, key_line: bool = False) -> ConfigError:
        return ConfigError(f"{self.file}:{line or self.line(path, key_line)}: {dotted(path)}: {msg}")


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
        self.base_dir = base_dir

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
                return float(value)
            raise bad()
        if hint is str:
            if isinstance(value, str):
                return value
            raise bad()
        if hint is Path:
            if isinstance(value, str) and value:
                p = Path(value).expanduser()
                return p if p.is_absolute() else (self.base_dir / p).resolve()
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
    try:
        text = path.read_text()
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
    base_dir = path.resolve().parent
    chk = _Checker(loc, base_dir)

    for key in doc:
        if key not in TOP_LEVEL:
            raise loc.error((key,), f"unknown section{did_you_mean(key, TOP_LEVEL)}", key_line=True)
    for key in REQUIRED_TOP:
        if key not in doc:
            raise ConfigError(f"{file}:1: missing section {key!r}")

    dataset = chk.dataclass(doc["dataset"], DatasetSection, ("dataset",))
    if not dataset.name or "/" in dataset.name or dataset.name in (".", ".."):
        raise loc.error(("dataset", "name"), f"expected a plain directory name, got {dataset.name!r}")
    if not dataset.sequences:
        raise loc.error(("dataset", "sequences"), "expected at least one sequence directory")
    names = [s.name for s in dataset.sequences]
    for i, s in enumerate(dataset.sequences):
        if names.count(s.name) > 1:
            raise loc.error(("dataset", "sequences", i), f"two sequences share the name {s.name!r}")
        if check_paths and not s.is_dir():
            raise loc.error(("dataset", "sequences", i),
                            f"sequence not found: {s} (run `make simulate` or fix dataset.sequences)")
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
        remote = dataclasses.replace(remote, url=str(p if p.is_absolute() else (base_dir / p).resolve()))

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

    raw = {
        "dataset": to_plain(dataset),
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
                  _modules=modules, _lines=lines)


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
