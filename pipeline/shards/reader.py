"""Reading shards: whole (``read_shard``), their attributes, or one sample at a time (``ShardReader``).

Every shard is checked by ``format.check_layout`` (schema version, datasets, truth) before its
data is read; problems are ``FormatError``s naming the file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from pipeline.errors import FormatError
from pipeline.shards.format import check_layout


def open_h5(path: Path | str) -> h5py.File:
    """Open a shard for reading; FormatError naming it when it is missing or not HDF5."""
    try:
        return h5py.File(path, "r")
    except FileNotFoundError:
        raise FormatError(path, "shard does not exist") from None
    except OSError as err:
        raise FormatError(path, f"not a readable HDF5 shard: {err}") from None


def read_shard(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All arrays of one shard: radar (K,3,H,W), label (K,H,W), timestamp (K,), pose (K,4,4),
    sequence (K,) str, and truth (K,H,W) when the shard holds it."""
    with open_h5(path) as f:
        has_truth = check_layout(f, path)
        try:
            names = ("radar", "label", "timestamp", "pose") + (("truth",) if has_truth else ())
            out = {k: f[k][()] for k in names}
            out["sequence"] = np.array(f["sequence"].asstr()[()], dtype=str)
        except (OSError, TypeError, ValueError) as err:
            raise FormatError(path, f"shard data is unreadable: {err}") from None
    return out


def read_shard_attrs(path: str | os.PathLike) -> dict[str, Any]:
    """The shard's file attributes as plain Python values."""
    with open_h5(path) as f:
        return attrs_dict(f)


def attrs_dict(f: h5py.File) -> dict[str, Any]:
    """An open shard's file attributes as plain Python values (lists, ints, floats, str)."""
    out: dict[str, Any] = {}
    for k, v in f.attrs.items():
        if isinstance(v, np.ndarray):
            v = [x.decode() if isinstance(x, bytes) else str(x) if v.dtype.kind in "OSU" else x.item() for x in v]
        elif isinstance(v, np.generic):
            v = v.item()
        elif isinstance(v, bytes):
            v = v.decode()
        out[k] = v
    return out


class ShardReader:
    """Lazy per-sample access to one shard: ``len(r)``, ``r[i]`` -> dict of one sample (with
    ``truth`` when the shard holds it, see ``has_truth``).

    The HDF5 file opens on first use (so a reader can be built in one process and used in a
    DataLoader worker: pickling drops the open handle). Use as a context manager or ``close()``.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._f: h5py.File | None = None
        self._small: dict[str, np.ndarray] | None = None
        self._has_truth = False

    def _file(self) -> h5py.File:
        if self._f is None:
            f = open_h5(self.path)
            try:
                self._has_truth = check_layout(f, self.path)
                self._small = {"timestamp": f["timestamp"][()], "pose": f["pose"][()],
                               "sequence": np.array(f["sequence"].asstr()[()], dtype=str)}
            except BaseException:
                f.close()
                raise
            self._f = f
        return self._f

    @property
    def attrs(self) -> dict[str, Any]:
        return attrs_dict(self._file())

    @property
    def has_truth(self) -> bool:
        """Whether samples carry ``truth`` (opens the file)."""
        self._file()
        return self._has_truth

    def __len__(self) -> int:
        return int(self._file()["radar"].shape[0])

    def __getitem__(self, i: int) -> dict[str, Any]:
        f = self._file()
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: sample {i} out of range (shard holds {n})")
        i %= n
        assert self._small is not None
        out = {"radar": f["radar"][i], "label": f["label"][i], "timestamp": self._small["timestamp"][i],
               "pose": self._small["pose"][i], "sequence": str(self._small["sequence"][i])}
        if self._has_truth:
            out["truth"] = f["truth"][i]
        return out

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
            self._small = None

    def __enter__(self) -> "ShardReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"])

