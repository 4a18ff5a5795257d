"""Tests of bimlabel_core.reports.html_report (and its coco_stream and svg_charts): the one-page report of
an output folder, built here by hand with the files a run writes (COCO files with real RLE masks,
overlay JPEGs, the summary, the visibility and validation reports written by their own writers)."""

import json
import shutil
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from bimlabel_core.dataset.summary import dataset_summary
from bimlabel_core.reports.coco_stream import iter_coco_records, iter_json_members
from bimlabel_core.reports.html_report import html_report, write_html_report
from bimlabel_core.reports.visibility_report import (
    visibility_report,
    write_visibility_report,
    write_visibility_summary,
)
from bimlabel_core.validation.report import write_validation_report
from bimlabel_core.validation.validate import LabelRow, ValidationResult
from tests.ml_tools.tools import chromium, read_with

CATEGORIES = [{"id": 1, "name": "wall", "supercategory": "element"},
              {"id": 2, "name": "slab", "supercategory": "element"},
              {"id": 3, "name": "column", "supercategory": "element"}]
PHOTOS = {  # file_name -> split, overlay?, [(category id, GlobalId)]
    "2026-04-15/IMG_1.jpg": ("train", True, [(1, "2O2Fr$t4X7Zf8NOew3FLOH"), (2, "1hOSvn6df7F8_7GcBWlR72")]),
    "2026-04-15/IMG_2.jpg": ("val", False, [(1, "2O2Fr$t4X7Zf8NOew3FLOH")]),
    "2026-04-15/sub/IMG 3#a.jpg": ("test", True, [(3, "3cUkl32yn9qRSPvBJVyWYp")]),
    "2026-06-15/IMG_1.jpg": ("train", True, [(1, "2O2Fr$t4X7Zf8NOew3FLOH"), (3, "0BTBFw6f90Nfh9rP1dlXrr"),
                                             (2, "1hOSvn6df7F8_7GcBWlR72")]),
    "2026-06-15/IMG_9.jpg": ("train", False, [(2, "1hOSvn6df7F8_7GcBWlR72")]),
}
W, H = 64, 48


def _coco_files(dataset: Path) -> dict[str, dict]:
    """instances_{split}.json as bimlabel writes them (ids ascending across splits, compact one-line JSON)."""
    docs = {s: {"info": {"site": "demo"}, "licenses": [], "images": [], "annotations": [], "categories": CATEGORIES}
            for s in ("train", "val", "test")}
    ann_id = 0
    for image_id, (file_name, (split, _, labels)) in enumerate(sorted(PHOTOS.items()), start=1):
        docs[split]["images"].append({"id": image_id, "file_name": file_name, "width": W, "height": H,
                                      "observation_date": file_name[:10], "site": "demo"})
        for k, (category_id, guid) in enumerate(labels):
            ann_id += 1
            mask = np.zeros((H, W), np.uint8, order="F")
            mask[4 + 8 * k:12 + 8 * k, 5:40] = 1
            rle = mask_utils.encode(mask)
            rle["counts"] = rle["counts"].decode()
            visib = round(0.9 - 0.1 * k, 3)
            docs[split]["annotations"].append({
                "id": ann_id, "image_id": image_id, "category_id": category_id, "segmentation": rle,
                "area": int(mask.sum()), "bbox": [5, 4 + 8 * k, 35, 8], "iscrowd": 0, "ifc_guid": guid,
                "ifc_class": "IfcWall", "visib_fract": visib,
                "attributes": {"ifc_guid": guid, "ifc_class": "IfcWall", "visib_fract": visib}})
    for split, doc in docs.items():
        path = dataset / "annotations" / f"instances_{split}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    return docs


def _photos_and_overlays(dataset: Path) -> None:
    rng = np.random.default_rng(0)
    for file_name, (split, overlay, _) in PHOTOS.items():
        image = rng.integers(0, 255, (H, W, 3), np.uint8)
        targets = [dataset / "images" / split / file_name]
        if overlay:
            date, name = file_name.split("/", 1)
            targets.append(dataset / "overlays" / date / f"{name}.jpg")
        for target in targets:
            target.parent.mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(target), image)


def _visibility(report_dir: Path) -> None:
    ids = ["2O2Fr$t4X7Zf8NOew3FLOH", "1hOSvn6df7F8_7GcBWlR72", "3cUkl32yn9qRSPvBJVyWYp", "0BTBFw6f90Nfh9rP1dlXrr"]
    visible = {"IMG_1.jpg": {0: 300, 1: 120}, "IMG_2.jpg": {0: 50}}
    checked = visibility_report("2026-04-15", ids, [True, True, True, False], [True, False, False, False],
                                visible, detection_data=True)
    unchecked = visibility_report("2026-06-15", ids, [True] * 4, [False] * 4, visible, detection_data=False)
    for report in (checked, unchecked):
        write_visibility_report(report, report_dir / "visibility")
    write_visibility_summary([checked, unchecked], report_dir / "visibility")


