"""The one checker: a plain value against a type hint, a mapping against a dataclass.

Every section of stages.yaml, every stage's ``Params`` and the trainer's ``TrainConfig`` are
checked here, and so are command-line overrides (``CommandLine`` stands in for the file), so
a value is accepted or refused by the same rules wherever it comes from.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from pathlib import Path
from typing import Any, Literal, Protocol, Union

from pipeline.config.located import did_you_mean, dotted, got
from pipeline.errors import ConfigError


class Location(Protocol):
    """Where values came from: names the place of a key path in an error."""

    def error(self, path: tuple, msg: str, *, line: int | None = None, key_line: bool = False) -> ConfigError: ...

    def dir_of(self, path: tuple) -> Path: ...


class CommandLine:
    """The ``Location`` of command-line overrides: errors say ``command line: <key>: ...``."""

    def error(self, path: tuple, msg: str, *, line: int | None = None, key_line: bool = False) -> ConfigError:
        return ConfigError(f"command line: {dotted(path)}: {msg}")

    def dir_of(self, path: tuple) -> Path:
        return Path.cwd()


def describe(hint: Any) -> str:
    """A type hint in words (``Optional[int]`` -> ``an integer or null``)."""
    origin = typing.get_origin(hint)
    words = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
             Path: "a path (string)"}
    if hint in words:
        return words[hint]
    if origin is Literal:
        return "one of " + " | ".join(str(a) for a in typing.get_args(hint))
    if origin in (Union, types.UnionType):
        args = typing.get_args(hint)
        parts = [describe(a) for a in args if a is not type(None)]
        return " or ".join(parts) + (" or null" if type(None) in args else "")
    if origin in (list, tuple) or hint in (list, tuple):
        args = typing.get_args(hint)
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} ({', '.join(describe(a) for a in args)})"
        return "a list" + (f" of {describe(args[0])}" if args else "")
    if origin is dict or hint is dict:
        return "a mapping"
    return getattr(hint, "__name__", str(hint))


class Checker:
    """Values checked and converted against type hints; errors name the key's place."""

    def __init__(self, loc: Location, base_dir: Path):
        self.loc = loc
        self.base_dir = base_dir   # the config file's directory (defaults resolve against it)

    def value(self, value: Any, hint: Any, path: tuple) -> Any:
        """``value`` converted to ``hint`` (int -> float, list -> tuple, str -> resolved Path)."""
        origin = typing.get_origin(hint)
        if hint is Any or hint is object:
            return value
        if origin in (Union, types.UnionType) or hint is type(None):
            return self._union(value, hint, path)
        if origin is Literal:
            return self._literal(value, hint, path)
        if hint in (bool, int, float, str, Path):
            return self._scalar(value, hint, path)
        if origin in (list, tuple) or hint in (list, tuple):
            return self._sequence(value, hint, path)
        if origin is dict or hint is dict:
            if not isinstance(value, dict):
                raise self._bad(value, hint, path)
            kt, vt = typing.get_args(hint) or (Any, Any)
            return {self.value(k, kt, path): self.value(v, vt, path + (k,)) for k, v in value.items()}
        if dataclasses.is_dataclass(hint):
            return self.dataclass(value, hint, path)
        if isinstance(hint, type) and not isinstance(value, hint):
            raise self._bad(value, hint, path)
        return value

    def _bad(self, value: Any, hint: Any, path: tuple) -> ConfigError:
        return self.loc.error(path, f"expected {describe(hint)}, got {got(value)}")

    def _union(self, value: Any, hint: Any, path: tuple) -> Any:
        args = typing.get_args(hint) if hint is not type(None) else (type(None),)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return self.value(value, a, path)
            except ConfigError:
                continue
        raise self._bad(value, hint, path)

    def _literal(self, value: Any, hint: Any, path: tuple) -> Any:
        args = typing.get_args(hint)
        if value in args and not (isinstance(value, bool) and not any(isinstance(a, bool) for a in args)):
            return value
        near = difflib.get_close_matches(str(value), [str(a) for a in args], n=1)
        hint_txt = f" (did you mean {near[0]!r}?)" if near else ""
        raise self.loc.error(path, f"expected {describe(hint)}, got {got(value)}{hint_txt}")

    def _scalar(self, value: Any, hint: type, path: tuple) -> Any:
        is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if hint is bool and isinstance(value, bool):
            return value
        if hint is int and is_number and isinstance(value, int):
            return value
        if hint is float and is_number:
            if value != value:                      # .nan: never a setting
                raise self.loc.error(path, "expected a number, got .nan")
            return float(value)
        if hint is str and isinstance(value, str):
            return value
        if hint is Path and isinstance(value, str) and value:
            p = Path(value).expanduser()
            return p if p.is_absolute() else (self.loc.dir_of(path) / p).resolve()
        raise self._bad(value, hint, path)

    def _sequence(self, value: Any, hint: Any, path: tuple) -> Any:
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if not isinstance(value, list):
            raise self._bad(value, hint, path)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise self.loc.error(path, f"expected {describe(hint)}, got {len(value)} values")
            return tuple(self.value(v, a, path + (i,)) for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [self.value(v, item, path + (i,)) for i, v in enumerate(value)]
        return tuple(out) if (origin is tuple or hint is tuple) else out

    def dataclass(self, value: Any, cls: type, path: tuple, *, ignore: tuple[str, ...] = ()) -> Any:
        """An instance of dataclass ``cls`` from mapping ``value``: unknown keys, missing required
        keys and wrong types are errors naming the line."""
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise self.loc.error(path, f"expected a mapping, got {got(value)}")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
        for key in value:
            if key not in ignore and key not in fields:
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
            raise field_error(self.loc, path, str(err), cls) from None


def field_error(loc: Location, spath: tuple, msg: str, params_cls: type) -> ConfigError:
    """A ``validate`` message (``"<field>: ..."``) -> ConfigError at the field it names first."""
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


_PLAIN = frozenset({int, float, bool, str, type(None)})


def to_plain(value: Any) -> Any:
    """Dataclasses, tuples and Paths -> JSON-able dicts, lists and strings. (Numbers and
    strings, most of what the engine passes here for every item's meta, return at once.)"""
    if type(value) in _PLAIN:
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [v if type(v) in _PLAIN else to_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value
