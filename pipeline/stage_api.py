"""The contract between a stage module and the engine. Stages know nothing of Dask; the engine
knows nothing of radar. A stage module (``pipeline/stages/<name>.py`` or any importable module
named in stages.yaml) defines::

    NAME: str                     # "fuse"
    OUTPUT_EXT: str               # ".npz" / ".png": the extension of each item's one output
    UPSTREAM: tuple[str, ...]     # stages whose outputs its items read
    @dataclass(frozen=True)
    class Params: ...             # defaults + type hints; the engine fills it from stages.yaml
    def plan(ctx: PlanContext, params: Params) -> list[Item]
    def run(item: Item, params: Params, ctx: RunContext) -> dict

``plan`` is cheap (reads timestamps, never sensor data). ``run`` writes exactly one file, at
``ctx.output_path`` (a temporary name the engine renames into place once run returns), and
returns a small JSON-able dict (counts, the sample's split...) that the engine keeps in the
stage manifest. A failure is an exception whose message names the input file and the reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping


@dataclass(frozen=True)
class Item:
    """One unit of work of one stage.

    key:    ``"<sequence name>/<sub/path>"``, unique within the stage; the output goes to
            ``<work>/<sequence name>/<stage>/<sub/path><OUTPUT_EXT>``.
    inputs: raw input files (absolute paths) whose identity enters the fingerprint.
    deps:   ``(stage, key)`` of the upstream items whose outputs ``run`` reads.
    meta:   small JSON-able values ``run`` needs (sequence dir, timestamps, camera name...);
            part of the fingerprint.
    """

    key: str
    inputs: tuple[str, ...] = ()
    deps: tuple[tuple[str, str], ...] = ()
    meta: Mapping[str, Any] = field(default_factory=dict)

    @property
    def sequence(self) -> str:
        return self.key.split("/", 1)[0]


@dataclass
class PlanContext:
    """What ``plan`` may look at. Settings come only as validated Params: the stage's own as
    ``plan``'s argument, every stage's in ``stage_params`` (a value one stage owns, such as
    ``accumulate.lidar_stride``, is read by the others from there: one default, one check)."""

    sequences: list[Path]                    # sequence directories of the dataset
    calibration: dict[str, Path]             # sequence name -> dir holding extrinsics/ and models/
    poses: str                               # dataset.poses: the pose source of the pose chain
    seed: int                                # the global seed
    upstream: Mapping[str, list[Item]]       # items already planned for earlier stages
    stage_params: Mapping[str, Any] = field(default_factory=dict)  # stage name -> its validated Params


@dataclass
class RunContext:
    """What ``run`` may use (sent to the workers: small)."""

    output_path: Path                        # write the item's one output here (tmp name)
    seed: int                                # the global seed: rng_for(ctx.seed, NAME, item.key)
    upstream_output: Callable[[str, str], Path]  # (stage, key) -> final output path of that item
    calibration: Mapping[str, Path] = field(default_factory=dict)  # sequence name -> calibration dir
    stage_params: Mapping[str, Any] = field(default_factory=dict)  # stage name -> its validated Params
