"""Fast PNG writing for the simulator's 8-bit greyscale images (Bayer mosaics, label maps, radar
scans and truths): a numba deflate encoder that looks for matches only at a few distances the
caller names (the noise tile's period and two rows up for a Bayer image, a run and the row
above for a label map), instead of zlib's hash search over the whole window, then one dynamic
Huffman block. The files are standard PNGs (signature, IHDR, one IDAT, IEND; zlib stream with
its Adler-32), so any reader decodes them, to the same pixels as cv2.imencode's files; they are
about as small as zlib level 1's and take 3-5 times less CPU to write. ``RSS_NUMBA=0`` (or
kernel=False) writes with cv2.imencode instead (the reference: the same decoded pixels)."""

from __future__ import annotations

import struct
import zlib

import cv2
import llvmlite.ir
import numba
import numpy as np
from numba.core.extending import intrinsic

from pipeline.numba_kernels import jit, jit_inline, use_kernels

MAX_MATCH = 258
MIN_MATCH = 3
WINDOW = 32768
FILTER_NONE, FILTER_SUB = 0, 1
# the code-length alphabet's transmission order (RFC 1951 3.2.7)
_CL_ORDER = np.array([16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1, 15], np.int64)


def _length_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per match length 0..258: its literal/length symbol (257..285), extra bit count and extra value."""
    base = [3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31, 35, 43, 51, 59, 67, 83, 99, 115,
            131, 163, 195, 227, 258]
    extra = [0] * 8 + [1] * 4 + [2] * 4 + [3] * 4 + [4] * 4 + [5] * 4 + [0]
    sym = np.zeros(MAX_MATCH + 1, np.int64)
    nb = np.zeros(MAX_MATCH + 1, np.int64)
    val = np.zeros(MAX_MATCH + 1, np.int64)
    for k in range(len(base) - 1, -1, -1):                # 258 is code 285, not 284's last
        hi = base[k] + (1 << extra[k]) if k < len(base) - 1 else MAX_MATCH + 1
        for L in range(base[k], min(hi, MAX_MATCH + 1)):
            if sym[L] == 0:
                sym[L], nb[L], val[L] = 257 + k, extra[k], L - base[k]
    return sym, nb, val


def _distance_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per distance 0..32768: its distance symbol (0..29), extra bit count and extra value."""
    sym = np.zeros(WINDOW + 1, np.int64)
    nb = np.zeros(WINDOW + 1, np.int64)
    val = np.zeros(WINDOW + 1, np.int64)
    b = 1
    for k in range(30):
        e = max(0, k // 2 - 1)
        for d in range(b, min(b + (1 << e), WINDOW + 1)):
            sym[d], nb[d], val[d] = k, e, d - b
        b += 1 << e
    return sym, nb, val


_LEN_SYM, _LEN_NB, _LEN_VAL = _length_tables()
_DIST_SYM, _DIST_NB, _DIST_VAL = _distance_tables()


@intrinsic
def _load64(typingctx, arr, i):
    """The 8 bytes arr[i:i + 8] of a contiguous uint8 array as one little-endian uint64 (an
    unaligned load; the caller keeps i + 8 <= len(arr))."""
    sig = numba.uint64(arr, i)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.gep(ary.data, [args[1]])
        p64 = builder.bitcast(ptr, llvmlite.ir.IntType(64).as_pointer())
        return builder.load(p64, align=1)
    return sig, codegen


@intrinsic
def _ctz64(typingctx, x):
    """Count of trailing zero bits of a non-zero uint64."""
    sig = numba.uint64(numba.uint64)

    def codegen(context, builder, signature, args):
        i64 = llvmlite.ir.IntType(64)
        fn = builder.module.declare_intrinsic("llvm.cttz", [i64], llvmlite.ir.FunctionType(i64, [i64, llvmlite.ir.IntType(1)]))
        return builder.call(fn, [args[0], llvmlite.ir.Constant(llvmlite.ir.IntType(1), 1)])
    return sig, codegen


@jit_inline
def _match_length(data, j, i, maxlen):
    """How many bytes from data[i] equal those from data[j] (j < i), at most maxlen: 8 at a
    time while a whole word fits."""
    L = 0
    while L + 8 <= maxlen:
        x = _load64(data, j + L) ^ _load64(data, i + L)
        if x:
            return L + np.int64(_ctz64(x) >> np.uint64(3))
        L += 8
    while L < maxlen and data[j + L] == data[i + L]:
        L += 1
    return L


@jit
def _filter_rows(img, filt):
    """PNG scanlines (H, W + 1) uint8: the filter type byte, then the row (NONE) or its
    differences to the left neighbour modulo 256 (SUB)."""
    H, W = img.shape
    raw = np.empty((H, W + 1), np.uint8)
    for y in range(H):
        r, s = raw[y], img[y]
        r[0] = filt
        if filt == FILTER_SUB:
            r[1] = s[0]
            for x in range(1, W):
                r[x + 1] = np.uint8(s[x] - s[x - 1])
        else:
            for x in range(W):
                r[x + 1] = s[x]
    return raw


@jit
def _lz77(data, dists, tok, lit_freq, dist_freq, len_sym, dist_sym):
    """Greedy matches of data at the distances `dists` only (the last distance used is tried
    first; a full-length match ends the search): tok[k] = a literal byte (< 256) or 256 +
    ((length - 3) << 15 | (distance - 1)); counts the literal/length and distance symbols.
    Returns the token count."""
    n = data.shape[0]
    nd = dists.shape[0]
    i = 0
    k = 0
    last = dists[0]
    while i < n:
        maxlen = min(MAX_MATCH, n - i)
        best, best_d = 0, 0
        for c in range(-1, nd):
            d = last if c < 0 else dists[c]
            if (c >= 0 and d == last) or d > i or d <= 0:
                continue
            if data[i - d] != data[i]:
                continue
            L = _match_length(data, i - d, i, maxlen)
            if L > best:
                best, best_d = L, d
                if L == maxlen:
                    break
        if best >= MIN_MATCH:
            tok[k] = 256 + ((best - MIN_MATCH) << 15 | (best_d - 1))
            lit_freq[len_sym[best]] += 1
            dist_freq[dist_sym[best_d]] += 1
            last = best_d
            i += best
        else:
            tok[k] = data[i]
            lit_freq[data[i]] += 1
            i += 1
        k += 1
    lit_freq[256] += 1                                # end of block
    return k


@jit
def _huffman_lengths(freq, max_bits):
    """Code lengths of a Huffman code for freq (symbols of count 0 get none) limited to
    max_bits (by halving the counts until the code fits); at least two symbols get a length
    (zlib's inflate refuses an incomplete code), so a count of zero is raised where needed."""
    n = freq.shape[0]
    f = freq.astype(np.int64).copy()
    used = 0
    for s in range(n):
        used += f[s] > 0
    s = 0
    while used < 2:
        if f[s] == 0:
            f[s] = 1
            used += 1
        s += 1
    lengths = np.zeros(n, np.int64)
    parent = np.empty(2 * n, np.int64)
    w = np.empty(2 * n, np.int64)
    while True:
        # the two-queue construction: leaves by count, then internal nodes as they are made
        leaves = np.argsort(f, kind="mergesort")[n - used:]
        for q in range(used):
            w[q] = f[leaves[q]]
        li, ni, nxt = 0, used, used               # next leaf, next internal node, nodes made
        for _ in range(used - 1):
            pair = np.empty(2, np.int64)
            for m in range(2):
                if li < used and (ni >= nxt or w[li] <= w[ni]):
                    pair[m] = li
                    li += 1
                else:
                    pair[m] = ni
                    ni += 1
            w[nxt] = w[pair[0]] + w[pair[1]]
            parent[pair[0]] = parent[pair[1]] = nxt
            nxt += 1
        parent[nxt - 1] = -1
        depth = np.zeros(nxt, np.int64)
        for q in range(nxt - 2, -1, -1):          # parents come after their children
            depth[q] = depth[parent[q]] + 1
        longest = 0
        lengths[:] = 0
        for q in range(used):
            lengths[leaves[q]] = depth[q]
            longest = max(longest, depth[q])
        if longest <= max_bits:
            return lengths
        for s in range(n):
            if f[s] > 0:
                f[s] = (f[s] + 1) >> 1


@jit
def _canonical_codes(lengths):
    """Canonical Huffman codes (RFC 1951 3.2.2) of the code lengths, bit-reversed for the
    LSB-first bit writer."""
    n = lengths.shape[0]
    count = np.zeros(16, np.int64)
    for s in range(n):
        count[lengths[s]] += 1
    count[0] = 0
    nxt = np.zeros(16, np.int64)
    code = 0
    for b in range(1, 16):
        code = (code + count[b - 1]) << 1
        nxt[b] = code
    codes = np.zeros(n, np.int64)
    for s in range(n):
        L = lengths[s]
        if L:
            c, r = nxt[L], 0
            nxt[L] += 1
            for _ in range(L):
                r = (r << 1) | (c & 1)
                c >>= 1
            codes[s] = r
    return codes


@jit_inline
def _put_bits(out, pos, acc, nbits, value, width):
    """Append `width` (<= 32) bits of value (LSB first) to the bit accumulator (< 32 bits
    pending); flushes 32 bits when it holds that many. Returns (pos, acc, nbits)."""
    acc |= value << nbits
    nbits += width
    if nbits >= 32:
        out[pos] = acc & 0xFF
        out[pos + 1] = (acc >> 8) & 0xFF
        out[pos + 2] = (acc >> 16) & 0xFF
        out[pos + 3] = (acc >> 24) & 0xFF
        pos += 4
        acc >>= 32
        nbits -= 32
    return pos, acc, nbits


@jit
def _cl_symbols(lens, sym, ext):
    """The code-length sequence lens as code-length symbols (0..15 a length, 17 / 18 a run of
    3-10 / 11-138 zeros) and their extra values; returns the count."""
    n = lens.shape[0]
    i, k = 0, 0
    while i < n:
        if lens[i] == 0:
            r = 1
            while i + r < n and lens[i + r] == 0 and r < 138:
                r += 1
            if r >= 11:
                sym[k], ext[k] = 18, r - 11
                i += r
            elif r >= 3:
                sym[k], ext[k] = 17, r - 3
                i += r
            else:
                sym[k], ext[k] = 0, 0
                i += 1
        else:
            sym[k], ext[k] = lens[i], 0
            i += 1
        k += 1
    return k


@jit
def _deflate(data, dists, len_sym, len_nb, len_val, dist_sym, dist_nb, dist_val, cl_order):
    """data as one final dynamic-Huffman deflate block (RFC 1951), matches at `dists` only."""
    n = data.shape[0]
    lit_freq = np.zeros(286, np.int64)
    dist_freq = np.zeros(30, np.int64)
    lit_only = dists.shape[0] == 0
    if lit_only:                                   # Huffman only: the bytes are the tokens
        tok = np.empty(0, np.int32)
        ntok = n
        for i in range(n):
            lit_freq[data[i]] += 1
        lit_freq[256] += 1
    else:
        tok = np.empty(n, np.int32)
        ntok = _lz77(data, dists, tok, lit_freq, dist_freq, len_sym, dist_sym)
    lit_len = _huffman_lengths(lit_freq, 15)
    dist_len = _huffman_lengths(dist_freq, 15)
    lit_code, dist_code = _canonical_codes(lit_len), _canonical_codes(dist_len)
    hlit = 286
    while lit_len[hlit - 1] == 0:
        hlit -= 1
    hdist = 30
    while dist_len[hdist - 1] == 0:
        hdist -= 1
    lens = np.concatenate((lit_len[:hlit], dist_len[:hdist]))
    cl_sym = np.empty(lens.shape[0], np.int64)
    cl_ext = np.empty(lens.shape[0], np.int64)
    ncl = _cl_symbols(lens, cl_sym, cl_ext)
    cl_freq = np.zeros(19, np.int64)
    for k in range(ncl):
        cl_freq[cl_sym[k]] += 1
    cl_len = _huffman_lengths(cl_freq, 7)
    cl_code = _canonical_codes(cl_len)
    hclen = 19
    while hclen > 4 and cl_len[cl_order[hclen - 1]] == 0:
        hclen -= 1
    # worst case: every byte a 15-bit literal, plus the header
    out = np.empty(2 * n + 1024, np.uint8)
    pos, acc, nb = 0, np.int64(0), np.int64(0)
    pos, acc, nb = _put_bits(out, pos, acc, nb, np.int64(1 | (2 << 1)), 3)       # BFINAL, dynamic
    pos, acc, nb = _put_bits(out, pos, acc, nb, np.int64(hlit - 257), 5)
    pos, acc, nb = _put_bits(out, pos, acc, nb, np.int64(hdist - 1), 5)
    pos, acc, nb = _put_bits(out, pos, acc, nb, np.int64(hclen - 4), 4)
    for k in range(hclen):
        pos, acc, nb = _put_bits(out, pos, acc, nb, np.int64(cl_len[cl_order[k]]), 3)
    for k in range(ncl):
        s = cl_sym[k]
        pos, acc, nb = _put_bits(out, pos, acc, nb, np.int64(cl_code[s]), cl_len[s])
        if s == 17:
            pos, acc, nb = _put_bits(out, pos, acc, nb, np.int64(cl_ext[k]), 3)
        elif s == 18:
            pos, acc, nb = _put_bits(out, pos, acc, nb, np.int64(cl_ext[k]), 7)
    tables = (lit_code, lit_len, dist_code, dist_len, len_sym, len_nb, len_val, dist_sym, dist_nb, dist_val)
    if lit_only:
        pos = _put_tokens(out, pos, acc, nb, data, True, *tables)
    else:
        pos = _put_tokens(out, pos, acc, nb, tok[:ntok], False, *tables)
    return out[:pos]


@jit_inline
def _flush32(out, pos, acc, nb):
    """The bit writer's store: 32 bits to out[pos:pos + 4] when nb >= 32."""
    if nb >= 32:
        out[pos] = np.uint8(acc & np.uint64(0xFF))
        out[pos + 1] = np.uint8((acc >> np.uint64(8)) & np.uint64(0xFF))
        out[pos + 2] = np.uint8((acc >> np.uint64(16)) & np.uint64(0xFF))
        out[pos + 3] = np.uint8((acc >> np.uint64(24)) & np.uint64(0xFF))
        return pos + 4, acc >> np.uint64(32), nb - 32
    return pos, acc, nb


@jit
def _put_tokens(out, pos, acc, nb, tok, lit, lit_code, lit_len, dist_code, dist_len, len_sym, len_nb, len_val,
                dist_sym, dist_nb, dist_val):
    """The tokens (or, when `lit`, the bytes of tok as literals) and the end of block, Huffman
    coded after the bits pending in (acc, nb); returns the stream's end."""
    acc = np.uint64(acc)
    nb = np.int64(nb)
    for k in range(tok.shape[0]):
        t = np.int64(tok[k])
        if lit or t < 256:
            acc |= np.uint64(lit_code[t]) << np.uint64(nb)
            nb += lit_len[t]
        else:
            L = ((t - 256) >> 15) + MIN_MATCH
            s = len_sym[L]
            acc |= np.uint64(lit_code[s] | (len_val[L] << lit_len[s])) << np.uint64(nb)
            nb += lit_len[s] + len_nb[L]
            pos, acc, nb = _flush32(out, pos, acc, nb)
            d = ((t - 256) & 0x7FFF) + 1
            s = dist_sym[d]
            acc |= np.uint64(dist_code[s] | (dist_val[d] << dist_len[s])) << np.uint64(nb)
            nb += dist_len[s] + dist_nb[d]
        pos, acc, nb = _flush32(out, pos, acc, nb)
    acc |= np.uint64(lit_code[256]) << np.uint64(nb)
    nb += lit_len[256]
    while nb > 0:
        out[pos] = np.uint8(acc & np.uint64(0xFF))
        pos += 1
        acc >>= np.uint64(8)
        nb -= 8
    return pos

def deflate(data: np.ndarray, dists: tuple[int, ...]) -> bytes:
    """A raw deflate stream (no zlib header) of the bytes `data`, matching at `dists` only
    (none: Huffman coding alone, for noise)."""
    d = np.asarray([x for x in dists if 0 < x <= WINDOW], np.int64)
    return _deflate(np.ascontiguousarray(data, np.uint8).reshape(-1), d, _LEN_SYM, _LEN_NB, _LEN_VAL,
                    _DIST_SYM, _DIST_NB, _DIST_VAL, _CL_ORDER).tobytes()


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(body, zlib.crc32(kind)))


