"""What labelling writes per photo beside its records: label PNGs, the overlay JPEG, class crops.

Every file is written atomically, and depends only on its inputs, so a rerun writes identical files.
"""

from __future__ import annotations

import colorsys
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.labels.element_labels import ElementLabel, IndexBuffer, decode_box
from bimlabel_core.labels.label_png import encode_label_pngs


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
    the buffer (bimlabel_core.labels.label_png); each file written atomically."""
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

