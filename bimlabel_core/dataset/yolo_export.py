"""The dataset as Ultralytics reads a YOLO segmentation dataset: OUT/<name>/yolo/ (CONTRACT.md).

    yolo/data.yaml                                  path (absolute), train, val, test, nc, names
    yolo/images/{split}/<date>/<photo>              linked to dataset/images/{split}/<date>/<photo>
    yolo/labels/{split}/<date>/<photo stem>.txt     "class x1 y1 x2 y2 ..." per part of each label

Ultralytics finds a photo's labels by replacing the last ``/images/`` of its path with ``/labels/`` and
its extension with ``.txt``, so labels mirror images, date folders included. Class ids count from 0 in
the category order of the COCO files (their ids ascending). Polygons pass through the centres of the
boundary pixels (labels.polygon_tracing): ``cv2.fillPoly`` of each line, times the image's width and
height, gives the element's visible mask back. A photo without labels gets an empty file (a background
image to Ultralytics, not a missing label).

An image is the dataset's own: a hard link to the dataset's copy, or, where the dataset links the
user's photo (``[dataset] photos = "symlink"``), a link to the same photo; never a hard link to a
user's photo.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from bimlabel_core.dataset.placement import place_image
from bimlabel_core.files.atomic_files import write_bytes_atomically

if TYPE_CHECKING:
    from bimlabel_core.labels.element_labels import ElementLabel

YOLO = "yolo"
"""OUT/<name>/yolo: the YOLO dataset, beside dataset/."""


def label_path(split: str, file_name: str) -> str:
    """The label file of a photo, relative to yolo/: labels/<split>/<file_name without its extension>.txt."""
    stem, _ = os.path.splitext(file_name)
    return f"labels/{split}/{stem}.txt"


def check_photo_names(file_names: Sequence[str]) -> None:
    """ValueError naming the photos Ultralytics would read the wrong labels for, whichever split they fall
    in: two photos of a date that differ only in their extension (one label file), or a photo in a folder
    named ``images`` (Ultralytics looks for its labels below that folder). `file_names` sorted."""
    for file_name in file_names:
        if "images" in Path(file_name).parts[:-1]:
            raise ValueError(f"photo {file_name} lies in a folder named 'images': Ultralytics would look for its "
                             "labels under that folder, not in yolo/labels/; rename the folder, or set "
                             "[dataset] yolo = false")
    seen: dict[str, str] = {}
    for file_name in file_names:
        other = seen.setdefault(os.path.splitext(file_name)[0], file_name)
        if other != file_name:
            raise ValueError(f"photos {other} and {file_name} would share a YOLO label file (Ultralytics finds "
                             "labels by the photo's name without its extension): rename one of them, or set "
                             "[dataset] yolo = false")


class YoloWriter:
    """Writes yolo/ (under a staging folder) photo by photo; data.yaml last, by close()."""

    def __init__(self, root: str | Path, final_root: str | Path, names: Sequence[str], class_of: Mapping[int, int],
                 splits: Sequence[str]):
        """root: where to write; final_root: where the folder will lie (data.yaml's `path`); names: the
        class names in class order; class_of: COCO category id -> class id."""
        self.root, self.final_root = Path(root), Path(final_root)
        self._names, self._class_of = list(names), dict(class_of)
        self._photos = dict.fromkeys(splits, 0)
        for split in self._photos:
            (self.root / "images" / split).mkdir(parents=True, exist_ok=True)
            (self.root / "labels" / split).mkdir(parents=True, exist_ok=True)

    def add_photo(self, split: str, file_name: str, dataset_image: Path, width_px: int, height_px: int,
                  labels: Sequence[tuple[int, ElementLabel]]) -> None:
        """One photo: its image (linked to dataset_image) and its label file. labels: (COCO category id,
        visible mask) pairs, in annotation order; a category not listed in the COCO files is an error."""
        from bimlabel_core.labels.polygon_tracing import yolo_segment_lines  # numba and OpenCV: only here

        lines = []
        for category_id, label in labels:
            if category_id not in self._class_of:
                raise ValueError(f"{file_name}: category id {category_id} is not one of the YOLO classes")
            lines += yolo_segment_lines(self._class_of[category_id], label, width_px, height_px)
        self._photos[split] += 1
        label_file = label_path(split, file_name)
        path = self.root / label_file
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(line + "\n" for line in lines), encoding="ascii")
        image = self.root / "images" / split / file_name
        if dataset_image.is_symlink():
            place_image(os.readlink(dataset_image), image, "symlink")
        else:
            place_image(dataset_image, image, "link")

    def close(self) -> Path:
        """Write data.yaml; returns its path. A split without photos is named with no folder (null), as
        Ultralytics skips it then (an empty folder it refuses)."""
        lines = [_path_line(self.final_root)]
        lines += [f"{split}: {_yaml_string(f'images/{split}' if n else None)}" for split, n in self._photos.items()]
        lines.append(f"nc: {len(self._names)}")
        lines.append("names:")
        lines += [f"  {k}: {_yaml_string(name)}" for k, name in enumerate(self._names)]
        return write_bytes_atomically(self.root / DATA_YAML, ("\n".join(lines) + "\n").encode("utf-8"))


def point_data_yaml_at(root: str | Path) -> None:
    """Make data.yaml's `path` (its first line) name `root` where the folder now lies, after the output
    folder moved and its dataset was kept as it was."""
    path = Path(root) / DATA_YAML
    first, _, rest = path.read_text(encoding="utf-8").partition("\n")
    if first != _path_line(Path(root)):
        write_bytes_atomically(path, (_path_line(Path(root)) + "\n" + rest).encode("utf-8"))


DATA_YAML = "data.yaml"


def _path_line(root: Path) -> str:
    return f"path: {_yaml_string(str(root.absolute()))}"


def _yaml_string(value: str | None) -> str:
    """A YAML double-quoted string (JSON's escapes are YAML's), any character kept as it is; null for None."""
    return json.dumps(value, ensure_ascii=False)