def encode_png(img: np.ndarray, dists: tuple[int, ...], filt: int = FILTER_NONE) -> bytes:
    """8-bit greyscale PNG of img (H, W) uint8: rows filtered by `filt` (FILTER_NONE /
    FILTER_SUB), deflated matching only at `dists`, which may name rows: -k is k rows up."""
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"encode_png takes (H, W) uint8 images, got {img.dtype} {img.shape}")
    H, W = img.shape
    raw = _filter_rows(np.ascontiguousarray(img), filt)
    row = W + 1
    comp = deflate(raw, tuple(-d * row if d < 0 else d for d in dists))
    idat = b"\x78\x01" + comp + struct.pack(">I", zlib.adler32(raw))
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, 0, 0, 0, 0))
            + _chunk(b"IDAT", idat) + _chunk(b"IEND", b""))


def png_bytes(img: np.ndarray, dists: tuple[int, ...], filt: int, cv2_params: list[int],
              kernel: bool | None = None) -> bytes:
    """The PNG of img: encode_png (kernel None = RSS_NUMBA), else cv2.imencode with
    cv2_params (the reference: the same decoded pixels)."""
    if use_kernels(kernel) and img.dtype == np.uint8 and img.ndim == 2:
        return encode_png(img, dists, filt)
    ok, buf = cv2.imencode(".png", img, cv2_params)
    if not ok:
        raise OSError("cv2 could not encode the PNG")
    return buf.tobytes()
