"""The trainer's settings (stages.yaml ``train:``) as a torch-free dataclass, and a loader that
reads them from stages.yaml with command-line overrides.

Overrides are ``--key value`` or ``--key=value`` for any field of ``TrainConfig``, e.g.
``python -m model.train --config stages.yaml --epochs 2 --width 0.5``; values are parsed with
the field's type (``true``/``false`` for booleans, ``null``/``none`` for optional fields).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal, Optional

from pipeline.errors import ConfigError


@dataclass
class TrainConfig:
    """stages.yaml ``train:``. Only plain bool/int/float/str/Optional/Literal types, so the
    pipeline's config loader can validate the section against this class (``Optional[X]``, not
    ``X | None``: ``_coerce`` reads ``typing.Union``)."""

    run_name: str = "default"                # checkpoints/metrics under <paths.runs>/<run_name>/
    width: float = 0.25                      # channel multiplier; 1.0 = the paper's ~8M parameters
    epochs: int = 16
    batch_size: int = 4
    lr: float = 0.004                        # AdamW peak learning rate (cosine decay to 5% of it)
    weight_decay: float = 0.0001
    num_workers: int = 1                     # DataLoader workers (each reads whole shards)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = 0
    foreshortened_radius_m: float = 40.0     # evaluation also within this radius of the sensor
    # Additions beyond the first stages.yaml (all have defaults):
    amp: bool = True                         # autocast on CUDA (bf16 where supported, else fp16 + GradScaler)
    flips: bool = True                       # random horizontal/vertical flips of train samples
    empty_weight: float = 0.1                # the loss weight of Empty (the paper: 0.1)
    unlabelled_weight: float = 0.0           # >0: unlabelled (255) target pixels count as Empty with this
                                             # loss weight (0 = ignored, the paper)
    eval_figures: int = 4                    # scan/target/prediction panels written by evaluate
    threads: int = 1                         # torch CPU threads (0 = torch's default, all cores); fixed
                                             # so CPU runs are reproducible and survive a shared machine
    # For measurements (issue 12; model/learning_curve.py). The defaults train as before.
    target: Literal["labels", "truth"] = "labels"  # what the loss fits: the weak labels, or the shards'
                                             # visible truth (255 ignored either way; needs has_truth)
    input_scans: Optional[int] = None        # feed only the newest n channels (None = all): n = 1 is
                                             # the input of stack.scans: 1 on the same samples
    drives: Optional[int] = None             # train and val on the first n sequences only (sorted
                                             # names, from index.parquet); test is always whole
    max_steps: Optional[int] = None          # a fixed number of updates (overrides epochs; the last
                                             # epoch is cut short; the LR schedule spans max_steps)

    def validate(self) -> None:
        """ValueError ``"<field>: <what is wrong>"`` for an impossible value."""
        checks = [
            (self.width > 0, "width: must be > 0"), (self.epochs >= 1, "epochs: must be >= 1"),
            (self.batch_size >= 1, "batch_size: must be >= 1"), (self.lr > 0, "lr: must be > 0"),
            (self.weight_decay >= 0, "weight_decay: must be >= 0"),
            (self.num_workers >= 0, "num_workers: must be >= 0"),
            (self.foreshortened_radius_m > 0, "foreshortened_radius_m: must be > 0"),
            (self.eval_figures >= 0, "eval_figures: must be >= 0"),
            (self.threads >= 0, "threads: must be >= 0"),
            (self.empty_weight > 0, "empty_weight: must be > 0"),
            (self.unlabelled_weight >= 0 and math.isfinite(self.unlabelled_weight), "unlabelled_weight: must be >= 0"),
            (self.input_scans is None or self.input_scans >= 1, "input_scans: must be >= 1 (or null = all)"),
            (self.drives is None or self.drives >= 1, "drives: must be >= 1 (or null = all)"),
            (self.max_steps is None or self.max_steps >= 1, "max_steps: must be >= 1 (or null = epochs)"),
            (bool(self.run_name) and "/" not in self.run_name and self.run_name not in (".", ".."),
             "run_name: must be a plain folder name"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)


def _field_types() -> dict[str, Any]:
    hints = typing.get_type_hints(TrainConfig)
    return {f.name: hints[f.name] for f in fields(TrainConfig)}


def _coerce(key: str, value: Any, hint: Any, where: str) -> Any:
    """Convert ``value`` (a yaml value or a command-line string) to the field's type."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union:                       # Optional[X]
        if value is None or (isinstance(value, str) and value.lower() in ("null", "none")):
            return None
        hint = next(a for a in args if a is not type(None))
        return _coerce(key, value, hint, where)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: train.{key} must be one of {list(args)}, got {value!r}")
        return value
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: train.{key} must be true or false, got {value!r}")
    try:
        if hint is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        if hint is float:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if hint is str:
            if not isinstance(value, (str, int, float)) or isinstance(value, bool):
                raise ValueError
            return str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: train.{key} must be {hint.__name__}, got {value!r}") from None
    raise ConfigError(f"{where}: train.{key} has an unsupported type {hint}")


