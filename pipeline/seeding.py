"""Seeded randomness per (global seed, item key): the same config gives the same output on any
number of workers, in any order."""

from __future__ import annotations

import hashlib

import numpy as np


def seed_for(seed: int, *keys: str) -> int:
    """A 64-bit seed derived from the global seed and any number of string keys."""
    h = hashlib.blake2b(digest_size=8)
    h.update(str(int(seed)).encode())
    for k in keys:
        h.update(b"\x00")
        h.update(str(k).encode())
    return int.from_bytes(h.digest(), "little")


def rng_for(seed: int, *keys: str) -> np.random.Generator:
    """A numpy Generator for one item: ``rng_for(cfg.seed, "fuse", item.key)``."""
    return np.random.default_rng(seed_for(seed, *keys))
