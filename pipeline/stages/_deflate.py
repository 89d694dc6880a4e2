"""zlib's level-1 deflate (``deflate_fast``, window 32 KiB, memLevel 8, default strategy)
re-implemented as a numba kernel that gives the same bytes as ``zlib.compress(data, 1)``, so
label PNGs keep their exact bytes while being written several times faster.

Why it is faster (~3x on a 1024 x 1024 label map: 0.85 ms instead of 2.5): match lengths
are compared 8 bytes at a time (zlib compares byte by byte, and a label map is nearly all
258-byte matches), and the whole input is in memory, so positions are absolute and the
window never slides (zlib rewrites both 32k-entry hash tables every 32 KiB). Every decision
(hash chains, match choice, block splits, Huffman trees, block type) is the one zlib makes.
``matches_zlib()`` checks that on probes at first use; where the process's zlib differs
(zlib-ng, a patched zlib), callers keep using zlib itself.

Modelled behaviour (zlib 1.2.x / 1.3.x): the 3-byte rolling hash of 15 bits; a window-relative
position 0 is NIL (never a match); at most 4 chain steps, stop at a match of 8; strings
inside matches of more than 4 bytes are not hashed; a block ends after 16383 symbols; per
block the smallest of stored, fixed and dynamic Huffman coding, with zlib's tree builder
(heap order ties broken by depth, its 15-bit length-limit fix-up).

The kernel follows zlib's own split: this module is deflate.c's part (the match search,
deflate_fast, the zlib wrapper), _deflate_trees.py trees.c's (Huffman trees, block coding).
"""

from __future__ import annotations

import ctypes
import zlib

import numpy as np

from ._deflate_trees import D_CODES, L_CODES, TABLES, flush_block
from ._inflate import library
from ._words import load8
from pipeline.numba_kernels import jit, jit_inline

WSIZE = 1 << 15
MAX_DIST = WSIZE - 262              # WSIZE - MIN_LOOKAHEAD
HASH_MASK = (1 << 15) - 1
SYM_LIMIT = (1 << 14) - 1           # symbols per block (lit_bufsize - 1)


@jit
def _common_length(data, a, b, k, end):
    """The first j >= k with data[a + j] != data[b + j], or ``end`` (a < b, b + end <= size)."""
    while k + 8 <= end:
        if load8(data, a + k) != load8(data, b + k):
            break
        k += 8
    while k < end and data[a + k] == data[b + k]:
        k += 1
    return k


@jit_inline
def _longest_match(data, prev, cur, s, look, base):
    """zlib's longest_match with level 1's limits (chain 4, nice 8, from best_len 2): the
    (start, length) of the longest match for position s along the hash chain from cur."""
    best = 2
    match_start = 0
    nice = 8 if look >= 8 else look
    limit = s - MAX_DIST if s - base > MAX_DIST else base
    if limit < base:
        limit = base
    end = 258 if look >= 258 else look
    chain = 4
    while True:
        if (data[cur + best] == data[s + best] and data[cur + best - 1] == data[s + best - 1]
                and data[cur] == data[s] and data[cur + 1] == data[s + 1]):
            k = _common_length(data, cur, s, 3, end)
            if k > best:
                match_start = cur
                best = k
                if k >= nice:
                    break
        cur = prev[cur & (WSIZE - 1)]
        chain -= 1
        if cur <= limit or chain == 0:
            break
    return match_start, best


