"""Dataset assembly: train/val/test splits, image placement, label PNGs, overlays, crops and a summary.

Every file is written atomically (a temporary file in the same folder, then os.replace), and every
output depends only on its inputs and the seed, so a rerun writes identical files.
"""

from __future__ import annotations

import colorsys
import hashlib
import os
import shutil
import stat
import sys
from array import array
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from bimlabel_core.atomic_files import temporary_name, write_bytes_atomically
from bimlabel_core.label_png import encode_label_pngs
from bimlabel_core.labels import ElementLabel, IndexBuffer, decode_box

SPLITS = ("train", "val", "test")
SplitBy = Literal["image", "observation"]
AREA_RANGES = {"small": (0, 32**2), "medium": (32**2, 96**2), "large": (96**2, float("inf"))}
"""COCO's area ranges, pixels (pycocotools COCOeval.Params.areaRng)."""
SIDE_EDGES_PX = (0, 8, 16, 32, 64, 128, 256, 512, 1024, 2048)
"""Edges of the histogram of sqrt(area), pixels; the last bin is open."""


# --- splits -----------------------------------------------------------------------------------------

def assign_splits(image_keys: Sequence[str], groups: Sequence[str] | None = None,
                  ratios: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0,
                  split_by: SplitBy = "image") -> dict[str, str]:
    """key -> "train" | "val" | "test", seeded and independent of the input order (keys sorted).

    split_by="image" splits images one by one (groups are ignored); "observation" keeps each group
    (e.g. the observation date of each image) in one split, and ratios count groups. Units are ordered
    by a hash of (seed, unit), so adding images moves few others. Counts follow the ratios by largest
    remainder; then, when there are at least as many units as splits with a positive ratio, each of
    those gets one (3 images -> 1/1/1), and train always gets one when its ratio is positive.
    """
    keys = [str(k) for k in image_keys]
    splits = split_indices(keys, groups, ratios, seed, split_by)
    return dict(sorted(zip(keys, (SPLITS[i] for i in splits.tolist()), strict=True)))


def split_indices(image_keys: Sequence[str], groups: Sequence[str] | None = None,
                  ratios: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0,
                  split_by: SplitBy = "image") -> npt.NDArray[np.uint8]:
    """assign_splits as one byte per image, in the keys' order: 0 train, 1 val, 2 test (SPLITS). For
    many images: about 50 bytes an image while it works, where the dict takes a few hundred."""
    ratios_f = tuple(float(r) for r in ratios)
    if len(ratios_f) != 3 or min(ratios_f) < 0 or sum(ratios_f) <= 0:
        raise ValueError(f"ratios must be three numbers >= 0 with a positive sum, got {ratios}")
    if split_by == "image":
        units: Sequence[str] = image_keys
        unit_of_image = None
    elif split_by == "observation":
        if groups is None or len(groups) != len(image_keys):
            raise ValueError("split_by='observation' needs one group per image key")
        if len({str(k) for k in image_keys}) != len(image_keys):
            raise ValueError("image keys must be unique")
        units = sorted({str(g) for g in groups})
        position = {u: i for i, u in enumerate(units)}
        unit_of_image = np.fromiter((position[str(g)] for g in groups), np.int64, len(groups))
    else:
        raise ValueError(f"split_by must be 'image' or 'observation', got {split_by!r}")
    order = _hash_order(units, seed)
    split_of_unit = np.empty(len(units), np.uint8)
    split_of_unit[order] = np.repeat(np.arange(3, dtype=np.uint8), split_counts(len(units), ratios_f))
    return split_of_unit if unit_of_image is None else split_of_unit[unit_of_image]


