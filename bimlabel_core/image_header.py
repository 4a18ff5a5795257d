"""Photo sizes from file headers (JPEG, PNG), so labelling checks a photo without decoding its pixels."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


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
            if head.startswith(b"\xff\xd8"):
                fh.seek(-16, 2)
                if b"\xff\xd9" not in fh.read():
                    raise ValueError(f"{path}: truncated JPEG (no end-of-image marker)")
                fh.seek(2)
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


def read_photo(path: str | Path) -> np.ndarray:
    """The decoded photo (h, w, 3) uint8 BGR; ValueError naming the file when it cannot be decoded."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path}: the photo cannot be decoded (corrupt or not an image)")
    return image
