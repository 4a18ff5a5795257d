"""A COCO file read record by record: its images and annotations one at a time, never the whole document.

A dataset of 100k photos has COCO files of gigabytes; the HTML report needs the records of a few photos.
The reader decodes one record at a time with the standard library's JSON decoder, from a buffer filled
a chunk at a time, so it holds one chunk and one record.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from typing import IO, Any

STREAMED = ("images", "annotations")
"""Top-level arrays whose items are handed out one by one."""
CHUNK_CHARS = 1 << 20


class _JsonReader:
    """JSON values decoded one at a time from a text file, with the buffer refilled as they need."""

    def __init__(self, fh: IO[str], where: str, chunk: int = CHUNK_CHARS):
        self._fh, self._where, self._chunk = fh, where, chunk
        self._buffer, self._pos, self._eof = "", 0, False
        self._decoder = json.JSONDecoder()

    def _fill(self) -> bool:
        """Append a chunk (dropping what is consumed); False at the end of the file."""
        data = "" if self._eof else self._fh.read(self._chunk)
        if not data:
            self._eof = True
            return False
        self._buffer = self._buffer[self._pos:] + data
        self._pos = 0
        return True

    def peek(self) -> str:
        """The next character that is not white space, "" at the end."""
        while True:
            while self._pos < len(self._buffer) and self._buffer[self._pos] in " \t\r\n":
                self._pos += 1
            if self._pos < len(self._buffer):
                return self._buffer[self._pos]
            if not self._fill():
                return ""

    def take(self, allowed: str) -> str:
        """Consume the next character, one of `allowed`."""
        char = self.peek()
        if not char or char not in allowed:
            raise ValueError(f"{self._where}: expected one of {allowed!r} at character {self._pos}, "
                             f"found {char or 'the end'!r}")
        self._pos += 1
        return char

    def value(self) -> Any:
        """The next JSON value. One that is not followed by a delimiter within the buffer is decoded again
        with more text: a number cut by the chunk's end ("1." of "1.5") decodes, to a wrong value."""
        self.peek()
        while True:
            try:
                value, end = self._decoder.raw_decode(self._buffer, self._pos)
                if (end < len(self._buffer) and self._buffer[end] in _DELIMITERS) or self._eof:
                    self._pos = end
                    return value
            except json.JSONDecodeError as exc:
                if self._eof:
                    raise ValueError(f"{self._where}: not JSON ({exc})") from None
            self._fill()


_DELIMITERS = frozenset(" \t\r\n,:]}")
"""What may follow a complete JSON value."""


def iter_json_members(path: str | os.PathLike, streamed: tuple[str, ...] = STREAMED,
                      chunk: int = CHUNK_CHARS) -> Iterator[tuple[str, Any]]:
    """(key, value) of each member of the file's top-level object, in file order; for a key in `streamed`
    whose value is an array, (key, item) for each item instead. `chunk`: characters read at a time."""
    with open(path, encoding="utf-8") as fh:
        reader = _JsonReader(fh, str(path), chunk)
        reader.take("{")
        if reader.peek() == "}":
            return
        while True:
            key = reader.value()
            reader.take(":")
            if key in streamed and reader.peek() == "[":
                reader.take("[")
                if reader.peek() == "]":
                    reader.take("]")
                else:
                    while True:
                        yield key, reader.value()
                        if reader.take(",]") == "]":
                            break
            else:
                yield key, reader.value()
            if reader.take(",}") == "}":
                return


def iter_coco_records(path: str | os.PathLike, keep_image: Callable[[dict], bool]) -> Iterator[tuple[str, Any]]:
    """("images", record) for each image that keep_image accepts, ("annotations", record) for each
    annotation of those images, and ("categories", [records]).

    One pass when the images come before the annotations (as bimlabel writes them); a file with its
    annotations first is read a second time for them.
    """
    kept: set[int] = set()
    images_seen = annotations_first = False
    for key, value in iter_json_members(path):
        if key == "images":
            images_seen = True
            if keep_image(value):
                kept.add(value["id"])
                yield key, value
        elif key == "annotations":
            if not images_seen:
                annotations_first = True
            elif value.get("image_id") in kept:
                yield key, value
        elif key == "categories":
            yield key, value
    if annotations_first:
        for key, value in iter_json_members(path, ("annotations", "images")):
            if key == "annotations" and value.get("image_id") in kept:
                yield key, value
