"""Read a bimlabel output folder with a machine-learning tool's own importer; print what it found as JSON.

Run in the tools' environment (.venv-mltools, install.sh), not in bimlabel's:
    python tests/ml_tools/read_output.py datumaro|supervision|ultralytics OUT/<name>
    python tests/ml_tools/read_output.py browser OUT/<name>/report/index.html CHROMIUM
Per image (keyed "<split>/<file_name>"): the GlobalIds and pixel counts of its masks as the tool holds
them; for ultralytics the label scan that training does (found, missing, empty, corrupt per split).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

SPLITS = ("train", "val", "test")


def datumaro_view(out: Path) -> dict:
    """Datumaro's coco_instances importer (CVAT's COCO import is built on it)."""
    import datumaro as dm
    from datumaro.components.annotation import AnnotationType, Mask, Polygon

    dataset = dm.Dataset.import_from(str(out / "dataset"), "coco_instances")
    names = dataset.categories()[AnnotationType.label]
    images = {}
    for item in dataset:
        by_id: dict[int, list] = {}  # a COCO annotation: a Mask (RLE) or a Polygon per part, and a twin Bbox
        for ann in item.annotations:
            if isinstance(ann, Mask | Polygon):
                entry = by_id.setdefault(ann.id, [ann.attributes.get("ifc_guid"), names[ann.label].name, None])
                if isinstance(ann, Mask):
                    entry[2] = int(ann.image.sum())
        path = Path(item.media.path)
        images[f"{item.subset}/{path.relative_to(out / 'dataset' / 'images' / item.subset)}"] = sorted(
            by_id.values(), key=lambda e: (e[0], e[1]))
    return {"images": images}


def supervision_view(out: Path) -> dict:
    """supervision's DetectionDataset.from_coco: masks and class names (it keeps no extra field)."""
    import supervision as sv

    images = {}
    for split in SPLITS:
        folder = out / "dataset" / "images" / split
        dataset = sv.DetectionDataset.from_coco(images_directory_path=str(folder),
                                                annotations_path=str(out / "dataset" / "annotations"
                                                                     / f"instances_{split}.json"),
                                                force_masks=True)
        for path, detections in dataset.annotations.items():
            key = f"{split}/{Path(path).relative_to(folder.resolve())}"
            images[key] = sorted([str(detections.data["class_name"][k]), int(detections.mask[k].sum())]
                                 for k in range(len(detections)))
    return {"images": images}


def ultralytics_view(out: Path) -> dict:
    """The label scan `yolo segment train data=yolo/data.yaml` does before training."""
    os.environ.setdefault("YOLO_OFFLINE", "1")
    from ultralytics.data import YOLODataset
    from ultralytics.data.utils import check_det_dataset

    class Scan(YOLODataset):
        """Keeps the counts (found, missing, empty, corrupt, total) that YOLODataset only logs."""

        last: dict | None = None

        def _load_or_scan_cache(self, cache_path, cache_hash):
            cache, exists = super()._load_or_scan_cache(cache_path, cache_hash)
            Scan.last = dict(zip(("found", "missing", "empty", "corrupt", "total"), cache["results"], strict=True),
                             msgs=list(cache["msgs"]))
            return cache, exists

    data = check_det_dataset(str(out / "yolo" / "data.yaml"), autodownload=False)
    report = {"nc": data["nc"], "names": {str(k): v for k, v in data["names"].items()}, "splits": {}}
    for split in SPLITS:
        if data.get(split):
            Scan(img_path=data[split], data=data, task="segment", imgsz=640, augment=False, cache=False,
                 prefix=f"{split}: ")
            report["splits"][split] = Scan.last
    return report


def browser_view(page_file: Path, chromium: str) -> dict:
    """The page opened in headless Chromium (Playwright): its title, every image's natural width once all
    have loaded, the charts, and the errors and failed requests on the way."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            errors, failed = [], []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.on("requestfailed", lambda request: failed.append(request.url))
            page.goto(page_file.as_uri())
            page.wait_for_load_state("load")
            page.evaluate("Array.from(document.images).forEach(i => { i.loading = 'eager'; })")  # no lazy waits
            page.wait_for_function("Array.from(document.images).every(i => i.complete)", timeout=60_000)
            images = page.evaluate("Array.from(document.images).map(i => [i.getAttribute('src'), i.naturalWidth])")
            links = page.evaluate("Array.from(document.links).map(a => a.getAttribute('href'))")
            return {"title": page.title(), "images": images, "links": links, "errors": errors, "failed": failed,
                    "charts": page.evaluate("document.querySelectorAll('svg.chart').length"),
                    "height_px": page.evaluate("document.body.scrollHeight")}
        finally:
            browser.close()


if __name__ == "__main__":
    tool, path = sys.argv[1], Path(sys.argv[2]).resolve()
    if tool == "browser":
        view = browser_view(path, sys.argv[3])
    else:
        view = {"datumaro": datumaro_view, "supervision": supervision_view, "ultralytics": ultralytics_view}[tool](path)
    print("RESULT " + json.dumps(view, sort_keys=True))