def _validation(report_dir: Path) -> None:
    rows = tuple(LabelRow("2026-04-15/IMG_1.jpg", i, i if i < 5 else None, "wall", None, 400, p, iou, 0.5,
                          "iou" if i < 5 else "none", None, 420 if i < 5 else 0, round(400 * p))
                 for i, (p, iou) in enumerate([(0.99, 0.95), (0.97, 0.9), (0.8, 0.7), (0.95, 0.93), (0.5, 0.45),
                                               (0.0, 0.0)]))
    result = ValidationResult(rows, (), (("2026-04-15/IMG_1.jpg", "2026-04-15/IMG_1.jpg"),), (), (), 0.1, None)
    write_validation_report(result, report_dir)


@pytest.fixture
def site_out(tmp_path) -> Path:
    """OUT/demo with the dataset, the run report, the visibility report and the validation report."""
    site = tmp_path / "out" / "demo"
    docs = _coco_files(site / "dataset")
    _photos_and_overlays(site / "dataset")
    summary = dataset_summary(docs)
    (site / "dataset" / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    (site / "report").mkdir(parents=True)
    run = {"site": "demo", "observations": [
        {"date": "2026-04-15", "photos": 3, "labelled_photos": 3, "labels": 4, "failed": [], "skipped": []},
        {"date": "2026-06-15", "photos": 2, "labelled_photos": 2, "labels": 4, "failed": [["IMG_5.jpg", "x"]],
         "skipped": []}]}
    (site / "report" / "run.json").write_text(json.dumps(run, indent=1, sort_keys=True) + "\n")
    (site / "report" / "run.md").write_text("# bimlabel: site demo\n")
    _visibility(site / "report")
    _validation(site / "report")
    return site


class _Page(HTMLParser):
    """Every tag with its attributes, the text of each figure (with its img's src) and of each svg."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict]] = []
        self.figures: list[dict] = []
        self.svgs: list[dict] = []
        self._open: list[str] = []

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        self.tags.append((tag, attributes))
        if tag == "figure":
            self.figures.append({"src": None, "text": ""})
        elif tag == "img" and self.figures:
            self.figures[-1]["src"] = attributes["src"]
        elif tag == "svg":
            self.svgs.append({"id": attributes.get("id"), "title": "", "classes": {}, "text": ""})
        elif self.svgs and tag == "text" and "class" in attributes:
            self.svgs[-1]["classes"][attributes["class"]] = ""
        if tag not in ("img", "br", "meta", "link", "hr", "input"):  # void elements have no end tag
            self._open.append(tag)

    def handle_endtag(self, tag):
        if self._open and self._open[-1] == tag:
            self._open.pop()

    def handle_data(self, data):
        if self.figures and "figure" in self._open:
            self.figures[-1]["text"] += data
        if self.svgs and "svg" in self._open:
            svg = self.svgs[-1]
            svg["text"] += data
            if self._open[-1] == "title" and "rect" not in self._open and not svg["title"]:
                svg["title"] = data
            elif self._open[-1] == "text" and self.tags[-1][0] == "text":
                cls = self.tags[-1][1].get("class")
                if cls in svg["classes"]:
                    svg["classes"][cls] += data


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    page.close()
    return page


def _relative_links(page: _Page) -> list[str]:
    links = [a.get("src") or a.get("href") for _, a in page.tags if a.get("src") or a.get("href")]
    return [link for link in links if not urlparse(link).scheme and not link.startswith("#")]


def test_the_page_parses_and_every_relative_link_resolves_to_a_file_of_the_output(site_out):
    path = write_html_report(site_out)
    assert path == site_out / "report" / "index.html"
    text = path.read_text(encoding="utf-8")
    page = _parse(path)
    links = _relative_links(page)
    assert len(links) > 10
    for link in links:
        target = (path.parent / unquote(link)).resolve()
        assert target.is_file(), link
        assert site_out.resolve() in target.parents  # the output's own files, none copied
    assert "<script" not in text and "http://" not in text and "https://" not in text
    assert sorted(p.name for p in (site_out / "report").iterdir() if p.suffix == ".html") == ["index.html"]
    imgs = [a for tag, a in page.tags if tag == "img"]
    assert imgs and all(a["loading"] == "lazy" and a["width"] == "320" for a in imgs)


def test_the_gallery_shows_each_overlay_with_its_photos_labels(site_out):
    page = _parse(write_html_report(site_out))
    shown = {unquote(f["src"]): f["text"] for f in page.figures}
    expected = {f"../dataset/overlays/{name}.jpg": labels for name, (_, overlay, labels) in PHOTOS.items() if overlay}
    assert sorted(shown) == sorted(expected)  # the overlays that exist, photos without one are not shown
    names = {c["id"]: c["name"] for c in CATEGORIES}
    for src, labels in expected.items():
        for k, (category_id, guid) in enumerate(labels):
            assert guid in shown[src] and names[category_id] in shown[src]
            assert f"{0.9 - 0.1 * k:.3f}" in shown[src]  # its visib_fract
        others = {g for _, (_, _, ls) in PHOTOS.items() for _, g in ls} - {g for _, g in labels}
        assert not any(g in shown[src] for g in others), src  # and no other photo's
    links = [unquote(a["href"]) for tag, a in page.tags if tag == "a" and "images/" in a.get("href", "")]
    assert "../dataset/images/test/2026-04-15/sub/IMG 3#a.jpg" in links  # quoted, so '#' and ' ' survive


def test_the_gallery_shows_at_most_the_asked_number_of_overlays_per_observation(site_out):
    page = _parse(write_html_report(site_out, per_observation=1))
    assert sorted(unquote(f["src"]) for f in page.figures) == [
        "../dataset/overlays/2026-04-15/IMG_1.jpg.jpg", "../dataset/overlays/2026-06-15/IMG_1.jpg.jpg"]


def test_every_chart_has_a_title_and_axis_labels_and_the_bar_charts_a_legend(site_out):
    page = _parse(write_html_report(site_out))
    ids = [svg["id"] for svg in page.svgs]
    assert ids == ["labels-chart", "p_o-histogram", "iou-histogram", "precision-histogram", "visibility-2026-04-15",
                   "visibility-2026-06-15"]
    for svg in page.svgs:
        assert svg["title"].strip(), svg["id"]
        assert svg["classes"]["axis-label x-label"].strip() and svg["classes"]["axis-label y-label"].strip()
        assert svg["classes"].get("chart-title", "").strip() == svg["title"].strip()
    labels = page.svgs[0]
    assert (labels["classes"]["axis-label x-label"], labels["classes"]["axis-label y-label"]) == ("category", "labels")
    assert all(split in labels["text"] for split in ("train", "val", "test"))  # the legend
    visibility = page.svgs[4]
    assert (visibility["classes"]["axis-label x-label"], visibility["classes"]["axis-label y-label"]) == (
        "observation", "built elements")
    assert all(v in visibility["text"] for v in ("detected", "explained", "suspicious"))


def test_the_label_table_has_the_summarys_counts(site_out):
    text = html_report(site_out)
    # wall: 2 labels in train (IMG_1 twice), 1 in val, 0 in test
    assert "<tr><td>wall</td><td>1</td><td>2</td><td>1</td><td>0</td><td>3</td></tr>" in text


def test_the_same_output_gives_the_same_bytes_wherever_it_lies(site_out, tmp_path):
    first = write_html_report(site_out).read_bytes()
    assert write_html_report(site_out).read_bytes() == first
    moved = tmp_path / "elsewhere" / "demo"
    shutil.copytree(site_out, moved)
    (moved / "report" / "index.html").unlink()
    assert write_html_report(moved).read_bytes() == first


def test_a_rerun_with_the_same_files_keeps_the_page_and_a_changed_file_rewrites_it(site_out):
    path = write_html_report(site_out)
    stamp = path.stat().st_mtime_ns
    write_html_report(site_out)
    assert path.stat().st_mtime_ns == stamp  # nothing streamed again
    run = json.loads((site_out / "report" / "run.json").read_text())
    run["site"] = "renamed"
    (site_out / "report" / "run.json").write_text(json.dumps(run))
    assert "bimlabel: site renamed" in write_html_report(site_out).read_text()
    (site_out / "report" / "validation.json").unlink()
    assert 'id="validation"' not in write_html_report(site_out).read_text()


def test_the_validation_histograms_appear_only_with_a_validation_report(site_out):
    page = _parse(write_html_report(site_out))
    p_o = next(svg for svg in page.svgs if svg["id"] == "p_o-histogram")
    assert p_o["title"] == "p_o of 6 manual labels" and p_o["classes"]["axis-label x-label"] == "p_o"
    assert 'id="validation"' in html_report(site_out)
    (site_out / "report" / "validation.json").unlink()
    text = html_report(site_out)
    assert "histogram" not in text and 'id="validation"' not in text


def test_an_observation_without_detection_data_says_so_and_shows_visible_elements(site_out):
    page = _parse(write_html_report(site_out))
    unchecked = next(svg for svg in page.svgs if svg["id"] == "visibility-2026-06-15")
    assert "no as-built detection data" in unchecked["title"] and "no as-built detection data" in unchecked["text"]
    assert "not visible" in unchecked["text"] and "suspicious" not in unchecked["text"]
    checked = next(svg for svg in page.svgs if svg["id"] == "visibility-2026-04-15")
    assert "no as-built detection data" not in checked["text"]
    text = html_report(site_out)
    assert "<tr><td>2026-06-15</td><td>4</td><td>no as-built detection data: visible 2, not visible 2</td>" in text
    assert '<a href="visibility/visibility_2026-06-15.png">png</a>' in text


def test_a_folder_without_reports_still_gets_a_page(tmp_path):
    site = tmp_path / "demo"
    site.mkdir()
    text = write_html_report(site).read_text()
    assert "No dataset summary" in text and "No overlays" in text and "No visibility report" in text


# --- coco_stream ------------------------------------------------------------------------------------------

def test_the_stream_reads_what_json_reads_whatever_the_chunk_size(site_out):
    path = site_out / "dataset" / "annotations" / "instances_train.json"
    document = json.loads(path.read_text())
    for chunk in (1, 7, 64, 1 << 20):
        members: dict = {}
        for key, value in iter_json_members(path, chunk=chunk):
            if key in ("images", "annotations"):
                members.setdefault(key, []).append(value)
            else:
                members[key] = value
        assert members == document


def test_the_stream_reads_numbers_strings_and_nesting_cut_anywhere_by_the_chunks(tmp_path):
    document = {"info": {"n": -12.5e-3, "s": "a \\\" ü 🙂 ,]}"}, "images": [1.5, 2e-3, 10, -0.25, "x", None, True,
                [1, [2.0, {"k": 1e10}]], {"id": 7}], "licenses": [], "year": 2026}
    path = tmp_path / "odd.json"
    path.write_text(json.dumps(document, ensure_ascii=False), encoding="utf-8")
    for chunk in range(1, 24):
        members: dict = {}
        for key, value in iter_json_members(path, chunk=chunk):
            if key == "images":
                members.setdefault(key, []).append(value)
            else:
                members[key] = value
        assert members == {**document, "images": document["images"]}, chunk


def test_the_stream_keeps_only_the_chosen_images_and_their_annotations_in_either_order(tmp_path):
    document = {"annotations": [{"id": 1, "image_id": 2, "v": 1.5}, {"id": 2, "image_id": 1, "v": 10}],
                "categories": [{"id": 1, "name": "wall"}], "images": [{"id": 1, "file_name": "a"},
                                                                     {"id": 2, "file_name": "b"}]}
    for name, text in (("annotations_first.json", json.dumps(document, indent=2)),
                       ("images_first.json", json.dumps(dict(reversed(document.items()))))):
        (tmp_path / name).write_text(text)
        found = list(iter_coco_records(tmp_path / name, lambda image: image["file_name"] == "b"))
        assert sorted(found, key=str) == sorted([("images", {"id": 2, "file_name": "b"}),
                                                 ("annotations", {"id": 1, "image_id": 2, "v": 1.5}),
                                                 ("categories", [{"id": 1, "name": "wall"}])], key=str)
    (tmp_path / "cut.json").write_text('{"images": [{"id": 1}')
    with pytest.raises(ValueError, match=r"cut.json: expected one of"):
        list(iter_json_members(tmp_path / "cut.json", chunk=4))


# --- in a browser -----------------------------------------------------------------------------------------

def test_the_page_renders_in_a_browser_with_every_image_loaded(site_out):
    path = write_html_report(site_out)
    seen = read_with("browser", path, chromium())
    assert seen["title"] == "bimlabel report: demo" and seen["errors"] == [] and seen["failed"] == []
    assert seen["images"] and all(width > 0 for _, width in seen["images"]), seen["images"]
    assert seen["charts"] == 6 and seen["height_px"] > 1000


def test_a_visibility_table_from_before_the_detection_data_column_counts_as_checked(site_out):
    import pyarrow.parquet as pq

    from bimlabel_core.reports.html_report import read_visibility_counts

    path = site_out / "report" / "visibility" / "visibility_summary.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["detection_data"]), path)
    assert read_visibility_counts(path) == [
        ("2026-04-15", True, {"detected": 1, "explained": 1, "suspicious": 1}),
        ("2026-06-15", False, {"visible": 2, "not_visible": 2})]
