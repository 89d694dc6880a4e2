"""The command lines of sharing: ``python -m pipeline push | pull | datasets``.

They read paths.shards, dataset.name and remote.url from stages.yaml (through pipeline.config,
or plain YAML where that does not import) unless flags give them, call pipeline.sharing, and print one line (or a table) of what happened.
``datasets`` lists local or shared datasets; its ``--samples NAME`` summarises one dataset's
index.parquet.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline import sample_index
from pipeline.config import load_config
from pipeline.errors import ConfigError, FormatError
from pipeline.sharing import TransferReport, list_local, list_remote, pull, push
from pipeline.shards import SPLITS, DatasetManifest, is_safe_name, open_dataset, read_index


# --------------------------------------------------------------------------------------------
# Listing

def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def config_summary(manifest: DatasetManifest) -> str:
    """One line naming the settings that most change a dataset: those of its config that are
    present (else the config itself, cut to 80 characters), and the grid the shards hold (the manifest's, so a preset such as
    ``stack.preset: paper`` shows the grid it chose, not the raw resolution_m / width_px)."""
    config, parts = manifest.config, []
    seqs = _get(config, "dataset", "sequences")
    if isinstance(seqs, list):
        parts.append("seq=" + ",".join(Path(str(s)).name for s in seqs))
    for label, keys in (("seed", ("seed",)), ("segment", ("stages", "segment", "backend")),
                        ("resolve", ("stages", "accumulate", "resolve")),
                        ("unlabelled", ("stages", "accumulate", "unlabelled"))):
        v = _get(config, *keys)
        if v is not None:
            parts.append(f"{label}={v}")
    before, after = _get(config, "stages", "accumulate", "window_before_s"), _get(config, "stages", "accumulate", "window_after_s")
    if before is not None or after is not None:
        parts.append(f"window={before}s/{after}s")
    if not parts:
        text = json.dumps(config, sort_keys=True, separators=(",", ":"))
        parts.append(text if len(text) <= 80 else text[:77] + "...")
    return " ".join(parts + [f"grid={manifest.width_px}px@{manifest.resolution_m}m"])


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def format_datasets_table(found: list[tuple[str, DatasetManifest | FormatError]]) -> str:
    """The ``datasets`` table: one row a dataset (a broken manifest is a row saying why)."""
    head = ("fingerprint", "name", "created", "train", "val", "test", "size", "config")
    rows = [head]
    for where, m in found:
        if isinstance(m, FormatError):
            rows.append((Path(where).name[:12], "?", "?", "", "", "", "", f"BROKEN: {m}"))
        else:
            rows.append((m.fingerprint[:12], m.name, m.created, *(str(m.splits[s]) for s in SPLITS),
                         _size(m.total_bytes), config_summary(m)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head) - 1)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[-1] for r in rows)


def samples_summary(dataset_dir: str | os.PathLike) -> str:
    """What ``datasets --samples`` prints: samples per split, class pixel shares within 40 m and
    beyond, samples holding each class within 40 m and each sequence's time span, all from the
    dataset's index.parquet (checked against the manifest's sha256 first)."""
    manifest = open_dataset(dataset_dir)
    table = read_index(dataset_dir)
    head = (f"{manifest.name} ({manifest.fingerprint[:12]}) at {manifest.root}: {table.num_rows} samples, "
            f"{'with' if manifest.has_truth else 'no'} truth")
    return "\n".join([head, ""] + sample_index.summary_lines(table))


# --------------------------------------------------------------------------------------------
# Command lines

@dataclass
class _Settings:
    shards_dir: Path
    dataset_dir: Path
    remote_url: str | None


def _settings(config_path: Path) -> _Settings:
    """paths.shards, the dataset folder and remote.url from stages.yaml, read and checked by
    pipeline.config like every other command's."""
    cfg = load_config(config_path, check_paths=False)
    return _Settings(Path(cfg.shards_dir), Path(cfg.dataset_dir), cfg.remote.url)


def _need_url(url: str | None, flag: str, config: Path) -> str:
    if not url:
        raise ConfigError(f"{config}: remote.url is not set; pass {flag} URL or set remote.url in stages.yaml")
    return url


def _transfer_parser(verb: str, description: str, url_flag: str, url_help: str) -> argparse.ArgumentParser:
    """The arguments push and pull share: --config, the shared location's flag, --no-progress."""
    ap = argparse.ArgumentParser(prog=f"python -m pipeline {verb}", description=description)
    ap.add_argument("--config", type=Path, default=Path("stages.yaml"))
    ap.add_argument(url_flag, dest="url", help=url_help)
    ap.add_argument("--no-progress", action="store_true")
    return ap


