"""Tests of bimlabel_core.reports.visibility_report: verdicts per built element, and the written files."""

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from bimlabel_core.reports.visibility_report import (
    COLOURS_BGR,
    NO_DETECTION_VERDICTS,
    VERDICTS,
    bar_chart,
    has_detection_data,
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
    assert report.counts == {"detected": 2, "explained": 1, "suspicious": 1, "visible": 0, "not_visible": 0,
                             "built": 4, "photos": 2}
    assert report.detection_data and report.table.column("detection_data").to_pylist() == [True] * 4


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


def _unchecked(observation="2015-09-11", **kwargs):
    """The observation of _report without as-built data: nothing detected, because nothing checked."""
    return visibility_report(observation, IDS, BUILT, [False] * 5, VISIBLE, ifc_classes=["IfcWall"] * 5,
                             categories=["wall", "wall", "slab", "column", "beam"], **kwargs)


def test_without_detection_data_built_elements_are_visible_or_not_never_suspicious():
    report = _unchecked(detection_data=False)
    rows = {r["global_id"]: r["verdict"] for r in report.table.to_pylist()}
    assert rows == {"wall-seen": "visible", "wall-hidden": "not_visible", "slab-seen": "visible",
                    "beam-detected-hidden": "not_visible"}
    assert not report.detection_data and report.verdicts == NO_DETECTION_VERDICTS
    assert report.counts == {"detected": 0, "explained": 0, "suspicious": 0, "visible": 2, "not_visible": 2,
                             "built": 4, "photos": 2}
    assert report.table.column("detection_data").to_pylist() == [False] * 4


def test_nothing_detected_means_no_detection_data_unless_the_caller_knows_the_check_ran():
    assert not _unchecked().detection_data  # the default: detected alone cannot tell, so nothing is suspicious
    checked = _unchecked(detection_data=True)  # the check ran and confirmed none
    assert checked.counts["suspicious"] == 2 and checked.counts["explained"] == 2
    assert _report().detection_data  # something detected: there was a check
    with pytest.raises(ValueError, match="2015-06-26: built elements are detected, yet detection_data is False"):
        _report(detection_data=False)


def test_detection_data_is_an_as_built_status_among_the_states_reasons():
    assert has_detection_data(["due", "built", "not_due"])  # an as-built row, even if nothing is detected
    assert has_detection_data(["detected"]) and has_detection_data(["not_built", "due"])
    assert not has_detection_data(["due", "not_due", "no_schedule", "unscheduled", "temporary_on_site"])
    assert not has_detection_data([])


def test_the_markdown_and_chart_say_when_an_observation_has_no_detection_data(tmp_path):
    reports = [_report("2015-06-26"), _unchecked("2015-09-11", detection_data=False)]
    paths = write_visibility_summary(reports, tmp_path)
    markdown = paths["md"].read_text()
    assert "| 2015-06-26 | 2 | 4 | 2 | 1 | 1 |" in markdown  # the checked one as before
    assert "| 2015-09-11 | 2 | 4 | no as-built detection data | 2 | 2 |" in markdown
    assert "2015-09-11: suspicious" not in markdown
    assert pq.read_table(paths["parquet"]).column("detection_data").to_pylist() == [True] * 4 + [False] * 4
    image = cv2.imread(str(paths["png"]))
    for verdict in VERDICTS + NO_DETECTION_VERDICTS:  # both sets of bars and their legend
        assert np.any(np.all(image == np.array(_colour(verdict), np.uint8), axis=2)), verdict
    only_unchecked = bar_chart([reports[1]])
    for verdict in ("detected", "suspicious"):  # no such bars or legend entries (grey is also anti-aliased text)
        assert not np.any(np.all(only_unchecked == np.array(_colour(verdict), np.uint8), axis=2)), verdict


def test_the_chart_has_a_title_and_both_axis_labels():
    image = bar_chart([_report()])
    dark = np.all(image < 100, axis=2)
    assert dark[5:30, 10:300].any()  # the title above the plot
    assert dark[100:250, 5:30].any()  # the y axis label, turned, left of the ticks
    assert dark[image.shape[0] - 60:image.shape[0] - 35].any()  # the x axis label under the observations


def test_a_chart_drawn_by_an_earlier_version_is_redrawn_once(tmp_path):
    paths = write_visibility_report(_report(), tmp_path)
    paths["md"].write_text(paths["md"].read_text().replace("<!-- chart style 2 -->", "").rstrip() + "\n")
    paths["png"].write_bytes(b"an old chart")
    write_visibility_report(_report(), tmp_path)
    assert cv2.imread(str(paths["png"])) is not None
