"""Tests of bimlabel_core.reports.visibility_report: verdicts per built element, and the written files."""

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from bimlabel_core.reports.visibility_report import (
    VERDICTS,
    bar_chart,
    visibility_report,
    write_visibility_report,
    write_visibility_summary,
)

IDS = ["wall-seen", "wall-hidden", "slab-seen", "column-absent", "beam-detected-hidden"]
BUILT = [True, True, True, False, True]
DETECTED = [False, False, True, False, True]
VISIBLE = {"b.jpg": {0: 1200, 2: 50, 3: 999}, "a.jpg": {0: 300, 2: 4000, 1: 0}}


def _report(observation="2015-06-26", visible=VISIBLE, **kwargs):
    return visibility_report(observation, IDS, BUILT, DETECTED, visible, ifc_classes=["IfcWall"] * 5,
                             categories=["wall", "wall", "slab", "column", "beam"], **kwargs)


def test_built_elements_get_detected_explained_or_suspicious():
    report = _report()
    rows = {r["global_id"]: r for r in report.table.to_pylist()}
    # the absent column is not in the table
    assert list(rows) == ["wall-seen", "wall-hidden", "slab-seen", "beam-detected-hidden"]
    assert {g: r["verdict"] for g, r in rows.items()} == {
        "wall-seen": "suspicious", "wall-hidden": "explained", "slab-seen": "detected",
        "beam-detected-hidden": "detected"}
    assert (rows["wall-seen"]["photos_visible"], rows["wall-seen"]["max_visible_px"]) == (2, 1200)
    assert rows["wall-seen"]["total_visible_px"] == 1500 and rows["wall-hidden"]["photos_visible"] == 0
    assert report.counts == {"detected": 2, "explained": 1, "suspicious": 1, "built": 4, "photos": 2}


def test_a_minimum_visible_area_turns_a_glimpse_into_not_visible():
    rows = {r["global_id"]: r for r in _report(min_visible_px=500).table.to_pylist()}
    assert rows["slab-seen"]["photos_visible"] == 1 and rows["slab-seen"]["max_visible_px"] == 4000
    assert rows["wall-seen"]["photos_visible"] == 1


def test_elements_may_be_named_by_global_id_but_must_be_known():
    by_gid = _report(visible={"a.jpg": {"wall-seen": 10}})
    assert by_gid.counts["suspicious"] == 1
    with pytest.raises(ValueError, match=r"image 'a.jpg': element 'nobody' is not in the element table"):
        _report(visible={"a.jpg": {"nobody": 10}})
    with pytest.raises(ValueError, match="one entry per element"):
        visibility_report("x", IDS, BUILT[:2], DETECTED, {})


def test_the_report_is_written_as_parquet_csv_markdown_and_a_bar_chart(tmp_path):
    report = _report()
    paths = write_visibility_report(report, tmp_path / "report")
    assert sorted(p.name for p in (tmp_path / "report").iterdir()) == [
        f"visibility_2015-06-26.{ext}" for ext in ("csv", "md", "parquet", "png")]
    assert pq.read_table(paths["parquet"]).equals(report.table)
    lines = paths["csv"].read_text().splitlines()
    assert lines[0] == ",".join(report.table.column_names) and len(lines) == 5
    markdown = paths["md"].read_text()
    assert "| 2015-06-26 | 2 | 4 | 2 | 1 | 1 |" in markdown
    assert "| wall-seen | IfcWall | wall | 2 | 1200 |" in markdown
    image = cv2.imread(str(paths["png"]))
    assert image is not None and image.shape[2] == 3
    for verdict in VERDICTS:  # every verdict's colour is drawn
        assert np.any(np.all(image == np.array(_colour(verdict), np.uint8), axis=2))


def _colour(verdict):
    from bimlabel_core.reports.visibility_report import COLOURS_BGR

    return COLOURS_BGR[verdict]


def test_the_summary_has_every_observation_and_the_chart_is_deterministic(tmp_path):
    reports = [_report("2015-06-26"), _report("2015-09-11", visible={})]
    paths = write_visibility_summary(reports, tmp_path)
    table = pq.read_table(paths["parquet"])
    assert table.column("observation").to_pylist() == ["2015-06-26"] * 4 + ["2015-09-11"] * 4
    assert "| 2015-09-11 | 0 | 4 | 2 | 2 | 0 |" in paths["md"].read_text()
    np.testing.assert_array_equal(bar_chart(reports), bar_chart(reports))
    with pytest.raises(ValueError, match="at least one report"):
        bar_chart([])


def test_the_chart_is_redrawn_only_when_the_counts_it_shows_change(tmp_path):
    folder = tmp_path / "report"
    paths = write_visibility_report(_report(), folder)
    chart = paths["png"].read_bytes()
    paths["png"].write_bytes(b"left alone")  # a chart bimlabel would not redraw keeps whatever is there
    write_visibility_report(_report(), folder)
    assert paths["png"].read_bytes() == b"left alone"
    write_visibility_report(_report(visible={}), folder)  # other verdict counts: a new chart
    redrawn = cv2.imread(str(paths["png"]))
    assert redrawn is not None and paths["png"].read_bytes() != chart
    paths["png"].unlink()
    write_visibility_report(_report(), folder)  # a missing chart is drawn
    assert paths["png"].read_bytes() == chart
