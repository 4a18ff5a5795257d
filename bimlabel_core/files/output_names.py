"""The names of the files made for a photo (label PNGs, overlay, crops), from its name in the
reconstruction.

A photo's output name is its whole file name, suffix included, so two photos that share a stem
(``x.jpg`` and ``x.png`` in one folder) never write the same file: ``semantic/x.jpg.png`` and
``semantic/x.png.png``. Sub-folders of the image folder are kept as sub-folders.
"""

from __future__ import annotations

from pathlib import PurePosixPath


def check_photo_name(name: str, where: str = "") -> str:
    """`name` when it is a relative posix path inside its folder (no '', '.', '..' parts, no leading
    '/', no backslash or NUL); ValueError naming `where` otherwise."""
    parts = name.split("/")
    if (not name or name.startswith("/") or "\\" in name or "\0" in name
            or any(p in ("", ".", "..") for p in parts)):
        prefix = f"{where}: " if where else ""
        raise ValueError(f"{prefix}photo name {name!r} is not a relative path inside the image folder")
    return name


def label_png_name(photo_name: str) -> str:
    """``<photo name>.png``: the relative path of the photo's semantic and instance PNGs."""
    return f"{check_photo_name(photo_name)}.png"


def overlay_name(photo_name: str) -> str:
    """``<photo name>.jpg``: the relative path of the photo's overlay JPEG."""
    return f"{check_photo_name(photo_name)}.jpg"


def crop_prefix(photo_name: str) -> str:
    """The flat prefix of the photo's crop files (``a/b.jpg`` -> ``a__b.jpg_``): crops of one category
    sit in one folder."""
    return "__".join(PurePosixPath(check_photo_name(photo_name)).parts) + "_"
