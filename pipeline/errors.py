"""The project's error types: every message names the file (or config key) and what is wrong."""

from __future__ import annotations

from os import PathLike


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
