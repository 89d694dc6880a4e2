"""The ``train`` section and its command-line overrides, both checked against the trainer's
``model.config.TrainConfig`` (fields, defaults, ``validate``) by the one checker.

``model.config`` is torch-free and imports nothing of the pipeline, so reading it here makes no
circle; a model module that does not import is an error naming it, never a silent fallback.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import yaml

from pipeline.config.checker import Checker, CommandLine, Location, field_error
from pipeline.config.located import Located, did_you_mean, got
from pipeline.errors import ConfigError

if TYPE_CHECKING:
    from model.config import TrainConfig

TRAIN = ("train",)


def model_config_class(loc: Located, section: tuple, name: str) -> type:
    """``model.config.<name>`` (the dataclass of config ``section``); a model module that fails
    to import is a ConfigError naming the section."""
    try:
        import model.config as model_config
    except Exception as err:
        raise loc.error(section, f"cannot import model.config (the {section[0]} section's {name}): "
                                 f"{type(err).__name__}: {err}", key_line=True) from None
    return getattr(model_config, name)


def check_train(chk: Checker, loc: Located, body: Any) -> "TrainConfig":
    """``train`` (absent = every default) as a validated TrainConfig."""
    if body is None:
        body = {}
    if not isinstance(body, dict):
        raise loc.error(TRAIN, f"expected a mapping, got {got(body)}")
    return _validated(chk.dataclass(body, model_config_class(loc, TRAIN, "TrainConfig"), TRAIN), loc)


def _validated(train: "TrainConfig", loc: Location, section: tuple = TRAIN) -> "TrainConfig":
    try:
        train.validate()
    except ValueError as err:
        raise field_error(loc, section, str(err), type(train)) from None
    return train


def parse_overrides(args: Sequence[str], names: Sequence[str]) -> dict[str, str]:
    """``["--epochs", "2", "--width=0.5"]`` -> ``{"epochs": "2", "width": "0.5"}`` (``-`` in a
    key reads as ``_``); a key that is not in ``names`` is an error."""
    out: dict[str, str] = {}
    i = 0
    while i < len(args):
        arg = args[i]
        if not arg.startswith("--"):
            raise ConfigError(f"command line: expected --key value, got {arg!r}")
        key, eq, text = arg[2:].partition("=")
        if not eq:
            if i + 1 >= len(args):
                raise ConfigError(f"command line: {arg} needs a value")
            text = args[i + 1]
            i += 1
        key = key.replace("-", "_")
        if key not in names:
            raise ConfigError(f"command line: unknown training option --{key}{did_you_mean(key, names)}")
        out[key] = text
        i += 1
    return out


def with_overrides(train: "TrainConfig", args: Sequence[str], section: str = "train") -> "TrainConfig":
    """``train`` with the command-line overrides ``args`` (``--key value`` / ``--key=value``).

    Each value is read as YAML (``2``, ``0.5``, ``false``, ``null``), a string field's as the
    text itself, and checked against the field's type by the same checker as stages.yaml; an
    error names the key (``command line: train.epochs: expected an integer, got 'two'``).
    ``section`` names the config section the dataclass is (``segmenter`` for SegmenterConfig);
    a relative path given here resolves against the current directory."""
    cls = type(train)
    hints = typing.get_type_hints(cls)
    where = CommandLine()
    top = (section,)
    chk = Checker(where, base_dir=where.dir_of(top))
    values = {}
    for key, text in parse_overrides(args, [f.name for f in dataclasses.fields(cls)]).items():
        if hints[key] in (str, Path):
            value = text
        else:
            try:
                value = yaml.safe_load(text)
            except yaml.YAMLError:
                raise where.error(top + (key,), f"not a YAML value: {text!r}") from None
        values[key] = chk.value(value, hints[key], top + (key,))
    return _validated(dataclasses.replace(train, **values), where, top) if values else train
