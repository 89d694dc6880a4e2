"""stages.yaml -> a validated ``Config``. Every error names the file, the line and the key.

The one owner of reading and checking the config: ``located`` reads the YAML keeping the line
of every key (and merges ``base:`` files), ``checker`` checks values against type hints,
``sections`` holds the dataset/paths/shards/remote sections, ``stage_params`` each stage's
``Params``, ``train`` the trainer's ``model.config.TrainConfig`` and its command-line
overrides, ``segmenter`` stage 1's DeepLab trainer's ``model.config.SegmenterConfig``. Relative paths resolve against the config file's directory. Imports neither torch
nor dask.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.config.checker import Checker, to_plain
from pipeline.config.located import dotted, read_doc
from pipeline.config.sections import (DatasetSection, PathsSection, RemoteSection, ShardsSection, check_dataset_section,
                                      check_remote, check_shards)
from pipeline.config.segmenter import check_segmenter
from pipeline.config.stage_params import check_stages
from pipeline.config.train import check_train, with_overrides
from pipeline.errors import ConfigError

if TYPE_CHECKING:
    from model.config import SegmenterConfig, TrainConfig

REQUIRED_TOP = ("dataset", "stages")
_LOCATED = re.compile(r"^[^\n]*:\d+: ")   # "<file>:<line>: ...": a message that names its place

__all__ = ["Config", "load_config", "to_plain", "with_overrides"]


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
    train: "TrainConfig"
    stage_names: list[str]
    _params: dict[str, Any] = field(repr=False, default_factory=dict)
    _modules: dict[str, str] = field(repr=False, default_factory=dict)
    _lines: dict[tuple, int] = field(repr=False, default_factory=dict)
    _files: dict[tuple, str] = field(repr=False, default_factory=dict)
    segmenter: "SegmenterConfig | None" = None

    def stage_params(self, name: str) -> Any:
        """The stage's validated ``Params`` instance."""
        self._known(name)
        return self._params[name]

    @property
    def params_by_stage(self) -> dict[str, Any]:
        """Stage name -> its validated ``Params``, in run order (what the engine hands every
        stage as ``ctx.stage_params``)."""
        return dict(self._params)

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
        sections = ("stages", "dataset", "paths", "shards", "remote", "train", "segmenter")
        if sep and len(parts) >= 2 and parts[0] in sections:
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
    loc, doc = read_doc(str(path))
    chk = Checker(loc, path.resolve().parent)
    for key in REQUIRED_TOP:
        if key not in doc:
            raise ConfigError(f"{path}:1: missing section {key!r}")
    dataset = check_dataset_section(chk, loc, doc["dataset"], check_paths=check_paths)
    paths = chk.dataclass(doc.get("paths"), PathsSection, ("paths",))
    seed = chk.value(doc.get("seed", 0), int, ("seed",))
    shards = check_shards(chk, loc, doc.get("shards"))
    remote = check_remote(chk, loc, doc.get("remote"))
    stages = check_stages(chk, loc, doc["stages"])
    train = check_train(chk, loc, doc.get("train"))
    segmenter = check_segmenter(chk, loc, doc.get("segmenter"), dataset=dataset,
                                segment=stages.params.get("segment"))

    raw_dataset = to_plain(dataset)
    if dataset.simulate is None:
        del raw_dataset["simulate"]
    raw = {"dataset": raw_dataset, "paths": to_plain(paths), "seed": seed, "stages": stages.raw,
           "shards": to_plain(shards), "remote": to_plain(remote), "train": to_plain(train),
           "segmenter": to_plain(segmenter)}
    lines = {k: v for k, v in loc.lines.items() if k[:1] != ("__key__",)}
    return Config(path=path.resolve(), raw=raw, dataset=dataset, paths=paths, seed=seed, shards=shards,
                  remote=remote, train=train, stage_names=list(stages.params), _params=stages.params,
                  _modules=stages.modules, _lines=lines, _files=dict(loc.files), segmenter=segmenter)
