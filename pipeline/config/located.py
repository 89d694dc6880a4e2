"""A config file read into plain values that remember where each key was set.

The file is parsed with ``yaml.compose`` (SafeLoader nodes) so every value keeps its line; a
``base:`` file is deep-merged under the file that extends it, and each key path remembers the
file that set it, so an error can say ``<file>:<line>: <key>: <what is wrong>``.
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path
from typing import Any

import yaml

from pipeline.errors import ConfigError

TOP_LEVEL = ("base", "dataset", "paths", "seed", "stages", "shards", "remote", "train", "segmenter")
BASE_KEY = "base"                    # a config file this one extends (deep-merged; this file wins)


class Located:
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

    def merge_over(self, base: "Located", base_doc: dict, doc: dict) -> dict:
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
    """``("stages", "fuse", "cameras", 0)`` -> ``stages.fuse.cameras[0]``."""
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "<top>"


def did_you_mean(key: str, choices) -> str:
    near = difflib.get_close_matches(key, list(choices), n=1)
    allowed = ", ".join(sorted(choices))
    return f" (did you mean {near[0]!r}?)" if near else f" (allowed: {allowed})"


def got(value: Any) -> str:
    """A value as an error message shows it."""
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    if value is None:
        return "null"
    return repr(value)


def read_doc(file: str, chain: tuple[str, ...] = ()) -> tuple[Located, dict]:
    """Parse ``file`` (and the ``base`` files it extends, deep-merged under it) into a plain
    mapping and a ``Located`` that knows the file and line of every key."""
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
    loc = Located(file)
    doc = loc.build(node, ()) if node is not None else {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{file}:1: expected a mapping of sections ({', '.join(TOP_LEVEL)}), got {got(doc)}")
    for key in doc:
        if key not in TOP_LEVEL:
            raise loc.error((key,), f"unknown section{did_you_mean(key, TOP_LEVEL)}", key_line=True)
    if BASE_KEY not in doc:
        return loc, doc
    ref = doc.pop(BASE_KEY)
    if not isinstance(ref, str) or not ref:
        raise loc.error((BASE_KEY,), f"expected the path of a config file to extend, got {got(ref)}")
    base_file = ref if Path(ref).expanduser().is_absolute() else os.path.normpath(
        os.path.join(os.path.dirname(file), ref))
    base_file = os.path.expanduser(base_file)
    me = str(Path(file).resolve())
    if str(Path(base_file).resolve()) in chain + (me,):
        raise loc.error((BASE_KEY,), f"{ref} extends itself (base chain: "
                                     f"{' -> '.join(chain + (me, str(Path(base_file).resolve())))})")
    if not Path(base_file).is_file():
        raise loc.error((BASE_KEY,), f"base config not found: {base_file}")
    base_loc, base_doc = read_doc(base_file, chain + (me,))
    return loc, loc.merge_over(base_loc, base_doc, doc)
