"""Streaming the shards (pipeline/README.md "Shards") into training batches.

``ShardDataset`` is an ``IterableDataset`` over one split of a shard dataset. The manifest
and the shards' layout are read and checked by the shard-format module (``pipeline.shards.format``:
``open_dataset``, ``check_layout``); the samples are read here with h5py:

- the split's shards are shuffled (seeded by ``(seed, epoch)``) and dealt round-robin to the
  consumers = ranks (``torch.distributed`` when initialised) x DataLoader workers, so each
  sample appears exactly once per epoch across them; fewer shards than consumers is a
  ``ValueError`` (a consumer without a shard would otherwise starve a rank);
- h5py files are opened inside the worker's ``__iter__`` (never before the fork);
- reads are contiguous: ``block_samples`` samples at a time (default: the whole shard), then a
  seeded permutation within the block (so with shards no bigger than a block this is a full
  in-shard permutation; larger shards are shuffled block by block);
- training flips: horizontal and vertical, 50% each, the same for radar, label (and truth),
  drawn from ``(seed, epoch, shard file, sample index)`` so an epoch is reproducible on any
  worker count.

Yields ``(radar float32 (3, H, W) in [0, 1], label int64 (H, W), 255 = ignore)``; with
``with_truth=True`` (evaluation on a dataset whose manifest says ``has_truth``: synthetic
drives) ``(radar, label, truth int64 (H, W))``, truth being the simulator's visible radar truth
(255 = hidden, never scored). Call ``set_epoch(e)`` before each epoch (with non-persistent
workers, the default, each epoch's workers see the new epoch).

``rows`` restricts the split to some samples (``{shard file: [row, ...]}``, e.g. the first n
drives: ``drive_rows``, chosen from index.parquet without opening a shard). Shards without a
chosen row are left out; within a shard the chosen rows keep the flips and block order they
have unrestricted, and a selection of every row gives exactly the unrestricted stream.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from pipeline.errors import FormatError
from pipeline.seeding import rng_for
from pipeline.sample_index import INDEX_FILE, pixel_sums
from pipeline.shards.format import (
    MANIFEST, DatasetManifest, ShardEntry, check_layout, open_dataset, read_index, sha256_of,
)


class ShardError(FormatError):
    """A FormatError raised while reading a shard, in a form that survives a DataLoader worker:
    torch re-raises a worker's exception as ``type(msg)`` with its whole traceback as ``msg``,
    which a plain FormatError(path, reason) cannot take (it would become a RuntimeError); this
    one keeps the last line, ``"<path>: <reason>"``."""

    def __init__(self, path: str | Path, reason: str | None = None):
        if reason is None:                          # rebuilt from a worker's traceback text
            lines = [ln for ln in str(path).strip().splitlines() if ln.strip()]
            last = lines[-1] if lines else str(path)
            head, sep, rest = last.partition("ShardError: ")
            path, _, reason = (rest if sep else last).partition(": ")
        super().__init__(path, reason)


def check_files(manifest: DatasetManifest, splits: Sequence[str]) -> None:
    """Every shard of ``splits`` exists with the manifest's size and sha256 (FormatError naming
    the first that does not): a corrupt shard fails before training, not in a worker mid-epoch."""
    hint = "rebuild it (make labels) or pull the dataset again; `python -m pipeline verify` lists every problem"
    for entry in manifest.entries:
        if entry.split not in splits:
            continue
        path = entry.path
        if not path.is_file():
            raise FormatError(path, f"missing (the manifest lists it); {hint}")
        size = path.stat().st_size
        if size != entry.bytes:
            raise FormatError(path, f"{size} bytes, the manifest says {entry.bytes} (truncated or replaced); {hint}")
        if sha256_of(path) != entry.sha256:
            raise FormatError(path, f"sha256 differs from the manifest's (corrupt or edited); {hint}")


def rank_and_world() -> tuple[int, int]:
    """(rank, world size) of torch.distributed, or (0, 1) when it is not initialised."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def flip_all(arrays: tuple[np.ndarray, ...], hflip: bool, vflip: bool) -> tuple[np.ndarray, ...]:
    """Flip images (..., H, W) together: h = left-right, v = up-down (views, no copies)."""
    if hflip:
        arrays = tuple(a[..., ::-1] for a in arrays)
    if vflip:
        arrays = tuple(a[..., ::-1, :] for a in arrays)
    return arrays


