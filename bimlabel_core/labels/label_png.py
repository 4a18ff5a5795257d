"""Label images (one integer per pixel: a category or an instance id) encoded as PNG straight from the
renderer's element index buffer, without a full-frame image of the values in between.

A label image is a few flat regions per row. A row equal to the one above is stored with PNG's Up
filter (all zero bytes), any other with Sub, so a run of equal values becomes a run of zero bytes.
The zlib stream is made of deflate blocks of literals and distance-1 matches (what zlib's Z_RLE
strategy finds), found here from the runs of equal elements, so a row costs its runs, not its
bytes; each block has its own Huffman code, as zlib's. The Adler-32 sum is advanced a run at a time.
A photo's PNGs (semantic and instance) come from one pass over its element indices (bench/label_png.py
times it beside OpenCV's encoder).

Any PNG decoder reads the result (grayscale, 8 or 16 bits, 16-bit samples big-endian as PNG stores
them); its bytes depend only on the element indices and the table, so the same labels give the same
file.
"""

from __future__ import annotations

import struct
import zlib

import numba
import numpy as np
import numpy.typing as npt

ADLER_BASE = 65521
MAX_MATCH = 258
ROWS_PER_BLOCK = 256
"""Rows per deflate block (each with its own Huffman code)."""
_LENGTH_BASE = np.array([3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31, 35, 43, 51, 59, 67, 83, 99,
                         115, 131, 163, 195, 227, 258], np.int64)
_LENGTH_EXTRA = np.array([0] * 8 + [1] * 4 + [2] * 4 + [3] * 4 + [4] * 4 + [5] * 4 + [0], np.int64)
_CODE_LENGTH_ORDER = np.array([16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1, 15], np.int64)


def _length_symbols() -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Per match length 3..258 (RFC 1951 3.2.5): its symbol 257..285, its extra bits' value and count."""
    symbol, extra, n_extra = (np.zeros(MAX_MATCH + 1, np.int64) for _ in range(3))
    for length in range(3, MAX_MATCH + 1):
        k = 28 if length == MAX_MATCH else int(np.searchsorted(_LENGTH_BASE, length, side="right")) - 1
        symbol[length], extra[length], n_extra[length] = 257 + k, length - _LENGTH_BASE[k], _LENGTH_EXTRA[k]
    return symbol, extra, n_extra


LENGTH_SYMBOL, LENGTH_EXTRA, LENGTH_N_EXTRA = _length_symbols()


def encode_label_png(element_index: npt.ArrayLike, table: npt.NDArray, what: str = "table") -> bytes:
    """PNG of table[element_index] per pixel, 0 where element_index < 0.

    element_index : (H, W) integer element indices, -1 where no element is.
    table : 1-D uint8 (an 8-bit PNG) or uint16 (a 16-bit PNG) value per element index.
    ValueError (naming `what`) when the buffer holds an element the table has no entry for.
    """
    return encode_label_pngs(element_index, [table], [what])[0]


