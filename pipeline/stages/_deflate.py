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
"""

from __future__ import annotations

import ctypes
import zlib

import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from ._inflate import library
from pipeline.numba_kernels import jit

WSIZE = 1 << 15
MAX_DIST = WSIZE - 262              # WSIZE - MIN_LOOKAHEAD
HASH_MASK = (1 << 15) - 1
SYM_LIMIT = (1 << 14) - 1           # symbols per block (lit_bufsize - 1)
L_CODES, D_CODES, BL_CODES = 286, 30, 19
HEAP_SIZE = 2 * L_CODES + 1

EXTRA_LBITS = np.array([0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4,
                        5, 5, 5, 5, 0], np.int64)
EXTRA_DBITS = np.array([0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7, 8, 8, 9, 9, 10,
                        10, 11, 11, 12, 12, 13, 13], np.int64)
EXTRA_BLBITS = np.array([0] * 16 + [2, 3, 7], np.int64)
BL_ORDER = np.array([16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1, 15], np.int64)


@intrinsic
def _load8(typingctx, arr, idx):
    """The 8 bytes arr[idx:idx + 8] as one uint64 (an unaligned load; the caller keeps
    idx + 8 <= arr.size). Match lengths compare 8 bytes per step with it."""
    sig = types.uint64(arr, idx)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.gep(ary.data, [args[1]])
        return builder.load(builder.bitcast(ptr, ir.IntType(64).as_pointer()), align=1)

    return sig, codegen


@jit
def _common_length(data, a, b, k, end):
    """The first j >= k with data[a + j] != data[b + j], or ``end`` (a < b, b + end <= size)."""
    while k + 8 <= end:
        if _load8(data, a + k) != _load8(data, b + k):
            break
        k += 8
    while k < end and data[a + k] == data[b + k]:
        k += 1
    return k


def _reverse(code: int, n: int) -> int:
    return int(f"{code:0{n}b}"[::-1], 2)


def _tables() -> dict[str, np.ndarray]:
    """Length/distance code maps and the fixed Huffman trees (RFC 1951, section 3.2.5-6)."""
    length_code = np.zeros(256, np.int64)
    base_length = np.zeros(29, np.int64)
    n = 0
    for code in range(28):
        base_length[code] = n
        length_code[n:n + (1 << EXTRA_LBITS[code])] = code
        n += 1 << EXTRA_LBITS[code]
    length_code[255] = 28                    # length 258 is code 285, not 284 + 31
    base_length[28] = 255
    dist_code = np.zeros(512, np.int64)
    base_dist = np.zeros(30, np.int64)
    d = 0
    for code in range(16):
        base_dist[code] = d
        dist_code[d:d + (1 << EXTRA_DBITS[code])] = code
        d += 1 << EXTRA_DBITS[code]
    d >>= 7
    for code in range(16, 30):
        base_dist[code] = d << 7
        dist_code[256 + d:256 + d + (1 << (EXTRA_DBITS[code] - 7))] = code
        d += 1 << (EXTRA_DBITS[code] - 7)
    slen = np.array([8] * 144 + [9] * 112 + [7] * 24 + [8] * 8, np.int64)
    scode = np.zeros(288, np.int64)
    nxt, code = {}, 0
    for bits in range(1, 16):
        code = (code + int((slen == bits - 1).sum()) if bits > 1 else 0) << 1
        nxt[bits] = code
    for i in range(288):
        scode[i] = _reverse(nxt[int(slen[i])], int(slen[i]))
        nxt[int(slen[i])] += 1
    dlen = np.full(30, 5, np.int64)
    dcode = np.array([_reverse(i, 5) for i in range(30)], np.int64)
    return dict(length_code=length_code, base_length=base_length, dist_code=dist_code,
                base_dist=base_dist, slen=slen, scode=scode, dlen=dlen, dcode=dcode)


_T = _tables()


@jit
def _put_bits(out, bw, value, length):
    """Append ``length`` bits of ``value``, LSB first; bw = [bit buffer, bit count, out pos]."""
    bw[0] |= value << bw[1]
    bw[1] += length
    while bw[1] >= 8:
        out[bw[2]] = bw[0] & 0xFF
        bw[2] += 1
        bw[0] >>= 8
        bw[1] -= 8


@jit
def _align(out, bw):
    if bw[1] > 0:
        out[bw[2]] = bw[0] & 0xFF
        bw[2] += 1
    bw[0] = 0
    bw[1] = 0


@jit
def _smaller(freq, depth, n, m):
    return freq[n] < freq[m] or (freq[n] == freq[m] and depth[n] <= depth[m])


@jit
def _downheap(freq, depth, heap, heap_len, k):
    v = heap[k]
    j = k << 1
    while j <= heap_len:
        if j < heap_len and _smaller(freq, depth, heap[j + 1], heap[j]):
            j += 1
        if _smaller(freq, depth, v, heap[j]):
            break
        heap[k] = heap[j]
        k = j
        j <<= 1
    heap[k] = v


@jit
def _build_tree(freq, blen, code, elems, stree_len, has_stree, extra, extra_base, max_length,
                acc, heap, depth, dad):
    """zlib's build_tree + gen_bitlen + gen_codes; returns max_code. acc = [opt_len, static_len]."""
    heap_len = 0
    heap_max = HEAP_SIZE
    max_code = -1
    for n in range(elems):
        if freq[n] != 0:
            heap_len += 1
            heap[heap_len] = n
            max_code = n
            depth[n] = 0
        else:
            blen[n] = 0
    while heap_len < 2:
        heap_len += 1
        if max_code < 2:
            max_code += 1
            node = max_code
        else:
            node = 0
        heap[heap_len] = node
        freq[node] = 1
        depth[node] = 0
        acc[0] -= 1
        if has_stree:
            acc[1] -= stree_len[node]
    for n in range(heap_len // 2, 0, -1):
        _downheap(freq, depth, heap, heap_len, n)
    node = elems
    while True:
        n = heap[1]
        heap[1] = heap[heap_len]
        heap_len -= 1
        _downheap(freq, depth, heap, heap_len, 1)
        m = heap[1]
        heap_max -= 1
        heap[heap_max] = n
        heap_max -= 1
        heap[heap_max] = m
        freq[node] = freq[n] + freq[m]
        depth[node] = (depth[n] if depth[n] >= depth[m] else depth[m]) + 1
        dad[n] = node
        dad[m] = node
        heap[1] = node
        node += 1
        _downheap(freq, depth, heap, heap_len, 1)
        if heap_len < 2:
            break
    heap_max -= 1
    heap[heap_max] = heap[1]
    # gen_bitlen
    bl_count = np.zeros(16, np.int64)
    blen[heap[heap_max]] = 0
    overflow = 0
    for h in range(heap_max + 1, HEAP_SIZE):
        n = heap[h]
        bits = blen[dad[n]] + 1
        if bits > max_length:
            bits = max_length
            overflow += 1
        blen[n] = bits
        if n > max_code:
            continue
        bl_count[bits] += 1
        xbits = extra[n - extra_base] if n >= extra_base else 0
        f = freq[n]
        acc[0] += f * (bits + xbits)
        if has_stree:
            acc[1] += f * (stree_len[n] + xbits)
    if overflow > 0:
        while True:
            bits = max_length - 1
            while bl_count[bits] == 0:
                bits -= 1
            bl_count[bits] -= 1
            bl_count[bits + 1] += 2
            bl_count[max_length] -= 1
            overflow -= 2
            if overflow <= 0:
                break
        h = HEAP_SIZE
        for bits in range(max_length, 0, -1):
            n = bl_count[bits]
            while n != 0:
                h -= 1
                m = heap[h]
                if m > max_code:
                    continue
                if blen[m] != bits:
                    acc[0] += (bits - blen[m]) * freq[m]
                    blen[m] = bits
                n -= 1
    # gen_codes
    next_code = np.zeros(16, np.int64)
    c = 0
    for bits in range(1, 16):
        c = (c + bl_count[bits - 1]) << 1
        next_code[bits] = c
    for n in range(max_code + 1):
        ln = blen[n]
        if ln == 0:
            continue
        v = next_code[ln]
        next_code[ln] += 1
        r = 0
        for _ in range(ln):
            r = (r << 1) | (v & 1)
            v >>= 1
        code[n] = r
    return max_code


@jit
def _scan_tree(blen, max_code, bl_freq):
    prevlen = -1
    nextlen = blen[0]
    count = 0
    max_count, min_count = 7, 4
    if nextlen == 0:
        max_count, min_count = 138, 3
    blen[max_code + 1] = 0xFFFF                  # guard
    for n in range(max_code + 1):
        curlen = nextlen
        nextlen = blen[n + 1]
        count += 1
        if count < max_count and curlen == nextlen:
            continue
        elif count < min_count:
            bl_freq[curlen] += count
        elif curlen != 0:
            if curlen != prevlen:
                bl_freq[curlen] += 1
            bl_freq[16] += 1
        elif count <= 10:
            bl_freq[17] += 1
        else:
            bl_freq[18] += 1
        count = 0
        prevlen = curlen
        if nextlen == 0:
            max_count, min_count = 138, 3
        elif curlen == nextlen:
            max_count, min_count = 6, 3
        else:
            max_count, min_count = 7, 4


@jit
def _send_tree(out, bw, blen, max_code, bl_len, bl_code):
    prevlen = -1
    nextlen = blen[0]
    count = 0
    max_count, min_count = 7, 4
    if nextlen == 0:
        max_count, min_count = 138, 3
    for n in range(max_code + 1):
        curlen = nextlen
        nextlen = blen[n + 1]
        count += 1
        if count < max_count and curlen == nextlen:
            continue
        elif count < min_count:
            while count > 0:
                _put_bits(out, bw, bl_code[curlen], bl_len[curlen])
                count -= 1
        elif curlen != 0:
            if curlen != prevlen:
                _put_bits(out, bw, bl_code[curlen], bl_len[curlen])
                count -= 1
            _put_bits(out, bw, bl_code[16], bl_len[16])
            _put_bits(out, bw, count - 3, 2)
        elif count <= 10:
            _put_bits(out, bw, bl_code[17], bl_len[17])
            _put_bits(out, bw, count - 3, 3)
        else:
            _put_bits(out, bw, bl_code[18], bl_len[18])
            _put_bits(out, bw, count - 11, 7)
        count = 0
        prevlen = curlen
        if nextlen == 0:
            max_count, min_count = 138, 3
        elif curlen == nextlen:
            max_count, min_count = 6, 3
        else:
            max_count, min_count = 7, 4


@jit
def _compress_block(out, bw, sym_d, sym_l, nsym, llen, lcode, dlen, dcode, length_code,
                    base_length, dist_code, base_dist):
    for i in range(nsym):
        dist = sym_d[i]
        lc = sym_l[i]
        if dist == 0:
            _put_bits(out, bw, lcode[lc], llen[lc])
        else:
            c = length_code[lc]
            _put_bits(out, bw, lcode[c + 257], llen[c + 257])
            if EXTRA_LBITS[c] != 0:
                _put_bits(out, bw, lc - base_length[c], EXTRA_LBITS[c])
            dist -= 1
            c = dist_code[dist] if dist < 256 else dist_code[256 + (dist >> 7)]
            _put_bits(out, bw, dcode[c], dlen[c])
            if EXTRA_DBITS[c] != 0:
                _put_bits(out, bw, dist - base_dist[c], EXTRA_DBITS[c])
    _put_bits(out, bw, lcode[256], llen[256])


@jit
def _flush_block(out, bw, data, block_start, stored_len, stored_ok, last, sym_d, sym_l, nsym,
                 lfreq, dfreq, T_length_code, T_base_length, T_dist_code, T_base_dist,
                 slen, scode, sdlen, sdcode):
    """zlib's _tr_flush_block: build the trees, emit the cheapest of stored/fixed/dynamic."""
    heap = np.zeros(HEAP_SIZE + 1, np.int64)
    depth = np.zeros(HEAP_SIZE + 1, np.int64)
    dad = np.zeros(HEAP_SIZE + 1, np.int64)
    acc = np.zeros(2, np.int64)
    llen = np.zeros(HEAP_SIZE + 1, np.int64)
    lcode = np.zeros(HEAP_SIZE + 1, np.int64)
    dlen = np.zeros(2 * D_CODES + 2, np.int64)
    dcode = np.zeros(2 * D_CODES + 2, np.int64)
    lf = np.zeros(HEAP_SIZE + 1, np.int64)
    lf[:L_CODES] = lfreq
    df = np.zeros(2 * D_CODES + 2, np.int64)
    df[:D_CODES] = dfreq
    lmax = _build_tree(lf, llen, lcode, L_CODES, slen, True, EXTRA_LBITS, 257, 15, acc,
                       heap, depth, dad)
    dmax = _build_tree(df, dlen, dcode, D_CODES, sdlen, True, EXTRA_DBITS, 0, 15, acc,
                       heap, depth, dad)
    blf = np.zeros(2 * BL_CODES + 2, np.int64)
    _scan_tree(llen, lmax, blf)
    _scan_tree(dlen, dmax, blf)
    bllen = np.zeros(2 * BL_CODES + 2, np.int64)
    blcode = np.zeros(2 * BL_CODES + 2, np.int64)
    _build_tree(blf, bllen, blcode, BL_CODES, slen, False, EXTRA_BLBITS, 0, 7, acc,
                heap, depth, dad)
    max_blindex = BL_CODES - 1
    while max_blindex >= 3:
        if bllen[BL_ORDER[max_blindex]] != 0:
            break
        max_blindex -= 1
    acc[0] += 3 * (max_blindex + 1) + 5 + 5 + 4
    opt_lenb = (acc[0] + 3 + 7) >> 3
    static_lenb = (acc[1] + 3 + 7) >> 3
    if static_lenb <= opt_lenb:
        opt_lenb = static_lenb
    if stored_len + 4 <= opt_lenb and stored_ok:
        _put_bits(out, bw, last, 3)
        _align(out, bw)
        _put_bits(out, bw, stored_len & 0xFFFF, 16)
        _put_bits(out, bw, (~stored_len) & 0xFFFF, 16)
        for i in range(stored_len):
            out[bw[2] + i] = data[block_start + i]
        bw[2] += stored_len
    elif static_lenb == opt_lenb:
        _put_bits(out, bw, 2 + last, 3)
        _compress_block(out, bw, sym_d, sym_l, nsym, slen, scode, sdlen, sdcode, T_length_code,
                        T_base_length, T_dist_code, T_base_dist)
    else:
        _put_bits(out, bw, 4 + last, 3)
        lcodes, dcodes, blcodes = lmax + 1, dmax + 1, max_blindex + 1
        _put_bits(out, bw, lcodes - 257, 5)
        _put_bits(out, bw, dcodes - 1, 5)
        _put_bits(out, bw, blcodes - 4, 4)
        for rank in range(blcodes):
            _put_bits(out, bw, bllen[BL_ORDER[rank]], 3)
        _send_tree(out, bw, llen, lcodes - 1, bllen, blcode)
        _send_tree(out, bw, dlen, dcodes - 1, bllen, blcode)
        _compress_block(out, bw, sym_d, sym_l, nsym, llen, lcode, dlen, dcode, T_length_code,
                        T_base_length, T_dist_code, T_base_dist)
    if last:
        _align(out, bw)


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
            # longest_match with level 1's limits: chain 4, nice 8, from best_len 2
            best = 2
            nice = 8 if look >= 8 else look
            limit = s - MAX_DIST if s - base > MAX_DIST else base
            if limit < base:
                limit = base
            end = 258 if look >= 258 else look
            cur = hash_head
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
            _flush_block(out, bw, data, block_start, s - block_start, block_start >= base, 0,
                         sym_d, sym_l, nsym, lfreq, dfreq, T_length_code, T_base_length,
                         T_dist_code, T_base_dist, slen, scode, sdlen, sdcode)
            block_start = s
            nsym = 0
            lfreq[:] = 0
            dfreq[:] = 0
            lfreq[256] = 1
    _flush_block(out, bw, data, block_start, s - block_start, block_start >= base, 1,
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
    body = _deflate_fast(data, _T["length_code"], _T["base_length"], _T["dist_code"],
                         _T["base_dist"], _T["slen"], _T["scode"], _T["dlen"], _T["dcode"])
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