class ShardDataset(IterableDataset):
    """One split of a shard dataset as a stream of ``(radar, label)`` tensors.

    dataset_dir:   ``<paths.shards>/<dataset.name>`` (holds manifest.json and the .h5 files).
    split:         train | val | test.
    shuffle:       shuffle shard order and samples within blocks (by ``(seed, epoch)``).
    flips:         random horizontal/vertical flips (training only).
    block_samples: samples read at once per shard (None = the whole shard).
    with_truth:    also yield the truth (``(radar, label, truth)``); the dataset must have it.
    rows:          only these samples: ``{shard file: rows}`` (None = all; see ``drive_rows``).
    crop:          yield a random ``crop`` x ``crop`` window of each sample (None = whole samples);
                   the windows, like the flips, are a function of ``(seed, epoch, shard)``.
    """

    def __init__(self, dataset_dir: str | Path, split: str, *, seed: int = 0, shuffle: bool = True,
                 flips: bool = True, block_samples: int | None = None, with_truth: bool = False,
                 rows: Mapping[str, Sequence[int]] | None = None, crop: int | None = None):
        super().__init__()
        self.dir = Path(dataset_dir)
        self.split = split
        self.seed = int(seed)
        self.shuffle = shuffle
        self.flips = flips
        self.block_samples = block_samples
        self.epoch = 0
        self.manifest = open_dataset(self.dir)
        self.shards = sorted((e for e in self.manifest.entries if e.split == split), key=lambda e: e.file)
        self.rows: dict[str, np.ndarray] | None = None
        if rows is not None:
            self.rows = {}
            for shard in self.shards:
                chosen = np.unique(np.asarray(list(rows.get(shard.file, ())), dtype=np.int64))
                if chosen.size and (chosen[0] < 0 or chosen[-1] >= shard.samples):
                    raise FormatError(shard.path, f"rows {chosen.tolist()[:4]}... chosen, but the "
                                                  f"shard holds {shard.samples} samples")
                if chosen.size:
                    self.rows[shard.file] = chosen
            self.shards = [s for s in self.shards if s.file in self.rows]
        self.num_samples = sum(s.samples if self.rows is None else len(self.rows[s.file]) for s in self.shards)
        self.with_truth = with_truth
        self.crop = crop
        if with_truth and not self.manifest.has_truth:
            raise FormatError(self.dir / MANIFEST, "the dataset has no truth (has_truth is not true: a real "
                                                   "drive, a mix, or written before schema 2); it can only be "
                                                   "scored against its labels")

    def __len__(self) -> int:
        """Samples in the split (all ranks together)."""
        return self.num_samples

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def check_consumers(self, num_workers: int, world_size: int | None = None) -> None:
        """ValueError when there are fewer shards than workers x ranks (call before iterating)."""
        world = rank_and_world()[1] if world_size is None else world_size
        consumers = max(1, num_workers) * world
        if self.shards and len(self.shards) < consumers:
            raise ValueError(
                f"{self.dir}: split {self.split!r} has {len(self.shards)} shard(s) but "
                f"{max(1, num_workers)} DataLoader worker(s) x {world} rank(s) = {consumers} readers; "
                f"each reader needs at least one shard: lower num_workers or write smaller shards "
                f"(shards.samples_per_shard)")

    def epoch_order(self) -> list[ShardEntry]:
        """The shards in this epoch's order (the same on every rank and worker)."""
        if not self.shuffle:
            return list(self.shards)
        perm = rng_for(self.seed, "shard-order", self.split, str(self.epoch)).permutation(len(self.shards))
        return [self.shards[i] for i in perm]

    def my_shards(self) -> list[ShardEntry]:
        """The shards this rank's worker reads: every ``consumers``-th of the epoch's order."""
        rank, world = rank_and_world()
        info = get_worker_info()
        wid, nworkers = (info.id, info.num_workers) if info is not None else (0, 1)
        self.check_consumers(nworkers, world)
        consumer, consumers = rank * nworkers + wid, world * nworkers
        return self.epoch_order()[consumer::consumers]

    def __iter__(self) -> Iterator[tuple[torch.Tensor, ...]]:
        for shard in self.my_shards():
            try:
                for radar, *images in self.iter_shard(shard):
                    yield (torch.from_numpy(radar.astype(np.float32) / np.float32(255.0)),
                           *(torch.from_numpy(im.astype(np.int64)) for im in images))
            except ShardError:
                raise
            except FormatError as err:              # one that a DataLoader worker passes on intact
                raise ShardError(err.path, err.reason) from None

    def iter_shard(self, shard: ShardEntry) -> Iterator[tuple[np.ndarray, ...]]:
        """uint8 (radar (3, H, W), label (H, W)[, truth (H, W)]) of one shard, permuted and
        flipped together."""
        path = shard.path
        keys = (str(self.epoch), shard.file)
        try:
            f = h5py.File(path, "r")
        except (OSError, ValueError) as e:
            raise FormatError(path, f"cannot open shard ({e})") from None
        with f:
            try:
                datasets = check_shard(f, path, shard.samples, self.with_truth)
            except (OSError, KeyError) as e:
                raise FormatError(path, f"cannot read the shard's datasets ({e}): the shard is corrupt") from None
            n = shard.samples
            flips = (rng_for(self.seed, "flips", *keys).random((n, 2)) < 0.5) if self.flips \
                else np.zeros((n, 2), bool)
            corners = None
            if self.crop:
                height, width = datasets[0].shape[-2:]
                if self.crop > min(height, width):
                    raise FormatError(path, f"samples are {height} x {width} px, smaller than train.crop_px = "
                                            f"{self.crop}: lower crop_px or set it to null (whole samples)")
                corners = rng_for(self.seed, "crops", *keys).integers(
                    0, (height - self.crop + 1, width - self.crop + 1), size=(n, 2))
            block = n if not self.block_samples else max(1, int(self.block_samples))
            starts = np.arange(0, n, block)
            if self.shuffle:
                starts = starts[rng_for(self.seed, "block-order", *keys).permutation(len(starts))]
            chosen = None if self.rows is None else self.rows[shard.file]
            for start in starts:
                stop = min(n, int(start) + block)
                order = np.arange(stop - start)
                if chosen is not None:                         # the chosen rows of this block only
                    order = chosen[(chosen >= start) & (chosen < stop)] - int(start)
                    if not order.size:
                        continue
                try:
                    blocks = [ds[start:stop] for ds in datasets]   # one contiguous read per block
                except (OSError, ValueError) as e:
                    raise FormatError(path, f"cannot read samples {start}..{stop - 1} ({e}): the shard is corrupt; "
                                            f"`python -m pipeline verify` checks it against the manifest") from None
                if self.shuffle:
                    order = order[rng_for(self.seed, "in-shard", *keys, str(start)).permutation(len(order))]
                for j in order:
                    i = int(start) + int(j)
                    flipped = flip_all(tuple(b[j] for b in blocks), bool(flips[i, 0]), bool(flips[i, 1]))
                    if corners is not None:
                        (r, c), k = corners[i], self.crop
                        flipped = tuple(a[..., r:r + k, c:c + k] for a in flipped)
                    yield tuple(np.ascontiguousarray(a) for a in flipped)


