"""image_header: photo sizes from headers, and the check that a photo's pixels decode whole, on real
JPEG, PNG and TIFF files made by OpenCV and then corrupted the ways a copy or a card goes wrong."""

import re
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from bimlabel_core.files.image_header import check_photo_decodes, image_size


def photo(width: int = 320, height: int = 240, seed: int = 0) -> np.ndarray:
    """A photo-like BGR image: smooth colour regions with a little noise (real entropy data)."""
    rng = np.random.default_rng(seed)
    image = cv2.resize(rng.integers(0, 256, (height // 8, width // 8, 3), dtype=np.uint8), (width, height),
                       interpolation=cv2.INTER_CUBIC)
    return cv2.add(image, rng.integers(0, 16, image.shape, dtype=np.uint8))


def encoded(image: np.ndarray, ext: str = ".jpg", params: tuple[int, ...] = ()) -> bytes:
    ok, data = cv2.imencode(ext, image, list(params))
    assert ok
    return data.tobytes()


def jpeg_segments(data: bytes) -> list[tuple[int, int, int]]:
    """(marker, offset, length) of each segment from SOI up to and including the first SOS."""
    pos, segments = 2, []
    while True:
        kind, (length,) = data[pos + 1], struct.unpack(">H", data[pos + 2:pos + 4])
        segments.append((kind, pos, length))
        if kind == 0xDA:
            return segments
        pos += 2 + length


def scan_start(data: bytes) -> int:
    """Offset of the first byte of entropy-coded data."""
    _, pos, length = jpeg_segments(data)[-1]
    return pos + 2 + length


def garbled_entropy_data(data: bytes, seed: int = 1) -> bytes:
    """A tenth of the entropy-coded data in the middle replaced by random bytes (no 0xFF, so no marker
    appears); headers and the end-of-image marker kept."""
    start, end = scan_start(data), len(data) - 2
    junk = np.random.default_rng(seed).integers(0, 255, (end - start) // 10, dtype=np.uint8).tobytes()
    middle = (start + end) // 2
    return data[:middle] + junk + data[middle + len(junk):]


def scan_truncated_at_half(data: bytes) -> bytes:
    """The scan cut in the middle with an end-of-image marker appended: what a half-copied file looks
    like to a check of the last bytes."""
    start = scan_start(data)
    return data[:start + (len(data) - 2 - start) // 2] + b"\xff\xd9"


def assert_refused(path: Path, reason: str) -> None:
    """check_photo_decodes(path) raises a ValueError whose message is the path, then `reason` (a regex)."""
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))}: {reason}"):
        check_photo_decodes(path)


def write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("variant, ext, params", [
    ("baseline", ".jpg", (cv2.IMWRITE_JPEG_QUALITY, 92)),
    ("progressive", ".jpg", (cv2.IMWRITE_JPEG_PROGRESSIVE, 1)),
    ("restart markers", ".jpg", (cv2.IMWRITE_JPEG_RST_INTERVAL, 3)),
    ("png", ".png", ()),
    ("tiff", ".tiff", ()),
])
def test_whole_photos_pass_the_decode_check(tmp_path, variant, ext, params):
    path = write(tmp_path, f"photo{ext}", encoded(photo(), ext, params))
    check_photo_decodes(path)
    assert image_size(path) == (320, 240)


def test_a_grey_jpeg_and_fill_bytes_before_the_end_marker_pass(tmp_path):
    check_photo_decodes(write(tmp_path, "grey.jpg", encoded(photo()[:, :, 0])))
    data = encoded(photo())
    check_photo_decodes(write(tmp_path, "fill.jpg", data[:-2] + b"\xff\xff\xff\xd9"))


def test_garbage_in_the_middle_of_the_entropy_data_is_refused(tmp_path):
    path = write(tmp_path, "garbage.jpg", garbled_entropy_data(encoded(photo())))
    # libjpeg only warns: OpenCV returns an image, and the header still gives the size
    assert cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None
    assert image_size(path) == (320, 240)
    assert_refused(path, "the JPEG does not decode: Corrupt JPEG data")


def test_garbage_in_a_jpeg_with_restart_markers_is_refused(tmp_path):
    data = encoded(photo(), ".jpg", (cv2.IMWRITE_JPEG_RST_INTERVAL, 3))
    path = write(tmp_path, "garbage.jpg", garbled_entropy_data(data))
    assert_refused(path, "the JPEG does not decode: Corrupt JPEG data")


def test_a_scan_cut_short_with_an_end_marker_appended_is_refused(tmp_path):
    path = write(tmp_path, "half.jpg", scan_truncated_at_half(encoded(photo())))
    assert image_size(path) == (320, 240)  # the end marker is there
    assert_refused(path, "the JPEG does not decode: Corrupt JPEG data: premature end")


def test_a_progressive_jpeg_cut_short_with_an_end_marker_is_refused(tmp_path):
    data = encoded(photo(), ".jpg", (cv2.IMWRITE_JPEG_PROGRESSIVE, 1))
    path = write(tmp_path, "half.jpg", data[:len(data) * 2 // 3] + b"\xff\xd9")
    assert_refused(path, "the JPEG does not decode: Corrupt JPEG data")


def test_a_jpeg_cut_without_an_end_marker_is_refused(tmp_path):
    data = encoded(photo())
    path = write(tmp_path, "cut.jpg", data[:len(data) // 2])
    assert_refused(path, "truncated JPEG \\(no end-of-image marker\\)")


def test_a_zeroed_huffman_table_is_refused_naming_its_segment(tmp_path):
    data = encoded(photo())
    _, pos, length = next(s for s in jpeg_segments(data) if s[0] == 0xC4)
    zeroed = data[:pos + 5] + bytes(length - 3) + data[pos + 2 + length:]  # counts and symbols, not the id
    path = write(tmp_path, "zeroed.jpg", zeroed)
    assert_refused(path, f"corrupt JPEG: the Huffman table \\(DHT\\) segment at byte {pos}")


def test_huffman_codes_that_overflow_their_lengths_are_refused_as_libjpeg_does(tmp_path):
    data = encoded(photo())
    _, pos, _ = next(s for s in jpeg_segments(data) if s[0] == 0xC4)
    counts = list(data[pos + 5:pos + 21])
    overflowing = [2] + [0] * 14 + [sum(counts) - 2]  # two 1-bit codes: the second is all ones
    path = write(tmp_path, "overflow.jpg", data[:pos + 5] + bytes(overflowing) + data[pos + 21:])
    assert cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8) is None
    assert_refused(path, "corrupt JPEG: the Huffman table .*2 codes of 1 bits overflow")


def test_a_jpeg_without_its_scan_header_is_refused(tmp_path):
    data = encoded(photo())
    _, pos, length = jpeg_segments(data)[-1]
    path = write(tmp_path, "no-sos.jpg", data[:pos] + data[pos + 2 + length:])
    assert_refused(path, f"corrupt JPEG: no marker at byte {pos}")


def test_a_jpeg_whose_headers_end_before_any_scan_is_refused(tmp_path):
    data = encoded(photo())
    path = write(tmp_path, "headers.jpg", data[:scan_start(data) - 5])
    assert_refused(path, "corrupt JPEG: the scan header \\(SOS\\) segment .* has length")


def test_a_jpeg_without_a_quantisation_table_is_refused(tmp_path):
    data = encoded(photo())
    _, pos, length = next(s for s in jpeg_segments(data) if s[0] == 0xDB)
    path = write(tmp_path, "no-dqt.jpg", data[:pos] + data[pos + 2 + length:])
    assert_refused(path, "the JPEG does not decode: Quantization table 0x00 was not")


def png_chunks(data: bytes) -> list[tuple[bytes, int, int]]:
    """(type, offset, data length) of each chunk."""
    pos, chunks = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        chunks.append((data[pos + 4:pos + 8], pos, length))
        pos += 12 + length
    return chunks


def png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def test_a_png_with_a_broken_idat_crc_is_refused(tmp_path):
    data = bytearray(encoded(photo(), ".png"))
    _, pos, length = next(c for c in png_chunks(bytes(data)) if c[0] == b"IDAT")
    data[pos + 8 + length] ^= 0xFF  # the first byte of its CRC
    path = write(tmp_path, "crc.png", bytes(data))
    assert image_size(path) == (320, 240)
    assert_refused(path, "the photo does not decode")


def test_a_png_with_a_broken_zlib_stream_and_a_right_crc_is_refused(tmp_path):
    data = encoded(photo(), ".png")
    chunks = png_chunks(data)
    _, pos, length = next(c for c in chunks if c[0] == b"IDAT")
    body = bytearray(data[pos + 8:pos + 8 + length])
    body[len(body) // 2:len(body) // 2 + 64] = np.random.default_rng(2).integers(0, 256, 64, np.uint8).tobytes()
    path = write(tmp_path, "zlib.png", data[:pos] + png_chunk(b"IDAT", bytes(body)) + data[pos + 12 + length:])
    assert_refused(path, "the photo does not decode")


def test_a_png_whose_image_data_is_cut_short_before_its_end_chunk_is_refused(tmp_path):
    data = encoded(photo(), ".png")
    idat = [c for c in png_chunks(data) if c[0] == b"IDAT"]
    _, first, _ = idat[0]
    stream = b"".join(data[pos + 8:pos + 8 + length] for _, pos, length in idat)
    path = write(tmp_path, "short.png", data[:first] + png_chunk(b"IDAT", stream[:len(stream) // 2])
                 + png_chunk(b"IEND", b""))
    assert_refused(path, "the photo does not decode")


def test_a_truncated_tiff_is_refused(tmp_path):
    data = encoded(photo(), ".tiff")
    path = write(tmp_path, "cut.tiff", data[:len(data) // 2])
    assert_refused(path, "the photo does not decode")


def test_a_missing_photo_is_refused_naming_it(tmp_path):
    assert_refused(tmp_path / "absent.jpg", "cannot read the photo")


def test_a_few_stray_bytes_before_the_end_marker_are_accepted(tmp_path):
    data = encoded(photo())
    path = write(tmp_path, "padded.jpg", data[:-2] + b"\x12\x34" + data[-2:])  # as some cameras write
    check_photo_decodes(path)


def test_a_jpeg_followed_by_other_data_is_a_photo(tmp_path):
    """Motion photos (an MP4 after the JPEG's end marker) and maker trailers decode as their JPEG."""
    path = write(tmp_path, "motion.jpg", encoded(photo()) + b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 40)
    assert image_size(path) == (320, 240)
    check_photo_decodes(path)