def encode_label_pngs(element_index: npt.ArrayLike, tables: list[npt.NDArray],
                      names: list[str] | None = None) -> list[bytes]:
    """One PNG per table (see encode_label_png), from a single pass over the element indices."""
    index = np.ascontiguousarray(element_index)
    if index.ndim != 2 or index.shape[0] == 0 or index.shape[1] == 0:
        raise ValueError(f"element_index must be a non-empty 2-D array, got shape {index.shape}")
    if index.dtype.kind not in "iu":
        raise ValueError(f"element_index must hold integers, got {index.dtype}")
    names = names or [f"table {k}" for k in range(len(tables))]
    tables = [np.ascontiguousarray(t) for t in tables]
    for table, what in zip(tables, names, strict=True):
        if table.ndim != 1 or table.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"{what} must be a 1-D uint8 or uint16 array")
    height, width = index.shape
    n_values = min(t.size for t in tables)
    values = np.zeros((len(tables), max(1, n_values)), np.int64)
    for k, table in enumerate(tables):
        values[k, :n_values] = table[:n_values]
    bpp = np.array([t.itemsize for t in tables], np.int64)
    row_bytes = width * 2 + 1
    # worst cases (a token a byte, 2 bytes of code a token): only the pages written are ever touched
    tokens = np.empty((len(tables), min(height, ROWS_PER_BLOCK) * row_bytes), np.int32)
    out = np.empty((len(tables), 2 * height * row_bytes + 1024 * (height // ROWS_PER_BLOCK + 1)), np.uint8)
    used = np.zeros(len(tables), np.int64)
    adler = np.zeros(len(tables), np.int64)
    if _deflate(index, values, n_values, bpp, tokens, out, used, adler) >= 0:
        top = int(index.max())
        table, what = next((t, w) for t, w in zip(tables, names, strict=True) if top >= t.size)
        raise ValueError(f"{what} has {table.size} entries but the buffer holds element {top}")
    pngs = []
    for k, table in enumerate(tables):
        stream = b"\x78\x01" + out[k, :used[k]].tobytes() + struct.pack(">I", int(adler[k]))
        header = struct.pack(">IIBBBBB", width, height, 8 * table.itemsize, 0, 0, 0, 0)
        pngs.append(b"".join([b"\x89PNG\r\n\x1a\n", _chunk(b"IHDR", header), _chunk(b"IDAT", stream),
                              _chunk(b"IEND", b"")]))
    return pngs


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


@numba.njit(cache=True, nogil=True)
def _deflate(index, values, n_values, bpp, tokens, out, used, adler):
    """Per table k (a row of values, bpp[k] bytes a pixel): the deflate stream of its filtered rows
    into out[k], used[k] its bytes, adler[k] the Adler-32 of the filtered rows. Returns -1, or the
    first row holding an element >= n_values."""
    height, width = index.shape
    n_tables = values.shape[0]
    words_per_row = (width + 7) // 8
    changed = np.zeros(words_per_row * 8, np.uint8)  # changed[c]: pixel c's element differs from c - 1's
    words = changed.view(np.uint64)
    starts, elements = np.empty(width + 1, np.int64), np.empty(width, np.int64)
    above_starts, above_elements = np.empty(width + 1, np.int64), np.empty(width, np.int64)
    n_above = 0
    pos, nbits, n = np.zeros(n_tables, np.int64), np.zeros(n_tables, np.int64), np.zeros(n_tables, np.int64)
    acc = np.zeros(n_tables, np.uint64)
    s1, s2 = np.ones(n_tables, np.int64), np.zeros(n_tables, np.int64)
    for r0 in range(0, height, ROWS_PER_BLOCK):
        r1 = min(height, r0 + ROWS_PER_BLOCK)
        n[:] = 0
        for r in range(r0, r1):
            row = index[r]
            flags = changed[1:width]
            left, right = row[:width - 1], row[1:]
            for c in range(width - 1):  # vectorised: no branch
                flags[c] = right[c] != left[c]
            runs = 1
            starts[0], elements[0] = 0, row[0]
            for w in range(words_per_row):
                if words[w] != 0:
                    for c in range(8 * w, min(8 * w + 8, width)):
                        if changed[c]:
                            starts[runs], elements[runs] = c, row[c]
                            runs += 1
            starts[runs] = width
            for j in range(runs):
                if elements[j] >= n_values:
                    return r
            same = r > 0 and runs == n_above
            j = 0
            while same and j < runs:
                same = starts[j] == above_starts[j] and elements[j] == above_elements[j]
                j += 1
            for k in range(n_tables):
                n[k], s1[k], s2[k] = _row_tokens(values[k], bpp[k], starts, elements, runs, width, same,
                                                 tokens[k], n[k], s1[k], s2[k])
            starts, above_starts = above_starts, starts
            elements, above_elements = above_elements, elements
            n_above = runs
        for k in range(n_tables):
            acc[k], nbits[k], pos[k] = _block(tokens[k], n[k], r1 == height, out[k], pos[k], acc[k], nbits[k])
    for k in range(n_tables):
        while nbits[k] > 0:  # the last bits, zero-padded to a whole byte
            out[k, pos[k]] = np.uint8(acc[k] & np.uint64(0xFF))
            pos[k] += 1
            acc[k] >>= np.uint64(8)
            nbits[k] -= 8
        used[k] = pos[k]
        adler[k] = (s2[k] << 16) | s1[k]
    return -1


@numba.njit(cache=True, nogil=True)
def _row_tokens(values, bpp, starts, elements, runs, width, same, tokens, n, s1, s2):
    """A row of `runs` runs of one element each (starts[j]..starts[j + 1]), filtered (Up when equal
    to the row above, else Sub), as tokens appended at tokens[n]: a literal byte (< 256) or 256 + a
    match length (distance 1). Returns (n, s1, s2) after it."""
    if same:
        tokens[n] = 2  # Up: every byte equals the byte above
        s1 = (s1 + 2) % ADLER_BASE
        s2 = (s2 + s1) % ADLER_BASE
        n = _zeros(tokens, n + 1, width * bpp)
        s2 = (s2 + width * bpp * s1) % ADLER_BASE
        return n, s1, s2
    tokens[n] = 1  # Sub: every byte minus the byte bpp before it
    n += 1
    s1 += 1
    s2 += s1
    zeros, previous = 0, 0
    for j in range(runs):
        e = elements[j]
        value = values[e] if e >= 0 else 0
        for b in range(bpp):  # the run's first pixel: its byte differences, high byte first
            shift = 8 * (bpp - 1 - b)
            byte = (((value >> shift) & 0xFF) - ((previous >> shift) & 0xFF)) & 0xFF
            if byte == 0:
                zeros += 1
                continue
            n = _zeros(tokens, n, zeros)
            s2 += zeros * s1
            zeros = 0
            tokens[n] = byte
            n += 1
            s1 += byte
            s2 += s1
        zeros += (starts[j + 1] - starts[j] - 1) * bpp  # the run's other pixels equal the one before
        previous = value
    n = _zeros(tokens, n, zeros)
    s2 += zeros * s1
    return n, s1 % ADLER_BASE, s2 % ADLER_BASE


@numba.njit(cache=True, nogil=True, inline="always")
def _zeros(tokens, n, count):
    """count zero bytes as tokens: a literal 0, then distance-1 matches (under 3 left: literals)."""
    if count == 0:
        return n
    tokens[n] = 0
    n += 1
    count -= 1
    while count >= 3:
        m = min(count, MAX_MATCH)
        if m == MAX_MATCH and 0 < count - m < 3:
            m = MAX_MATCH - 3  # leaves a match of 3 or 4, not stray literals
        tokens[n] = 256 + m
        n += 1
        count -= m
    for _ in range(count):
        tokens[n] = 0
        n += 1
    return n


@numba.njit(cache=True, nogil=True)
def _block(tokens, n, final, out, pos, acc, nbits):
    """tokens[:n] as one deflate block with a dynamic Huffman code (RFC 1951 3.2.7); the single distance
    code 0 (distance 1) has a one-bit code, as the RFC has it for one distance code."""
    freq = np.zeros(286, np.int64)
    for k in range(n):
        t = tokens[k]
        freq[t if t < 256 else LENGTH_SYMBOL[t - 256]] += 1
    freq[256] += 1  # end of block
    lengths = _huffman_lengths(freq, 15)
    codes = _canonical_codes(lengths)
    hlit = 257
    for symbol in range(257, 286):
        if lengths[symbol] > 0:
            hlit = symbol + 1
    sequence = np.zeros(hlit + 1, np.int64)
    sequence[:hlit] = lengths[:hlit]
    sequence[hlit] = 1  # the distance code's length
    cl_symbol = np.zeros(hlit + 1, np.int64)  # the code lengths, zero runs as symbols 17 and 18
    cl_extra = np.zeros(hlit + 1, np.int64)
    m, k = 0, 0
    while k < hlit + 1:
        run = 1
        if sequence[k] == 0:
            while k + run < hlit + 1 and sequence[k + run] == 0 and run < 138:
                run += 1
        if run >= 11:
            cl_symbol[m], cl_extra[m] = 18, run - 11
        elif run >= 3:
            cl_symbol[m], cl_extra[m] = 17, run - 3
        else:
            cl_symbol[m], run = sequence[k], 1
        m += 1
        k += run
    cl_freq = np.zeros(19, np.int64)
    for j in range(m):
        cl_freq[cl_symbol[j]] += 1
    cl_lengths = _huffman_lengths(cl_freq, 7)
    cl_codes = _canonical_codes(cl_lengths)
    hclen = 4
    for j in range(19):
        if cl_lengths[_CODE_LENGTH_ORDER[j]] > 0:
            hclen = max(hclen, j + 1)
    acc, nbits, pos = _put(acc, nbits, out, pos, (1 if final else 0) | (2 << 1), 3)  # BFINAL, BTYPE 10
    acc, nbits, pos = _put(acc, nbits, out, pos, hlit - 257, 5)
    acc, nbits, pos = _put(acc, nbits, out, pos, 0, 5)  # HDIST - 1: one distance code
    acc, nbits, pos = _put(acc, nbits, out, pos, hclen - 4, 4)
    for j in range(hclen):
        acc, nbits, pos = _put(acc, nbits, out, pos, cl_lengths[_CODE_LENGTH_ORDER[j]], 3)
    for j in range(m):
        symbol = cl_symbol[j]
        acc, nbits, pos = _put(acc, nbits, out, pos, cl_codes[symbol], cl_lengths[symbol])
        if symbol == 17:
            acc, nbits, pos = _put(acc, nbits, out, pos, cl_extra[j], 3)
        elif symbol == 18:
            acc, nbits, pos = _put(acc, nbits, out, pos, cl_extra[j], 7)
    for j in range(n):
        t = tokens[j]
        if t < 256:
            acc, nbits, pos = _put(acc, nbits, out, pos, codes[t], lengths[t])
        else:
            length = t - 256
            symbol = LENGTH_SYMBOL[length]
            acc, nbits, pos = _put(acc, nbits, out, pos, codes[symbol], lengths[symbol])
            acc, nbits, pos = _put(acc, nbits, out, pos, LENGTH_EXTRA[length], LENGTH_N_EXTRA[length])
            acc, nbits, pos = _put(acc, nbits, out, pos, 0, 1)  # distance code 0
    return _put(acc, nbits, out, pos, codes[256], lengths[256])


@numba.njit(cache=True, nogil=True, inline="always")
def _put(acc, nbits, out, pos, bits, n):
    """n bits (first in the lowest) onto the stream; whole bytes go out."""
    acc |= np.uint64(bits) << np.uint64(nbits)
    nbits += n
    while nbits >= 8:
        out[pos] = np.uint8(acc & np.uint64(0xFF))
        pos += 1
        acc >>= np.uint64(8)
        nbits -= 8
    return acc, nbits, pos


@numba.njit(cache=True, nogil=True)
def _huffman_lengths(freq, limit):
    """Huffman code lengths for freq (0: unused symbol), none over limit: built again from halved
    counts until the longest fits. At least two symbols get a code (a lone one is paired with
    another), so the code is complete."""
    n = freq.shape[0]
    weights = freq.copy()
    used = 0
    for s in range(n):
        used += weights[s] > 0
    if used < 2:
        for s in range(n):
            if weights[s] == 0:
                weights[s] = 1
                used += 1
                if used == 2:
                    break
    while True:
        lengths = _tree_depths(weights)
        if lengths.max() <= limit:
            return lengths
        for s in range(n):
            if weights[s] > 0:
                weights[s] = (weights[s] + 1) // 2


@numba.njit(cache=True, nogil=True)
def _tree_depths(weights):
    """Depth of every used leaf of a Huffman tree over weights (repeatedly merging the two lightest;
    ties broken by position, so the lengths depend on the counts only)."""
    n = weights.shape[0]
    total = 2 * n
    weight = np.zeros(total, np.int64)
    parent = np.full(total, -1, np.int64)
    alive = np.zeros(total, np.bool_)
    for s in range(n):
        if weights[s] > 0:
            weight[s], alive[s] = weights[s], True
    nodes = n
    while True:
        a, b = -1, -1
        for j in range(nodes):
            if alive[j]:
                if a < 0 or weight[j] < weight[a]:
                    a, b = j, a
                elif b < 0 or weight[j] < weight[b]:
                    b = j
        if b < 0:
            break
        weight[nodes] = weight[a] + weight[b]
        alive[nodes], alive[a], alive[b] = True, False, False
        parent[a], parent[b] = nodes, nodes
        nodes += 1
    lengths = np.zeros(n, np.int64)
    for s in range(n):
        if weights[s] > 0:
            depth, j = 0, s
            while parent[j] >= 0:
                depth += 1
                j = parent[j]
            lengths[s] = depth
    return lengths


@numba.njit(cache=True, nogil=True)
def _canonical_codes(lengths):
    """RFC 1951 3.2.2: the canonical code of every symbol with a length, bit-reversed for packing."""
    top = lengths.max()
    count = np.zeros(top + 2, np.int64)
    for length in lengths:
        if length > 0:
            count[length] += 1
    next_code = np.zeros(top + 2, np.int64)
    code = 0
    for bits in range(1, top + 1):
        code = (code + count[bits - 1]) << 1
        next_code[bits] = code
    codes = np.zeros(lengths.shape[0], np.int64)
    for s in range(lengths.shape[0]):
        length = lengths[s]
        if length > 0:
            value, reversed_value = next_code[length], 0
            next_code[length] += 1
            for _ in range(length):
                reversed_value = (reversed_value << 1) | (value & 1)
                value >>= 1
            codes[s] = reversed_value
    return codes