def _hash_order(units: Sequence[str], seed: int) -> npt.NDArray[np.intp]:
    """Positions of the units sorted by _hash(seed, unit) (ValueError when two are equal)."""
    n = len(units)
    digests = bytearray(32 * n)
    for i, unit in enumerate(units):
        digests[32 * i:32 * i + 32] = _hash(seed, str(unit))
    # four big-endian 64-bit words per digest, compared word by word: the digests' byte order
    words = np.frombuffer(digests, ">u8").reshape(n, 4).astype(np.uint64)
    del digests
    order = np.lexsort((words[:, 3], words[:, 2], words[:, 1], words[:, 0]))
    first = words[order, 0]
    for k in np.flatnonzero(first[1:] == first[:-1]).tolist():
        if str(units[order[k]]) == str(units[order[k + 1]]):
            raise ValueError(f"image keys must be unique, repeated: {str(units[order[k]])!r}")
    return order


def split_counts(n: int, ratios: tuple[float, float, float]) -> tuple[int, int, int]:
    """How many of n units go to train, val and test (see assign_splits)."""
    if n <= 0:
        return 0, 0, 0
    total = sum(ratios)
    ideal = [n * r / total for r in ratios]
    counts = [int(np.floor(v)) for v in ideal]
    by_remainder = sorted(range(3), key=lambda i: (-(ideal[i] - counts[i]), i))
    for i in by_remainder[: n - sum(counts)]:
        counts[i] += 1
    positive = [i for i in range(3) if ratios[i] > 0]
    wanted = positive if n >= len(positive) else positive[:1]  # train first
    for i in wanted:
        if counts[i] == 0:
            donor = max(range(3), key=lambda j: (counts[j], -j))
            counts[donor] -= 1
            counts[i] += 1
    return counts[0], counts[1], counts[2]


