"""Peak memory of the dataset writer (bimlabel_core.dataset.writer.write_dataset) against the number of
photos: synthetic labelled batch folders of 1,000 and 100,000 photos (quick: 1,000 and 10,000), each
dataset written in a fresh process; the goal is the large one's peak within 1.2x of the small one's.

A batch folder is what label_batch writes: records.json (LABELS_PER_PHOTO labels a photo, real COCO RLE
strings of random boxes made by pycocotools), summary.json, the two label PNGs per photo and an overlay
for a few photos. To save disk, every photo is a hard link to one small real JPEG in the benchmark's own
photo cache (so the manifests say images_in_cache: the writer hard-links them too), and every label
PNG to one PNG. Each child also reruns write_dataset with nothing changed (the reuse check: a stat per
listed file) and reports its time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import peak_rss_mb, write_result

WIDTH, HEIGHT = 320, 240
LABELS_PER_PHOTO = 30
BATCH_SIZE = 16
"""Photos per batch folder (RenderSettings.batch_size's default)."""
PHOTOS_PER_DATE = 1000
OVERLAYS_PER_DATE = 8
POOL = 600
"""Distinct labels (box, RLE, GlobalId) the photos draw theirs from."""
_GUID_CHARS = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_$"
CATEGORIES = ("column", "wall", "slab", "roof", "stair", "beam", "formwork")


def _label_pool(rng: np.random.Generator) -> list[dict]:
    """POOL labels of random boxes: RLE counts, area and box as pycocotools gives them."""
    from pycocotools import mask as mask_utils

    pool = []
    for k in range(POOL):
        mask = np.zeros((HEIGHT, WIDTH), np.uint8, order="F")
        x, y = int(rng.integers(0, WIDTH - 8)), int(rng.integers(0, HEIGHT - 8))
        w, h = int(rng.integers(4, WIDTH - x)), int(rng.integers(4, HEIGHT - y))
        mask[y:y + h, x:x + w] = 1
        mask[y + h // 3:y + h // 2, x + w // 3:x + w // 2] = 0  # a window: more runs
        rle = mask_utils.encode(mask)
        guid = "".join(_GUID_CHARS[int(v)] for v in rng.integers(0, 64, 22))
        pool.append({"element": k, "ifc_guid": guid, "ifc_class": "IfcWall", "category": CATEGORIES[k % 7],
                     "area_px": int(mask_utils.area(rle)), "bbox_xywh": [int(v) for v in mask_utils.toBbox(rle)],
                     "counts": rle["counts"].decode(), "px_count_all": int(mask_utils.area(rle)) + 100})
    return pool


def make_site(root: Path, photos: int) -> list[dict]:
    """Batch folders and photos for `photos` photos under root; the observation manifests."""
    import cv2

    from bimlabel_core.files.output_names import label_png_name, overlay_name
    from bimlabel_core.labels.batch_summary import summary_bytes

    rng = np.random.default_rng(0)
    pool = _label_pool(rng)
    ok_jpeg, jpeg_bytes = cv2.imencode(".jpg", rng.integers(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8))
    ok_png, png_bytes = cv2.imencode(".png", np.zeros((HEIGHT, WIDTH), np.uint8))
    if not (ok_jpeg and ok_png):
        raise ValueError("OpenCV could not encode the benchmark's photo or label PNG")
    manifests = []
    for d in range(max(1, photos // PHOTOS_PER_DATE)):
        date = f"2026-{1 + d // 28:02d}-{1 + d % 28:02d}"
        sources = root / "sources" / date  # one source file per date: ext4 allows 65,000 links to a file
        sources.mkdir(parents=True)
        jpeg, png = sources / "photo.jpg", sources / "label.png"
        jpeg.write_bytes(jpeg_bytes.tobytes())
        png.write_bytes(png_bytes.tobytes())
        images_dir = root / "cache" / "images" / date
        images_dir.mkdir(parents=True)
        names = [f"IMG_{k:06d}.jpg" for k in range(min(PHOTOS_PER_DATE, photos))]
        batches = []
        for start in range(0, len(names), BATCH_SIZE):
            folder = root / "cache" / "batches" / f"bench-{date}-{start // BATCH_SIZE:04d}"
            records = {"images": [], "failed": []}
            for name in names[start:start + BATCH_SIZE]:
                os.link(jpeg, images_dir / name)
                for kind in ("semantic", "instances"):
                    (folder / kind).mkdir(parents=True, exist_ok=True)
                    os.link(png, folder / kind / label_png_name(name))
                if start + len(records["images"]) < OVERLAYS_PER_DATE:
                    (folder / "overlays").mkdir(exist_ok=True)
                    os.link(jpeg, folder / "overlays" / overlay_name(name))
                chosen = sorted(rng.choice(POOL, LABELS_PER_PHOTO, replace=False))
                labels = [pool[k] for k in chosen]
                records["images"].append({"name": name, "width": WIDTH, "height": HEIGHT, "labels": labels,
                                          "visible_px": {lab["ifc_guid"]: lab["area_px"] for lab in labels},
                                          "ties": []})
            (folder / "records.json").write_text(json.dumps(records, sort_keys=True, separators=(",", ":")))
            (folder / "summary.json").write_bytes(summary_bytes(records))
            batches.append(str(folder))
        manifests.append({"date": date, "images_dir": str(images_dir), "batches": batches,
                          "images_in_cache": True})
    return manifests


def _child(manifests_path: str, site_out: str) -> None:
    """In a fresh process: write the dataset, then rerun with nothing changed; prints the figures."""
    from bimlabel_core.dataset.writer import DatasetSettings, write_dataset

    manifests = json.loads(Path(manifests_path).read_text())
    settings = DatasetSettings(categories=CATEGORIES)
    start = time.perf_counter()
    summary = write_dataset("bench", manifests, settings, Path(site_out))
    seconds = time.perf_counter() - start
    peak = peak_rss_mb()
    start = time.perf_counter()
    write_dataset("bench", manifests, settings, Path(site_out))
    rerun = time.perf_counter() - start
    print(json.dumps({"peak_rss_mb": round(peak, 1), "write_s": round(seconds, 2), "rerun_s": round(rerun, 4),
                      "images": sum(s["images"] for s in summary["splits"].values()),
                      "labels": sum(s["labels"] for s in summary["splits"].values())}))


def _measure(folder: Path, photos: int) -> dict:
    start = time.perf_counter()
    manifests = make_site(folder, photos)
    made = time.perf_counter() - start
    manifests_path = folder / "manifests.json"
    manifests_path.write_text(json.dumps(manifests))
    command = [sys.executable, "-m", "bench.dataset_memory", "--child", str(manifests_path), str(folder / "out")]
    done = subprocess.run(command, capture_output=True, text=True, check=True, timeout=3600,
                          cwd=Path(__file__).resolve().parents[1])
    figures = json.loads(done.stdout.strip().splitlines()[-1])
    figures["listed_files"] = 3 * figures["images"] + OVERLAYS_PER_DATE * len(manifests) + 5
    return {**figures, "make_site_s": round(made, 1)}


def bench_dataset_memory(quick: bool = False) -> Path:
    small, large = (1000, 10_000) if quick else (1000, 100_000)
    rows = {}
    for photos in (small, large):
        with tempfile.TemporaryDirectory() as folder:
            rows[str(photos)] = _measure(Path(folder), photos)
    ratio = rows[str(large)]["peak_rss_mb"] / rows[str(small)]["peak_rss_mb"]
    result = {"dataset_memory": {**rows, "peak_ratio": round(ratio, 3), "goal_ratio": 1.2,
                                 "within_goal": ratio <= 1.2},
              "note": f"write_dataset in a fresh process per size, peak RSS of that process (imports included); "
                      f"{LABELS_PER_PHOTO} labels per {WIDTH}x{HEIGHT} photo, batches of {BATCH_SIZE}, "
                      f"{PHOTOS_PER_DATE} photos per observation; rerun_s: the same call again (reuse check)"}
    return write_result("dataset_memory_quick" if quick else "dataset_memory", result)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        _child(sys.argv[2], sys.argv[3])
    else:
        print(json.dumps(json.loads(bench_dataset_memory(quick="--quick" in sys.argv).read_text()), indent=1))
