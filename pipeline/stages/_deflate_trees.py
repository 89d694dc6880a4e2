"""zlib's trees.c for the level-1 deflate kernel (_deflate.py, deflate.c's part): the fixed
tables of RFC 1951, the bit writer, the Huffman tree builder (build_tree, gen_bitlen,
gen_codes: heap order ties broken by depth, the 15-bit length-limit fix-up), the trees' own
run-length coding (scan_tree / send_tree) and flush_block, which emits a block as the smallest
of stored, fixed and dynamic Huffman coding, the choice zlib's _tr_flush_block makes. Named
after zlib's functions so the two read side by side; numba kernels."""

from __future__ import annotations

import numpy as np

from pipeline.numba_kernels import jit

L_CODES, D_CODES, BL_CODES = 286, 30, 19
HEAP_SIZE = 2 * L_CODES + 1

EXTRA_LBITS = np.array([0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4,
                        5, 5, 5, 5, 0], np.int64)
EXTRA_DBITS = np.array([0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7, 8, 8, 9, 9, 10,
                        10, 11, 11, 12, 12, 13, 13], np.int64)
EXTRA_BLBITS = np.array([0] * 16 + [2, 3, 7], np.int64)
BL_ORDER = np.array([16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1, 15], np.int64)


def _reverse(code: int, n: int) -> int:
    return int(f"{code:0{n}b}"[::-1], 2)


def _assign_codes(code_of: np.ndarray, base: np.ndarray, extra: np.ndarray, codes: range, v: int,
                  shift: int = 0, offset: int = 0) -> int:
    """zlib's tr_static_init loop: each code in turn starts at value v << shift (base) and
    covers the next 1 << (extra - shift) entries of code_of from offset + v; returns the next v."""
    for code in codes:
        base[code] = v << shift
        code_of[offset + v:offset + v + (1 << (extra[code] - shift))] = code
        v += 1 << (extra[code] - shift)
    return v


def _tables() -> dict[str, np.ndarray]:
    """Length/distance code maps and the fixed Huffman trees (RFC 1951, section 3.2.5-6)."""
    length_code = np.zeros(256, np.int64)
    base_length = np.zeros(29, np.int64)
    _assign_codes(length_code, base_length, EXTRA_LBITS, range(28), 0)
    length_code[255] = 28                    # length 258 is code 285, not 284 + 31
    base_length[28] = 255
    dist_code = np.zeros(512, np.int64)
    base_dist = np.zeros(30, np.int64)
    d = _assign_codes(dist_code, base_dist, EXTRA_DBITS, range(16), 0)
    _assign_codes(dist_code, base_dist, EXTRA_DBITS, range(16, 30), d >> 7, shift=7, offset=256)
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


TABLES = _tables()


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
    """zlib's build_tree: the Huffman tree of freq[:elems] (heap order ties broken by depth),
    then its code lengths (gen_bitlen, at most max_length bits) and codes (gen_codes) into blen /
    code; returns max_code. acc = [opt_len, static_len] (bits of the block so coded)."""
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
    bl_count = _gen_bitlen(freq, blen, max_code, heap, heap_max, dad, stree_len, has_stree, extra,
                           extra_base, max_length, acc)
    _gen_codes(blen, code, max_code, bl_count)
    return max_code


@jit
def _gen_bitlen(freq, blen, max_code, heap, heap_max, dad, stree_len, has_stree, extra, extra_base,
                max_length, acc):
    """zlib's gen_bitlen: code lengths from the tree's depths, over-long ones fixed up to
    max_length bits (adding their cost to acc); returns bl_count (codes per length)."""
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
    return bl_count


@jit
def _gen_codes(blen, code, max_code, bl_count):
    """zlib's gen_codes: the canonical codes of the lengths, bit-reversed (deflate sends LSB first)."""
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


