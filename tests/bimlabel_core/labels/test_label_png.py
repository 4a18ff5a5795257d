"""Label PNGs encoded from the element index buffer: decoded by libpng (OpenCV) and by zlib (which checks
the Adler-32 sum) to exactly table[element] per pixel, for every shape, run length and value."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from bimlabel_core.labels.label_png import (
    MAX_MATCH,
    ROWS_PER_BLOCK,
    _huffman_lengths,
    encode_label_png,
    encode_label_pngs,
)


def _expected(index: np.ndarray, table: np.ndarray) -> np.ndarray:
    looked_up = table[np.clip(index, 0, None)] if table.size else np.zeros(index.shape, table.dtype)
    return np.where(index >= 0, looked_up, 0).astype(table.dtype)


def _chunks(png: bytes) -> dict[bytes, bytes]:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    chunks, at = {}, 8
    while at < len(png):
        (length,), kind = struct.unpack(">I", png[at:at + 4]), png[at + 4:at + 8]
        data = png[at + 8:at + 8 + length]
        assert struct.unpack(">I", png[at + 8 + length:at + 12 + length])[0] == zlib.crc32(kind + data)
        chunks[kind] = chunks.get(kind, b"") + data
        at += 12 + length
    return chunks


def _check(index: np.ndarray, table: np.ndarray) -> bytes:
    png = encode_label_png(index, table)
    decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded is not None and decoded.dtype == table.dtype and decoded.shape == index.shape
    np.testing.assert_array_equal(decoded, _expected(index, table))
    raw = zlib.decompress(_chunks(png)[b"IDAT"])  # raises on a wrong Adler-32 sum or a broken stream
    np.testing.assert_array_equal(_unfiltered(raw, index.shape, table.itemsize), _expected(index, table))
    return png


def _unfiltered(raw: bytes, shape: tuple[int, int], bpp: int) -> np.ndarray:
    """PNG's filters None, Sub and Up undone in numpy (a second decoder, beside libpng)."""
    height, width = shape
    rows = np.frombuffer(raw, np.uint8).reshape(height, width * bpp + 1)
    out = np.zeros((height, width * bpp), np.uint8)
    for r in range(height):
        kind, data = rows[r, 0], rows[r, 1:]
        if kind == 0:
            out[r] = data
        elif kind == 1:
            out[r] = np.cumsum(data.reshape(width, bpp), axis=0, dtype=np.uint64).astype(np.uint8).reshape(-1)
        elif kind == 2:
            out[r] = data + (out[r - 1] if r else 0)
        else:
            raise AssertionError(f"row {r}: filter {kind} is not one this encoder writes")
    return out.view(">u2").astype(np.uint16) if bpp == 2 else out


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_random_buffers_decode_exactly(dtype):
    rng = np.random.default_rng(7)
    for _ in range(60):
        height, width, n = int(rng.integers(1, 80)), int(rng.integers(1, 600)), int(rng.integers(1, 30))
        if rng.random() < 0.3:  # every pixel its own run
            index = rng.integers(-1, n, (height, width)).astype(np.int32)
        else:  # long runs, rows often repeated (the Up filter), runs over the 258-byte match limit
            cuts = np.sort(rng.integers(0, width, int(rng.integers(0, 6))))
            rows = [np.repeat(rng.integers(-1, n, len(cuts) + 1), np.diff(np.r_[0, cuts, width]))
                    for _ in range(int(rng.integers(1, 4)))]
            index = np.stack([rows[int(k)] for k in rng.integers(0, len(rows), height)]).astype(np.int32)
        table = rng.integers(0, np.iinfo(dtype).max + 1, n).astype(dtype)
        _check(index, table)


def test_16_bit_values_across_a_byte_carry_and_negative_indices():
    # Sub works byte by byte: 0x00FF -> 0x0100 is (+1, +1), not the 16-bit difference (0, +1)
    index = np.array([[0, 1, 1, 2, -1, -5, 0], [0, 1, 1, 2, -1, -5, 0], [2, 2, 1, 0, 0, 0, 0]], np.int32)
    _check(index, np.array([0x00FF, 0x0100, 0xFFFF], np.uint16))
    _check(index, np.array([255, 1, 0], np.uint8))


def test_full_frame_runs_and_blocks():
    width = 3 * MAX_MATCH + 1
    index = np.zeros((ROWS_PER_BLOCK + 3, width), np.int32)  # two deflate blocks, one long run a row
    index[5:9, 100:] = 1
    _check(index, np.array([3, 500], np.uint16))
    _check(index[:1, :1], np.array([9], np.uint8))


def test_several_tables_in_one_pass_equal_one_at_a_time():
    rng = np.random.default_rng(3)
    index = np.repeat(rng.integers(-1, 12, (40, 9)), 37, axis=1).astype(np.int32)
    tables = [rng.integers(0, 256, 12).astype(np.uint8), rng.integers(0, 65536, 12).astype(np.uint16)]
    both = encode_label_pngs(index, tables)
    assert both == [encode_label_png(index, t) for t in tables]
    assert both == encode_label_pngs(index.copy(), [t.copy() for t in tables])  # deterministic bytes


def test_compresses_like_zlib():
    index = np.full((600, 900), -1, np.int32)
    for k in range(12):
        cv2.fillPoly(index, [np.array([[70 * k, 20], [70 * k + 300, 50 * k], [70 * k + 60, 590]], np.int32)], k)
    table = np.arange(1, 13, dtype=np.uint16) * 1000
    ours = len(_check(index, table))
    ok, theirs = cv2.imencode(".png", _expected(index, table))
    assert ok and ours <= 1.3 * len(theirs)


def test_code_lengths_stay_within_the_limit():
    fibonacci = [1, 1]
    while len(fibonacci) < 40:
        fibonacci.append(fibonacci[-1] + fibonacci[-2])
    lengths = _huffman_lengths(np.array(fibonacci, np.int64), 15)
    assert lengths.max() <= 15 and (lengths > 0).all()
    assert sum(2.0 ** -lengths) == pytest.approx(1.0)  # a complete prefix code
    single = _huffman_lengths(np.array([0, 0, 5], np.int64), 15)
    assert sorted(single[single > 0]) == [1, 1]


def test_bad_input_is_refused_with_the_table_named():
    index = np.array([[0, 3]], np.int32)
    with pytest.raises(ValueError, match="semantic ids has 2 entries but the buffer holds element 3"):
        encode_label_png(index, np.array([1, 2], np.uint8), "semantic ids")
    with pytest.raises(ValueError, match="uint8 or uint16"):
        encode_label_png(index, np.array([1, 2, 3, 4], np.int32))
    with pytest.raises(ValueError, match="2-D"):
        encode_label_png(np.zeros(4, np.int32), np.array([1], np.uint8))
