"""Photo sizes from file headers (JPEG, PNG), and the check that a photo's pixels decode whole (at 1/8
scale, in grey: labelling needs the pixels only for overlays and crops, but a photo that does not decode
must not get labels)."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_SEGMENT_NAMES = {0xC4: "Huffman table (DHT)", 0xDA: "scan header (SOS)",
                  **dict.fromkeys(_JPEG_SOF, "frame header (SOF)")}


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) in pixels of a JPEG or PNG (header only), other formats by decoding.

    ValueError naming the file when it is missing, empty, truncated or not an image.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(32)
            if head.startswith(b"\x89PNG\r\n\x1a\n") and head[12:16] == b"IHDR":
                width, height = struct.unpack(">II", head[16:24])
                return int(width), int(height)
            if head.startswith(b"\xff\xd8"):  # truncation is check_photo_decodes's (data may follow EOI:
                fh.seek(2)                      # motion photos, maker trailers)
                return _jpeg_size(path, fh)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the photo: {exc.strerror or exc}") from None
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    return int(image.shape[1]), int(image.shape[0])


def _jpeg_size(path: Path, fh) -> tuple[int, int]:
    while True:
        marker = fh.read(2)
        if len(marker) < 2 or marker[0] != 0xFF:
            raise ValueError(f"{path}: corrupt JPEG (no frame header found)")
        kind = marker[1]
        if kind == 0xFF:  # fill byte
            fh.seek(-1, 1)
            continue
        if kind in (0xD8, 0x01) or 0xD0 <= kind <= 0xD7:
            continue
        length_bytes = fh.read(2)
        if len(length_bytes) < 2:
            raise ValueError(f"{path}: truncated JPEG")
        (length,) = struct.unpack(">H", length_bytes)
        if kind in _JPEG_SOF:
            data = fh.read(5)
            if len(data) < 5:
                raise ValueError(f"{path}: truncated JPEG")
            height, width = struct.unpack(">HH", data[1:5])
            if width == 0 or height == 0:
                raise ValueError(f"{path}: JPEG with zero size")
            return int(width), int(height)
        fh.seek(length - 2, 1)


def read_photo(path: str | Path, reduced: int = 1) -> np.ndarray:
    """The decoded photo (h, w, 3) uint8 BGR; ValueError naming the file when it cannot be decoded.
    reduced: 1, 2, 4 or 8: decoded at that fraction of its size, rounded up (JPEG decodes it at a
    fraction of the cost of the full size)."""
    import cv2

    flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
             8: cv2.IMREAD_REDUCED_COLOR_8}
    if reduced not in flags:
        raise ValueError(f"read_photo: reduced must be 1, 2, 4 or 8, got {reduced}")
    image = cv2.imread(str(path), flags[reduced])
    if image is None:
        raise ValueError(f"{path}: the photo cannot be decoded (corrupt or not an image)")
    return image


def check_photo_decodes(path: str | Path) -> None:
    """Decode the photo at 1/8 scale in grey (its pixels are not kept); ValueError naming the file when
    they cannot be decoded whole.

    JPEG: libjpeg-turbo (simplejpeg) with its warnings taken as errors, after a walk over the headers.
    libjpeg decodes a scan cut short (EOI appended) or garbled entropy data with a warning ("Corrupt
    JPEG data: premature end of data segment", "... extraneous bytes before marker") and fills the
    rest with grey, and OpenCV then returns an image: here every such photo is corrupt, and so is
    one libjpeg cannot decode at all (no scan, a bad Huffman or quantisation table). The 1/8 decode
    reads every Huffman code but skips most of the inverse DCT, so it costs a fraction of a full decode
    (bench/decode_check.py measures it). Other formats (PNG, TIFF, ...): OpenCV's
    reduced greyscale decode, which refuses what libpng or libtiff refuse (a bad IDAT CRC or zlib
    stream, missing data); it decodes at full size first, so it costs about a full decode.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the photo: {exc.strerror or exc}") from None
    if data.startswith(b"\xff\xd8"):
        _check_jpeg_decodes(path, data)
    else:
        _check_other_decodes(path, data)


def _check_jpeg_decodes(path: Path, data: bytes) -> None:
    import simplejpeg

    _check_jpeg_headers(path, data)
    if b"\xff\xd9" not in data:
        raise ValueError(f"{path}: truncated JPEG (no end-of-image marker)")
    try:
        colorspace = simplejpeg.decode_jpeg_header(data, strict=True)[2]
        simplejpeg.decode_jpeg(data, colorspace="CMYK" if colorspace in ("CMYK", "YCCK") else "GRAY",
                               min_height=1, min_width=1, strict=True)  # the smallest scale: 1/8
    except ValueError as exc:
        stray = _STRAY_BYTES_BEFORE_EOI.search(str(exc))
        if stray and int(stray.group(1)) <= MAX_STRAY_BYTES:
            return  # a few bytes between the last scan and the end marker: some cameras write them
        raise ValueError(f"{path}: the JPEG does not decode: {_one_line(str(exc))}") from None


MAX_STRAY_BYTES = 64
"""Stray bytes before the end marker that are padding, not a garbled scan (which leaves thousands)."""
_STRAY_BYTES_BEFORE_EOI = re.compile(r"(\d+) extraneous bytes before marker 0xd9", re.IGNORECASE)


def _check_other_decodes(path: Path, data: bytes) -> None:
    import cv2

    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
    except cv2.error as exc:
        raise ValueError(f"{path}: the photo does not decode: {_one_line(str(exc))}") from None
    if image is None or image.size == 0:
        raise ValueError(f"{path}: the photo does not decode (corrupt, truncated or not an image)")


def _one_line(text: str) -> str:
    return " ".join(text.split()) or "no reason given"


def _check_jpeg_headers(path: str | Path, data: bytes) -> None:
    """The segments of a JPEG from SOI to its first scan (SOS) are whole and consistent: lengths inside
    the file, a frame header (SOF) before the scan, Huffman tables (DHT) that libjpeg would accept.
    ValueError naming the file and the byte offset otherwise. Only the headers: the entropy-coded data
    is libjpeg's to check (check_photo_decodes)."""
    if not data.startswith(b"\xff\xd8"):
        raise ValueError(f"{path}: not a JPEG (no start-of-image marker)")
    pos, frame_seen = 2, False
    while True:
        while data[pos:pos + 2] == b"\xff\xff":
            pos += 1  # fill bytes before a marker
        if pos + 2 > len(data):
            raise ValueError(f"{path}: truncated JPEG: the headers end at byte {pos} before any scan (SOS)")
        if data[pos] != 0xFF:
            raise ValueError(f"{path}: corrupt JPEG: no marker at byte {pos} (0x{data[pos]:02x})")
        kind = data[pos + 1]
        if kind == 0xD9:
            raise ValueError(f"{path}: corrupt JPEG: end of image at byte {pos} before any scan (SOS)")
        if kind == 0x01 or 0xD0 <= kind <= 0xD8:  # markers without a length (TEM, RSTn, a second SOI)
            pos += 2
            continue
        if pos + 4 > len(data):
            raise ValueError(f"{path}: truncated JPEG: segment 0x{kind:02x} at byte {pos} has no length")
        where = f"{path}: corrupt JPEG: the {_SEGMENT_NAMES.get(kind, f'0x{kind:02x}')} segment at byte {pos}"
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        body = data[pos + 4:pos + 2 + length]
        if length < 2 or len(body) != length - 2:
            raise ValueError(f"{where} has length {length} but {len(data) - pos - 2} bytes are left")
        if kind == 0xC4:
            _check_huffman_tables(where, body)
        elif kind in _JPEG_SOF:
            _check_frame_header(where, body)
            frame_seen = True
        elif kind == 0xDA:
            if not frame_seen:
                raise ValueError(f"{where} comes before any frame header (SOF)")
            components = body[0] if body else 0
            if not 1 <= components <= 4 or len(body) != 4 + 2 * components:
                raise ValueError(f"{where} is malformed (length {length} for {components} components)")
            return
        pos += 2 + length


def _check_huffman_tables(where: str, body: bytes) -> None:
    """What libjpeg checks of a DHT segment (get_dht, jpeg_make_d_derived_tbl): each table's class and
    id, at most 256 symbols inside the segment, and canonical codes that fit their lengths (no code of
    all ones)."""
    pos = 0
    while pos < len(body):
        table_class, table_id = body[pos] >> 4, body[pos] & 0x0F
        counts = body[pos + 1:pos + 17]
        if len(counts) < 16:
            raise ValueError(f"{where}: a table cut short ({len(body) - pos} bytes left for its 17-byte head)")
        if table_class > 1 or table_id > 3:
            raise ValueError(f"{where}: bad table class/id 0x{body[pos]:02x}")
        total = sum(counts)
        if total > 256 or pos + 17 + total > len(body):
            raise ValueError(f"{where}: a table of {total} symbols does not fit its segment")
        code = 0
        for length, count in enumerate(counts, start=1):
            code += count
            if count and code >= 1 << length:
                raise ValueError(f"{where}: {count} codes of {length} bits overflow the code space")
            code <<= 1
        pos += 17 + total


def _check_frame_header(where: str, body: bytes) -> None:
    if len(body) < 6 or len(body) != 6 + 3 * body[5]:
        raise ValueError(f"{where} is malformed (length {len(body) + 2})")
    height, width = struct.unpack(">HH", body[1:5])
    if width == 0 or height == 0 or body[5] == 0:
        raise ValueError(f"{where} gives {width} x {height} px with {body[5]} components")
