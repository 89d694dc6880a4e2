"""The project's error types: every message names the file (or config key) and what is wrong."""

from __future__ import annotations

import sys
from os import PathLike
from typing import Callable


class PipelineError(Exception):
    """Base class for errors the pipeline reports to the user (no traceback needed)."""


class FormatError(PipelineError, ValueError):
    """A dataset file is missing, truncated or malformed.

    ``str(err)`` is ``"<path>: <what is wrong>"``; ``err.path`` and ``err.reason`` keep the parts.
    """

    def __init__(self, path: str | PathLike, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class PoseCoverageError(PipelineError, ValueError):
    """A pose was asked for at a time the pose chain does not cover."""


class ConfigError(PipelineError, ValueError):
    """stages.yaml is invalid; the message names the file, the line and the key."""


def run_verb(fn: Callable[[list[str]], int | None], argv: list[str]) -> int:
    """Every command line's one error policy: a PipelineError is one line and exit code 1,
    Ctrl-C is 130 (also used by ``python -m model.train`` / ``model.evaluate``)."""
    try:
        return int(fn(argv) or 0)
    except PipelineError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
