"""Tests of bimlabel_core.labels.batch_summary: the small file a rerun reads instead of a batch's records."""

import json
import re

import pytest

from bimlabel_core.labels.batch_summary import (
    RECORDS_FILE,
    SUMMARY_FILE,
    is_labelled_batch,
    labels_by_category,
    read_batch_summary,
    summarise_records,
    summary_bytes,
)

RECORDS = {
    "images": [
        {"name": "a.jpg", "width": 4, "height": 3, "ties": [],
         "labels": [{"element": 0, "category": "wall", "counts": "x1"},
                    {"element": 2, "category": "slab", "counts": "x2"}],
         "visible_px": {"GUID_A": 7, "GUID_C": 3}},
        {"name": "sub/b.jpg", "width": 4, "height": 3, "ties": [["GUID_A", "GUID_B", 5]],
         "labels": [{"element": 1, "category": "wall", "counts": "x3"}], "visible_px": {"GUID_B": 9}},
        {"name": "c.jpg", "width": 4, "height": 3, "labels": [], "visible_px": {}},
    ],
    "failed": [["d.jpg", "the photo is 8 x 6 px but its camera is 4 x 3 px"]],
}


def test_a_summary_counts_photos_labels_and_failures_and_keeps_visibility_and_ties():
    summary = summarise_records(RECORDS)
    assert summary["images"] == 3 and summary["labels"] == 3
    assert summary["labels_by_category"] == {"wall": 2, "slab": 1}
    assert summary["failed"] == RECORDS["failed"]
    assert summary["visible_px"] == {"a.jpg": {"GUID_A": 7, "GUID_C": 3}, "sub/b.jpg": {"GUID_B": 9}, "c.jpg": {}}
    assert summary["ties"] == {"sub/b.jpg": [["GUID_A", "GUID_B", 5]]}  # only photos with ties
    assert "counts" not in summary_bytes(RECORDS).decode()  # no masks in it


def test_the_summary_file_and_a_summary_of_old_records_agree(tmp_path):
    new, old = tmp_path / "new", tmp_path / "old"
    for folder in (new, old):
        folder.mkdir()
        (folder / RECORDS_FILE).write_text(json.dumps(RECORDS))
    (new / SUMMARY_FILE).write_bytes(summary_bytes(RECORDS))
    (new / RECORDS_FILE).write_text("not read")  # a summary in place: the records are not opened
    assert read_batch_summary(new) == read_batch_summary(old) == summarise_records(RECORDS)
    assert summary_bytes(RECORDS) == summary_bytes(json.loads(json.dumps(RECORDS)))


def test_labels_per_category_come_from_the_summary_or_from_the_records_of_an_older_one(tmp_path):
    new, old = tmp_path / "new", tmp_path / "old"
    for folder in (new, old):
        folder.mkdir()
        (folder / RECORDS_FILE).write_text(json.dumps(RECORDS))
    (new / SUMMARY_FILE).write_bytes(summary_bytes(RECORDS))
    older = summarise_records(RECORDS)
    del older["labels_by_category"]
    (old / SUMMARY_FILE).write_text(json.dumps(older))  # written before summaries counted categories
    assert labels_by_category(new) == labels_by_category(old) == {"wall": 2, "slab": 1}


def test_a_folder_is_a_labelled_batch_once_its_records_are_in_place(tmp_path):
    assert not is_labelled_batch(tmp_path)
    (tmp_path / RECORDS_FILE).write_text(json.dumps(RECORDS))
    assert is_labelled_batch(tmp_path)


@pytest.mark.parametrize("summary, records", [(None, None), (None, "{truncated"), ("[1, 2", None)])
def test_an_unreadable_batch_is_an_error_naming_the_file(tmp_path, summary, records):
    if summary is not None:
        (tmp_path / SUMMARY_FILE).write_text(summary)
    if records is not None:
        (tmp_path / RECORDS_FILE).write_text(records)
    name = SUMMARY_FILE if summary is not None else RECORDS_FILE
    with pytest.raises(ValueError, match=re.escape(f"{tmp_path / name}: ")):
        read_batch_summary(tmp_path)