@jit
def _deflate_fast(data, T_length_code, T_base_length, T_dist_code, T_base_dist, slen, scode,
                  sdlen, sdcode):
    """The raw deflate stream of zlib level 1 over ``data`` (uint8, 1-D)."""
    N = data.size
    out = np.empty(N + (N >> 3) + 1024, np.uint8)
    bw = np.zeros(3, np.int64)
    head = np.zeros(HASH_MASK + 1, np.int32)      # absolute positions; 0 = NIL at base 0
    prev = np.empty(WSIZE, np.int32)           # zlib's: prev[p & (WSIZE-1)], read only where set
    sym_d = np.empty(SYM_LIMIT, np.int32)
    sym_l = np.empty(SYM_LIMIT, np.int32)
    lfreq = np.zeros(L_CODES, np.int64)
    dfreq = np.zeros(D_CODES, np.int64)
    lfreq[256] = 1
    nsym = 0
    base = 0                  # absolute position of window[0]
    block_start = 0
    s = 0                     # strstart (absolute)
    while True:
        look = N - s
        if min(N, base + 2 * WSIZE) - s < 262:
            # zlib's fill_window: its 64 KiB window holds < 262 bytes ahead; once strstart is
            # WSIZE + MAX_DIST into the window, the window slides by WSIZE
            if s - base >= WSIZE + MAX_DIST:
                base += WSIZE
            if look == 0:
                break
        hash_head = base
        if look >= 3:
            h = ((np.int64(data[s]) << 10) ^ (np.int64(data[s + 1]) << 5) ^ np.int64(data[s + 2])) & HASH_MASK
            hash_head = head[h]
            prev[s & (WSIZE - 1)] = hash_head
            head[h] = s
        match_len = 2
        match_start = 0
        if hash_head != base and s - hash_head <= MAX_DIST:
            match_start, best = _longest_match(data, prev, hash_head, s, look, base)
            match_len = best if best <= look else look
        if match_len >= 3:
            dist = s - match_start
            lc = match_len - 3
            sym_d[nsym] = dist
            sym_l[nsym] = lc
            nsym += 1
            lfreq[T_length_code[lc] + 257] += 1
            d1 = dist - 1
            dfreq[T_dist_code[d1] if d1 < 256 else T_dist_code[256 + (d1 >> 7)]] += 1
            look -= match_len
            if match_len <= 4 and look >= 3:
                for _ in range(match_len - 1):
                    s += 1
                    h = ((np.int64(data[s]) << 10) ^ (np.int64(data[s + 1]) << 5) ^ np.int64(data[s + 2])) & HASH_MASK
                    prev[s & (WSIZE - 1)] = head[h]
                    head[h] = s
                s += 1
            else:
                s += match_len
        else:
            c = data[s]
            sym_d[nsym] = 0
            sym_l[nsym] = c
            nsym += 1
            lfreq[c] += 1
            s += 1
        if nsym == SYM_LIMIT:
            flush_block(out, bw, data, block_start, s - block_start, block_start >= base, 0,
                         sym_d, sym_l, nsym, lfreq, dfreq, T_length_code, T_base_length,
                         T_dist_code, T_base_dist, slen, scode, sdlen, sdcode)
            block_start = s
            nsym = 0
            lfreq[:] = 0
            dfreq[:] = 0
            lfreq[256] = 1
    flush_block(out, bw, data, block_start, s - block_start, block_start >= base, 1,
                 sym_d, sym_l, nsym, lfreq, dfreq, T_length_code, T_base_length,
                 T_dist_code, T_base_dist, slen, scode, sdlen, sdcode)
    return out[:bw[2]]


_ADLER = []


def adler32(data: np.ndarray) -> int:
    """zlib.adler32 of a contiguous uint8 array: by the system's libdeflate when present (its
    SIMD sum is ~10x zlib's on a 1 MB map), else zlib; a checksum, the same value either way.
    RSS_LIBDEFLATE=0 keeps zlib."""
    if not _ADLER:
        fn, lib = None, library()
        if lib is not None:
            try:
                fn = lib.libdeflate_adler32
                fn.argtypes = [ctypes.c_uint32, ctypes.c_void_p, ctypes.c_size_t]
                fn.restype = ctypes.c_uint32
            except AttributeError:
                fn = None
        _ADLER.append(fn)
    fn = _ADLER[0]
    if fn is None or data.size == 0:
        return zlib.adler32(data)
    return int(fn(1, data.ctypes.data, data.size))


def compress1(data: np.ndarray) -> bytes:
    """``zlib.compress(data, 1)`` (zlib header, level-1 deflate stream, Adler-32), by the kernel."""
    data = np.ascontiguousarray(data, dtype=np.uint8).ravel()
    body = _deflate_fast(data, TABLES["length_code"], TABLES["base_length"], TABLES["dist_code"],
                         TABLES["base_dist"], TABLES["slen"], TABLES["scode"], TABLES["dlen"], TABLES["dcode"])
    return b"\x78\x01" + body.tobytes() + adler32(data).to_bytes(4, "big")


_CHECKED: bool | None = None


def _probes() -> list[np.ndarray]:
    """Inputs that reach every branch: tiny, runs, random, blocky maps past several slides."""
    rng = np.random.default_rng(0)
    blocky = np.repeat(np.repeat(rng.integers(0, 19, (40, 40)), 7, 0), 9, 1).astype(np.uint8)
    return [np.zeros(0, np.uint8), np.array([7], np.uint8), np.zeros(5, np.uint8),
            rng.integers(0, 256, 70_000).astype(np.uint8),
            rng.integers(0, 3, 200_000).astype(np.uint8), blocky.ravel(),
            np.tile(np.arange(250, dtype=np.uint8), 600)]


def matches_zlib() -> bool:
    """Whether the kernel gives this process's zlib's bytes on the probes (checked once)."""
    global _CHECKED
    if _CHECKED is None:
        _CHECKED = all(compress1(p) == zlib.compress(p.tobytes(), 1) for p in _probes())
    return _CHECKED