def _transferred(verb: str, r: TransferReport, where: str, last: str) -> str:
    """The line push and pull print: what moved where."""
    return (f"{verb} {r.name} ({r.fingerprint[:12]}) {where} {r.location}: {r.copied} files copied, "
            f"{r.skipped} already there, {last}")


def push_main(argv: list[str]) -> int:
    """``python -m pipeline push``: copy a dataset to the shared location."""
    ap = _transfer_parser("push", "Copy a dataset (shards + manifest) to <url>/<fingerprint>/; resumable, the "
                          "dataset appears only when complete.", "--to",
                          "shared location: a directory or fsspec URL (default remote.url)")
    ap.add_argument("--dataset", type=Path, help="dataset folder (default <paths.shards>/<dataset.name>)")
    args = ap.parse_args(argv)
    settings = _settings(args.config) if args.url is None or args.dataset is None else None
    url = args.url or _need_url(settings.remote_url if settings else None, "--to", args.config)
    dataset = args.dataset or settings.dataset_dir
    r = push(dataset, url, progress=not args.no_progress)
    print(_transferred("pushed", r, "to", _size(r.bytes)))
    return 0


def pull_main(argv: list[str]) -> int:
    """``python -m pipeline pull``: copy a dataset from the shared location, verified."""
    ap = _transfer_parser("pull", "Copy a dataset from the shared location into <paths.shards>/<name>, checking "
                          "every checksum before it is used.", "--from", "shared location (default remote.url)")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--fingerprint", help="the dataset's fingerprint")
    which.add_argument("--name", help="the newest dataset of this name (default dataset.name)")
    ap.add_argument("--into", type=Path, help="folder of datasets (default paths.shards)")
    args = ap.parse_args(argv)
    need_config = args.url is None or args.into is None or (args.fingerprint is None and args.name is None)
    settings = _settings(args.config) if need_config else None
    url = args.url or _need_url(settings.remote_url if settings else None, "--from", args.config)
    name = args.name if args.fingerprint is not None or args.name else settings.dataset_dir.name
    into = args.into or settings.shards_dir
    r = pull(url, fingerprint=args.fingerprint, name=None if args.fingerprint else name, shards_dir=into,
             progress=not args.no_progress)
    print(_transferred("pulled", r, "into", "verified"))
    return 0


def datasets_main(argv: list[str]) -> int:
    """``python -m pipeline datasets``: the datasets here (or at the shared location)."""
    ap = argparse.ArgumentParser(prog="python -m pipeline datasets", description="List datasets: fingerprint, name, "
                                 "created, samples per split, size and the config that made them.")
    ap.add_argument("--config", type=Path, default=Path("stages.yaml"))
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--remote", nargs="?", const="", default=None, metavar="URL",
                       help="list the shared location (remote.url, or the URL given) instead of paths.shards")
    where.add_argument("--samples", metavar="NAME", help="summarise the samples of one local dataset from its "
                       "index.parquet (NAME under paths.shards, or a folder path with a /)")
    ap.add_argument("--shards", type=Path, help="folder of local datasets (default paths.shards)")
    ap.add_argument("--json", action="store_true", help="full manifests (with the whole config) as JSON")
    args = ap.parse_args(argv)
    if args.samples is not None:
        if args.json:
            ap.error("--samples prints a text summary; it takes no --json")
        print(samples_summary(_samples_dir(args.samples, args.shards, args.config)))
        return 0
    if args.remote is not None:
        url = args.remote or _need_url(_settings(args.config).remote_url, "--remote", args.config)
        found = list_remote(url)
    else:
        found = list_local(args.shards or _settings(args.config).shards_dir)
    if args.json:
        out = []
        for where, m in found:
            if isinstance(m, FormatError):
                out.append({"location": where, "error": str(m)})
            else:
                out.append({"location": where, "fingerprint": m.fingerprint, "name": m.name, "created": m.created,
                            "splits": m.splits, "bytes": m.total_bytes, "config": m.config})
        print(json.dumps(out, indent=2))
    elif not found:
        print("no datasets")
    else:
        print(format_datasets_table(found))
    return 0


def _samples_dir(name: str, shards: Path | None, config: Path) -> Path:
    """The dataset folder of ``--samples NAME``: a plain name lies under ``--shards`` (default
    paths.shards); a name with a separator (``./ds``, ``/data/ds``) is the folder itself."""
    if not is_safe_name(name):
        return Path(name)
    return (shards or _settings(config).shards_dir) / name