def check_shard(f: h5py.File, path: Path, samples: int, with_truth: bool = False
                ) -> tuple[h5py.Dataset, ...]:
    """The radar and label (and, ``with_truth``, truth) datasets of an open shard, after
    checking their shapes and dtypes and the shard's layout (``check_layout``)."""
    names = ("radar", "label") + (("truth",) if with_truth else ())
    for name in names:
        if name not in f:
            raise FormatError(path, f"no {name!r} dataset in shard")
    check_layout(f, path)
    radar = f["radar"]
    if radar.dtype != np.uint8 or radar.ndim != 4 or radar.shape[1] != 3:
        raise FormatError(path, f"'radar' must be uint8 (K, 3, H, W), got {radar.dtype} {radar.shape}")
    for name in names[1:]:
        images = f[name]
        if images.dtype != np.uint8 or images.shape != (radar.shape[0],) + radar.shape[2:]:
            raise FormatError(path, f"{name!r} must be uint8 (K, H, W) matching radar {radar.shape}, "
                                    f"got {images.dtype} {images.shape}")
    if radar.shape[0] != samples:
        raise FormatError(path, f"holds {radar.shape[0]} samples, manifest says {samples}")
    return tuple(f[name] for name in names)


@dataclass(frozen=True)
class DriveSelection:
    """The samples of the first n drives: ``rows[split][shard file]`` = rows, and the label
    pixels of each class over each split's chosen samples (index columns px40_* + pxfar_*)."""

    sequences: tuple[str, ...]
    rows: dict[str, dict[str, list[int]]]
    class_pixels: dict[str, np.ndarray]

    def samples(self, split: str) -> int:
        return sum(len(r) for r in self.rows.get(split, {}).values())


def drive_rows(dataset_dir: str | Path, drives: int) -> DriveSelection:
    """The first ``drives`` sequences of the dataset (sorted names, over every split) and their
    samples, from index.parquet (read checked against the manifest; no shard is opened). More
    drives than the dataset's sequences is a FormatError naming the index."""
    import pyarrow.compute as pc

    table = read_index(dataset_dir)
    names = sorted(set(table.column("sequence").to_pylist()))
    if drives > len(names):
        raise FormatError(Path(dataset_dir) / INDEX_FILE,
                          f"train.drives is {drives} but the dataset holds {len(names)} sequence(s): "
                          f"{', '.join(names[:8])}{' ...' if len(names) > 8 else ''}")
    chosen = table.filter(pc.is_in(table["sequence"], value_set=pa_strings(names[:drives])))
    rows: dict[str, dict[str, list[int]]] = {}
    for split, shard, row in zip(chosen.column("split").to_pylist(), chosen.column("shard").to_pylist(),
                                 chosen.column("row").to_pylist()):
        rows.setdefault(split, {}).setdefault(shard, []).append(int(row))
    pixels = {split: pixel_sums(chosen.filter(pc.equal(chosen["split"], split))) for split in rows}
    return DriveSelection(tuple(names[:drives]), rows, pixels)


def pa_strings(values: Sequence[str]):
    import pyarrow as pa

    return pa.array(list(values), type=pa.string())


def make_loader(dataset: ShardDataset, batch_size: int, num_workers: int, *,
                pin_memory: bool = False) -> torch.utils.data.DataLoader:
    """A DataLoader over ``dataset`` (checks shards >= workers x ranks first). Workers are not
    persistent, so each epoch's workers start from the dataset's current ``set_epoch``."""
    dataset.check_consumers(num_workers)
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, num_workers=num_workers,
                                       persistent_workers=False, pin_memory=pin_memory)