def overlay_sample(image_keys: Sequence[str], n: int = 20, seed: int = 0) -> list[str]:
    """A seeded, order-independent sample of n image keys (sorted) to draw overlays for."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return sorted(sorted(set(image_keys), key=lambda k: (_hash(seed, k), k))[:n])


def _hash(seed: int, unit: str) -> bytes:
    """SHA-256 of (seed, unit): the bytes sort as their hex digest does, in half the memory."""
    return hashlib.sha256(f"{int(seed)}\0{unit}".encode()).digest()


# --- images -----------------------------------------------------------------------------------------

PlaceMode = Literal["copy", "symlink", "link"]
"""How place_image puts a file in the dataset: "copy" (a file of its own), "symlink" (an absolute
symbolic link to the source) or "link" (a hard link, for bimlabel's own cache files only)."""
FICLONE = 0x40049409
"""Linux's copy-on-write clone ioctl, _IOW(0x94, 9, int) in linux/fs.h (btrfs, XFS, bcachefs, ...)."""


def place_image(src: str | Path, dst: str | Path, mode: PlaceMode = "copy") -> Path:
    """Put the file src at dst, as `mode` says:

    "copy": a file of its own with src's bytes and modification time (a copy-on-write clone where the
    file system has them, see copy_file); editing it never edits src. For the user's photos.
    "symlink": an absolute symbolic link to src (as given, not resolved).
    "link": a hard link to src, or a copy when dst is on another file system: only for files that
    bimlabel itself made or fetched (its caches), never for a user's photos.

    Atomic (made under a temporary name beside dst, then renamed) and idempotent: nothing happens when
    dst already is what mode makes (is_copy_of src; the same link; src itself, or a copy of it, for "link").
    """
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise ValueError(f"{src}: no such image file")
    if mode not in ("copy", "symlink", "link"):
        raise ValueError(f"{dst}: place mode must be 'copy', 'symlink' or 'link', got {mode!r}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    target = os.path.abspath(src)
    if _already_placed(src, dst, mode, target):
        return dst
    tmp = temporary_name(dst)
    try:
        if mode == "copy":
            copy_file(src, tmp)
        elif mode == "symlink":
            os.symlink(target, tmp)
        else:
            try:
                os.link(src, tmp)
            except OSError:  # another file system (EXDEV) or one without hard links
                copy_file(src, tmp)
        os.replace(tmp, dst)
    finally:
        if os.path.lexists(tmp):
            tmp.unlink()
    return dst


def _already_placed(src: Path, dst: Path, mode: PlaceMode, target: str) -> bool:
    if not os.path.lexists(dst):
        return False
    if mode == "symlink":
        return dst.is_symlink() and os.readlink(dst) == target
    if dst.is_symlink():
        return False
    if mode == "link" and os.path.samefile(src, dst):
        return True
    return is_copy_of(dst, src)


def is_copy_of(path: str | Path, src: str | Path) -> bool:
    """Whether path is a regular file of its own (not a link, not src's inode) with src's size and
    modification time: what place_image(src, path, "copy") makes."""
    try:
        here, there = os.lstat(path), os.stat(src)
    except FileNotFoundError:
        return False
    return (stat.S_ISREG(here.st_mode) and (here.st_dev, here.st_ino) != (there.st_dev, there.st_ino)
            and here.st_size == there.st_size and here.st_mtime_ns == there.st_mtime_ns)


def copy_file(src: str | Path, dst: str | Path) -> Path:
    """Write the new file dst with src's bytes and modification time: a copy-on-write clone (Linux
    FICLONE) where the file system can make one, else a copy (shutil.copyfile: sendfile or
    copy_file_range where the platform has them). dst must not exist; its mode is the default one."""
    src, dst = Path(src), Path(dst)
    with open(src, "rb") as fin, open(dst, "xb") as fout:
        cloned = _clone(fin.fileno(), fout.fileno())
    if not cloned:
        shutil.copyfile(src, dst)
    status = os.stat(src)
    os.utime(dst, ns=(status.st_atime_ns, status.st_mtime_ns))
    return dst


def _clone(src_fd: int, dst_fd: int) -> bool:
    """Make dst_fd a copy-on-write clone of src_fd; False where the system or file system has none."""
    if not sys.platform.startswith("linux"):
        return False
    import fcntl  # POSIX only

    try:
        fcntl.ioctl(dst_fd, FICLONE, src_fd)
    except OSError:  # EOPNOTSUPP / EINVAL (ext4, tmpfs, ...), EXDEV (another file system)
        return False
    return True


def semantic_png_table(element_category_id: npt.ArrayLike) -> npt.NDArray:
    """The per-element table of a semantic PNG: uint8 while ids fit (<= 255 categories), else uint16."""
    table = np.asarray(element_category_id, np.int64)
    if table.ndim != 1 or (table.size and table.min() < 0) or (table.size and table.max() > 65535):
        raise ValueError("element_category_id must be a 1-D array of ids in [0, 65535]")
    return table.astype(np.uint8 if table.size == 0 or table.max() <= 255 else np.uint16)


def instance_png_table(instance_ids: Mapping[int, int], n_elements: int) -> npt.NDArray[np.uint16]:
    """The per-element table of an instance PNG (n_elements entries at least)."""
    table = np.zeros(max(n_elements, max(instance_ids, default=-1) + 1), np.uint16)
    for element, instance in instance_ids.items():
        if not 1 <= instance <= 65535 or element < 0:
            raise ValueError(f"element {element}: instance id must be in 1..65535, got {instance}")
        table[element] = instance
    return table


def write_semantic_png(element_index: IndexBuffer, element_category_id: npt.ArrayLike,
                       path: str | Path) -> Path:
    """Category id per pixel as a PNG: 0 background (no element, or an unlabelled one).

    element_category_id : (n_elements,) int, category id (>= 1) of each element index, 0 for elements
    that are not labelled. The PNG is uint8 while ids fit (<= 255 categories), else uint16.
    """
    return write_label_pngs(element_index, [(semantic_png_table(element_category_id), path)])[0]


def write_instance_png(element_index: IndexBuffer, instance_ids: Mapping[int, int], path: str | Path) -> Path:
    """Instance id per pixel as a 16-bit PNG: 0 background, else instance_ids[element].

    Use the 1-based position of the element's annotation within the image's annotations (in id order)
    so pixel value k is the k-th annotation; elements not in instance_ids (filtered out) are 0.
    """
    top = int(np.asarray(element_index).max(initial=-1)) + 1
    return write_label_pngs(element_index, [(instance_png_table(instance_ids, top), path)])[0]


def write_label_pngs(element_index: IndexBuffer, tables_and_paths: Sequence[tuple[npt.NDArray, str | Path]]
                     ) -> list[Path]:
    """A label PNG per (table, path), table[element] per pixel (0 where no element), from one pass over
    the buffer (bimlabel_core.label_png); each file written atomically."""
    names = [f"the table of {Path(path).name}" for _, path in tables_and_paths]
    pngs = encode_label_pngs(element_index, [table for table, _ in tables_and_paths], names)
    return [write_bytes_atomically(path, data) for (_, path), data in zip(tables_and_paths, pngs, strict=True)]


def _write_image(path: str | Path, image: npt.NDArray, ext: str, params: Sequence[int] = ()) -> Path:
    ok, encoded = cv2.imencode(ext, np.ascontiguousarray(image), list(params))
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode a {image.dtype} {image.shape} image as {ext}")
    return write_bytes_atomically(path, encoded.tobytes())


def _read_bgr(image_bgr_or_path: npt.NDArray[np.uint8] | str | Path) -> npt.NDArray[np.uint8]:
    if isinstance(image_bgr_or_path, (str, Path)):
        image = cv2.imread(str(image_bgr_or_path), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"{image_bgr_or_path}: not a readable image")
        return image
    image = np.asarray(image_bgr_or_path)
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (h, w, 3) uint8 BGR image, got {image.dtype} {image.shape}")
    return image


def _check_size(image: npt.NDArray, labels: Sequence[ElementLabel]) -> None:
    for label in labels:
        if label.size != image.shape[:2]:
            raise ValueError(f"element {label.element}: label size {label.size} is not the image's "
                             f"{image.shape[:2]}")


def element_colour(element: int) -> tuple[int, int, int]:
    """A bright BGR colour fixed by the element index (golden-ratio hues)."""
    hue = (int(element) * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.85, 1.0)
    return int(b * 255), int(g * 255), int(r * 255)


def overlay_caption(category: str, ifc_guid: str, guid_chars: int = 6) -> str:
    """'wall 2O2Fr$' : the category and the start of the GlobalId, as drawn on overlays."""
    return f"{category} {ifc_guid[:guid_chars]}"


def write_overlay_jpg(image_bgr_or_path: npt.NDArray[np.uint8] | str | Path, labels: Sequence[ElementLabel],
                      names: Sequence[str], path: str | Path, alpha: float = 0.45, quality: int = 90) -> Path:
    """A JPEG of the photo with each label's mask tinted (alpha), outlined and captioned with names[i]
    (e.g. overlay_caption(category, guid)) at its box's top-left corner. Masks are decoded per box."""
    image = _read_bgr(image_bgr_or_path).copy()
    if len(names) != len(labels):
        raise ValueError(f"{len(labels)} labels but {len(names)} names")
    _check_size(image, labels)
    thickness = max(1, round(max(image.shape[:2]) / 800))
    font_scale = max(0.4, max(image.shape[:2]) / 2000)
    for label in labels:
        crop, x0, y0 = decode_box(label)
        colour = element_colour(label.element)
        region = image[y0:y0 + crop.shape[0], x0:x0 + crop.shape[1]]
        paint = np.empty_like(region)
        paint[:] = colour
        # the tint over the label's box (OpenCV's blend, rounded), copied into the photo on the label's
        # mask in place: numpy's masked indexing of a large element's pixels took seconds per 20 MP photo
        cv2.copyTo(cv2.addWeighted(region, 1.0 - alpha, paint, alpha, 0.0), crop, region)
        contours, _ = cv2.findContours(crop, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(image, contours, -1, tuple(int(c) for c in colour), thickness, offset=(x0, y0))
    for label, name in zip(labels, names, strict=True):
        x, y = label.bbox_xywh[:2]
        (tw, th), base = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, font_scale, thickness)
        y_text = max(y, th + base)
        cv2.rectangle(image, (x, y_text - th - base), (x + tw, y_text), (0, 0, 0), cv2.FILLED)
        cv2.putText(image, name, (x, y_text - base), cv2.FONT_HERSHEY_SIMPLEX, font_scale,
                    element_colour(label.element), thickness, cv2.LINE_AA)
    return _write_image(path, image, ".jpg", (cv2.IMWRITE_JPEG_QUALITY, int(quality)))


def write_crops(image_bgr_or_path: npt.NDArray[np.uint8] | str | Path, labels: Sequence[ElementLabel],
                categories: Sequence[str], out_dir: str | Path, stem: str, keys: Sequence[str],
                margin: float = 0.1, quality: int = 90) -> list[Path]:
    """Write out_dir/crops/<category>/<stem>_<key>.jpg for each label: its box grown by margin x (w, h)
    on each side, clipped to the photo (the photo's pixels, not masked). keys are per-label names such as
    the GlobalId; '$' (legal in GlobalIds, awkward in shells) is written as '-'."""
    image = _read_bgr(image_bgr_or_path)
    if not len(labels) == len(categories) == len(keys):
        raise ValueError(f"{len(labels)} labels, {len(categories)} categories, {len(keys)} keys: must match")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    _check_size(image, labels)
    h, w = image.shape[:2]
    written = []
    for label, category, key in zip(labels, categories, keys, strict=True):
        x, y, bw, bh = label.bbox_xywh
        mx, my = round(margin * bw), round(margin * bh)
        x0, y0, x1, y1 = max(0, x - mx), max(0, y - my), min(w, x + bw + mx), min(h, y + bh + my)
        name = f"{stem}_{str(key).replace('$', '-')}.jpg"
        path = Path(out_dir) / "crops" / category / name
        jpeg = (cv2.IMWRITE_JPEG_QUALITY, int(quality))
        written.append(_write_image(path, image[y0:y1, x0:x1], ".jpg", jpeg))
    return written


# --- summary ----------------------------------------------------------------------------------------

SUMMARY_FIELDS = ("image_id", "category_id", "area", "visib_fract")
"""The annotation fields dataset_summary reads."""


def dataset_summary(coco_by_split: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Counts of a written dataset: per split, images and labels; per category and split, labels and
    images showing it; COCO area ranges; histograms of sqrt(area) (edges SIDE_EDGES_PX) and
    visib_fract (tenths). The COCO dicts in memory; SummaryCounter counts the same image by image."""
    splits = [s for s in SPLITS if s in coco_by_split] + sorted(set(coco_by_split) - set(SPLITS))
    names: dict[int, str] = {}
    for split in splits:
        for cat in coco_by_split[split].get("categories", []):
            names.setdefault(cat["id"], cat["name"])
    counter = SummaryCounter(names, splits)
    for split in splits:
        coco = coco_by_split[split]
        counter.add_images(split, len(coco.get("images", [])))
        by_image: dict[int, list] = {}
        for ann in coco.get("annotations", []):
            by_image.setdefault(ann["image_id"], []).append(ann)
        for anns in by_image.values():
            counter.add_labels(split, anns)
    return counter.summary()


class SummaryCounter:
    """dataset_summary's counts, gathered image by image while a dataset is written: it keeps counts and
    histograms, never the annotations (a few buffered areas and visible fractions at most)."""

    FLUSH_AT = 1 << 14
    """Buffered values per split that are binned at once (np.histogram per image would be slow)."""

    def __init__(self, category_names: Mapping[int, str], splits: Sequence[str] = SPLITS):
        self._names = dict(sorted(category_names.items()))
        self._splits = list(splits)
        self._counts = {s: {"images": 0, "images_with_labels": 0, "labels": 0} for s in self._splits}
        self._by_category = {s: {c: [0, 0] for c in self._names} for s in self._splits}  # labels, images
        self._ranges = {s: dict.fromkeys(AREA_RANGES, 0) for s in self._splits}
        self._side = {s: np.zeros(len(SIDE_EDGES_PX), np.int64) for s in self._splits}
        self._visib = {s: np.zeros(10, np.int64) for s in self._splits}
        self._pending = {s: (array("d"), array("d")) for s in self._splits}  # areas, visible fractions

    def add_images(self, split: str, count: int = 1) -> None:
        """Count `count` more images of `split` (with or without labels)."""
        self._check(split)
        self._counts[split]["images"] += count

    def add_labels(self, split: str, annotations: Sequence[Mapping[str, Any]]) -> None:
        """The annotations (category_id, area, visib_fract: SUMMARY_FIELDS) of one image of `split`."""
        self._check(split)
        if not annotations:
            return
        counts = self._counts[split]
        counts["images_with_labels"] += 1
        counts["labels"] += len(annotations)
        by_category = self._by_category[split]
        for cat_id in {a["category_id"] for a in annotations} & by_category.keys():
            by_category[cat_id][1] += 1
        areas, visibs = self._pending[split]
        for ann in annotations:
            if ann["category_id"] in by_category:
                by_category[ann["category_id"]][0] += 1
            areas.append(float(ann["area"]))
            visibs.append(float(ann.get("visib_fract", 1.0)))
        if len(areas) >= self.FLUSH_AT:
            self._flush(split)

    def summary(self) -> dict[str, Any]:
        """The summary (dataset_summary's dict) of everything counted so far."""
        out: dict[str, Any] = {"splits": {}, "categories": {}}
        for split in self._splits:
            self._flush(split)
            out["splits"][split] = {**self._counts[split], "area_ranges": dict(self._ranges[split]),
                                    "side_px_histogram": self._side[split].tolist(),
                                    "visib_fract_histogram": self._visib[split].tolist()}
        for cat_id, name in self._names.items():
            entry = out["categories"].setdefault(name, {"id": cat_id, "labels": {}, "images": {}})
            for split in self._splits:
                entry["labels"][split], entry["images"][split] = self._by_category[split][cat_id]
        out["side_px_edges"] = list(SIDE_EDGES_PX)
        out["empty_categories"] = [n for n, e in out["categories"].items() if sum(e["labels"].values()) == 0]
        return out

    def _check(self, split: str) -> None:
        if split not in self._counts:
            raise ValueError(f"split {split!r} is not one of {self._splits}")

    def _flush(self, split: str) -> None:
        areas, visibs = self._pending[split]
        area, visib = np.frombuffer(areas, float), np.frombuffer(visibs, float)
        for name, (lo, hi) in AREA_RANGES.items():
            self._ranges[split][name] += int(((area >= lo) & (area < hi)).sum())
        self._side[split] += np.histogram(np.sqrt(area), [*SIDE_EDGES_PX, np.inf])[0]
        self._visib[split] += np.histogram(visib, np.linspace(0, 1, 11))[0]
        del area, visib  # an array with views on it cannot shrink
        del areas[:], visibs[:]


def summary_markdown(summary: Mapping[str, Any]) -> str:
    """The summary as Markdown tables (splits, then categories)."""
    splits = list(summary["splits"])
    lines = ["| split | images | with labels | labels | small | medium | large |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for split in splits:
        s = summary["splits"][split]
        r = s["area_ranges"]
        lines.append(f"| {split} | {s['images']} | {s['images_with_labels']} | {s['labels']} | "
                     f"{r['small']} | {r['medium']} | {r['large']} |")
    lines += ["", "| id | category | " + " | ".join(f"{s} labels (images)" for s in splits) + " |",
              "|---:|---|" + "---:|" * len(splits)]
    for name, entry in summary["categories"].items():
        cells = " | ".join(f"{entry['labels'][s]} ({entry['images'][s]})" for s in splits)
        lines.append(f"| {entry['id']} | {name} | {cells} |")
    if summary.get("empty_categories"):
        lines += ["", "Categories without labels: " + ", ".join(summary["empty_categories"]) + "."]
    return "\n".join(lines) + "\n"