@jit
def _tree_runs(blen, max_code, syms, reps):
    """The walk zlib's scan_tree and send_tree share: the code lengths blen[0..max_code] as the
    code-length alphabet (RFC 1951, 3.2.7): syms[i] a length 0-15, or 16 (repeat the previous
    length), 17 / 18 (repeat zero) with its repeat field reps[i]; returns how many. Sets
    zlib's guard blen[max_code + 1]."""
    prevlen = -1
    nextlen = blen[0]
    count = 0
    max_count, min_count = 7, 4
    if nextlen == 0:
        max_count, min_count = 138, 3
    blen[max_code + 1] = 0xFFFF                  # guard
    m = 0
    for n in range(max_code + 1):
        curlen = nextlen
        nextlen = blen[n + 1]
        count += 1
        if count < max_count and curlen == nextlen:
            continue
        elif count < min_count:
            for _ in range(count):
                syms[m] = curlen
                m += 1
        elif curlen != 0:
            if curlen != prevlen:
                syms[m] = curlen
                m += 1
                count -= 1
            syms[m], reps[m] = 16, count - 3
            m += 1
        elif count <= 10:
            syms[m], reps[m] = 17, count - 3
            m += 1
        else:
            syms[m], reps[m] = 18, count - 11
            m += 1
        count = 0
        prevlen = curlen
        if nextlen == 0:
            max_count, min_count = 138, 3
        elif curlen == nextlen:
            max_count, min_count = 6, 3
        else:
            max_count, min_count = 7, 4
    return m


@jit
def _scan_tree(syms, n, bl_freq):
    """zlib's scan_tree over the runs of _tree_runs: the code-length symbols' frequencies."""
    for i in range(n):
        bl_freq[syms[i]] += 1


@jit
def _send_tree(out, bw, syms, reps, n, bl_len, bl_code):
    """zlib's send_tree over the runs of _tree_runs: each symbol's code, then a repeat field."""
    for i in range(n):
        s = syms[i]
        _put_bits(out, bw, bl_code[s], bl_len[s])
        if s >= 16:
            _put_bits(out, bw, reps[i], EXTRA_BLBITS[s])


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
def flush_block(out, bw, data, block_start, stored_len, stored_ok, last, sym_d, sym_l, nsym,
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
    lsyms, lreps = np.empty(L_CODES + 1, np.int64), np.empty(L_CODES + 1, np.int64)
    dsyms, dreps = np.empty(D_CODES + 1, np.int64), np.empty(D_CODES + 1, np.int64)
    nl = _tree_runs(llen, lmax, lsyms, lreps)
    nd = _tree_runs(dlen, dmax, dsyms, dreps)
    blf = np.zeros(2 * BL_CODES + 2, np.int64)
    _scan_tree(lsyms, nl, blf)
    _scan_tree(dsyms, nd, blf)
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
        _send_all_trees(out, bw, lmax + 1, dmax + 1, max_blindex + 1, bllen, blcode,
                        lsyms, lreps, nl, dsyms, dreps, nd)
        _compress_block(out, bw, sym_d, sym_l, nsym, llen, lcode, dlen, dcode, T_length_code,
                        T_base_length, T_dist_code, T_base_dist)
    if last:
        _align(out, bw)


@jit
def _send_all_trees(out, bw, lcodes, dcodes, blcodes, bllen, blcode, lsyms, lreps, nl, dsyms, dreps, nd):
    """zlib's send_all_trees: a dynamic block's header, the code-length code's lengths in
    BL_ORDER, then the literal/length and distance trees in it."""
    _put_bits(out, bw, lcodes - 257, 5)
    _put_bits(out, bw, dcodes - 1, 5)
    _put_bits(out, bw, blcodes - 4, 4)
    for rank in range(blcodes):
        _put_bits(out, bw, bllen[BL_ORDER[rank]], 3)
    _send_tree(out, bw, lsyms, lreps, nl, bllen, blcode)
    _send_tree(out, bw, dsyms, dreps, nd, bllen, blcode)