def parse_overrides(overrides: list[str], where: str = "command line") -> dict[str, str]:
    """``["--epochs", "2", "--width=0.5"]`` -> ``{"epochs": "2", "width": "0.5"}``."""
    out: dict[str, str] = {}
    names = {f.name for f in fields(TrainConfig)}
    i = 0
    while i < len(overrides):
        arg = overrides[i]
        if not arg.startswith("--"):
            raise ConfigError(f"{where}: expected --key value, got {arg!r}")
        key, eq, value = arg[2:].partition("=")
        if not eq:
            if i + 1 >= len(overrides):
                raise ConfigError(f"{where}: {arg} needs a value")
            value = overrides[i + 1]
            i += 1
        key = key.replace("-", "_")
        if key not in names:
            raise ConfigError(f"{where}: unknown training option --{key} (one of {sorted(names)})")
        out[key] = value
        i += 1
    return out


def make_train_config(section: dict[str, Any] | None, overrides: dict[str, Any] | None = None,
                      where: str = "stages.yaml") -> TrainConfig:
    """A validated ``TrainConfig`` from a yaml ``train:`` mapping plus overrides."""
    section = dict(section or {})
    types = _field_types()
    unknown = sorted(set(section) - set(types))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) train.{', train.'.join(unknown)}")
    values = {k: _coerce(k, v, types[k], where) for k, v in section.items()}
    for k, v in (overrides or {}).items():
        values[k] = _coerce(k, v, types[k], "command line")
    cfg = TrainConfig(**values)
    try:
        cfg.validate()
    except ValueError as e:
        raise ConfigError(f"{where}: train.{e}") from None
    return cfg


def _read_yaml(path: Path) -> dict[str, Any]:
    """Fallback reading of stages.yaml (``yaml.safe_load``) while pipeline.config is absent."""
    import yaml

    try:
        with open(path, encoding="utf-8") as f:
            raw = yaml.safe_load(f)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid yaml ({e})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return raw


def load_train_config(path: str | Path, overrides: list[str] | None = None
                      ) -> tuple[TrainConfig, Path, Path]:
    """Read stages.yaml -> (TrainConfig, dataset dir ``<paths.shards>/<dataset.name>``,
    runs dir ``<paths.runs>``). Relative paths are relative to the yaml file.

    Uses the pipeline's validating loader (``pipeline.config.load_config``, without checking
    that the raw drives exist: shards may have been pulled) where it exists."""
    path = Path(path)
    try:
        from pipeline.config import load_config  # type: ignore[import-not-found]
    except ImportError:
        load_config = None
    raw = dict(load_config(path, check_paths=False).raw) if load_config else _read_yaml(path)
    base = path.resolve().parent

    def get(section: str, key: str, default: Any = None) -> Any:
        sec = raw.get(section) or {}
        if not isinstance(sec, dict):
            raise ConfigError(f"{path}: {section} must be a mapping")
        return sec.get(key, default)

    name = get("dataset", "name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{path}: dataset.name must be a non-empty string")
    shards = base / str(get("paths", "shards", "data/shards"))
    runs = base / str(get("paths", "runs", "data/runs"))
    cfg = make_train_config(raw.get("train"), parse_overrides(overrides or []), where=str(path))
    return cfg, shards / name, runs


def config_dict(cfg: TrainConfig) -> dict[str, Any]:
    """Plain-dict form (for checkpoints and metrics)."""
    return dataclasses.asdict(cfg)


__all__ = ["TrainConfig", "load_train_config", "make_train_config", "parse_overrides",
           "config_dict"]
