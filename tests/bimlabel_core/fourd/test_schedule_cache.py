"""Tests of bimlabel_core.fourd.schedule_cache: an IFC's 4D data is read once per model, a CSV every run."""

import shutil
from datetime import date

import pytest

from bimlabel_core.fourd.schedule import load_schedule, read_schedule_table
from bimlabel_core.fourd.schedule_cache import SOURCE_FILE, TABLE_FILE, schedule_table


@pytest.fixture
def ifc_4d(shared_data, tmp_path):
    path = tmp_path / "model" / "construction-scheduling-task.ifc"
    path.parent.mkdir()
    shutil.copy(shared_data / "ifc" / "samples" / path.name, path)
    return path


def _tasks(path):
    return {gid: read_schedule_table(path).tasks_for(gid) for gid in read_schedule_table(path).tasks}


def test_the_4d_data_of_an_ifc_is_read_once_per_digest_of_the_files(ifc_4d, tmp_path):
    cache = tmp_path / "cache"
    table = schedule_table(None, [ifc_4d], "digest-1", cache)
    expected = load_schedule(None, [ifc_4d])
    assert table == cache / TABLE_FILE and _tasks(table) == {g: expected.tasks_for(g) for g in expected.tasks}
    assert len(_tasks(table)) == 5
    written = table.stat().st_mtime_ns
    ifc_4d.unlink()  # the same digest: the table in the cache stands, the file is not opened again
    assert schedule_table(None, [ifc_4d], "digest-1", cache) == table
    assert table.stat().st_mtime_ns == written
    with pytest.raises(ValueError, match="construction-scheduling-task.ifc"):  # another digest: read again
        schedule_table(None, [ifc_4d], "digest-2", cache)
    assert not (cache / SOURCE_FILE).exists()


def test_a_model_without_4d_data_is_remembered_as_none(shared_data, tmp_path):
    duplex = tmp_path / "duplex.ifc"
    shutil.copy(shared_data / "ifc" / "samples" / "duplex.ifc", duplex)
    assert schedule_table(None, [duplex], "duplex", tmp_path / "cache") is None
    duplex.unlink()
    assert schedule_table(None, [duplex], "duplex", tmp_path / "cache") is None


def test_a_csv_is_read_every_run_and_wins_over_the_ifc(ifc_4d, tmp_path):
    cache = tmp_path / "cache"
    schedule_table(None, [ifc_4d], "digest-1", cache)
    gid = next(iter(load_schedule(None, [ifc_4d]).tasks))
    csv = tmp_path / "schedule.csv"
    csv.write_text(f"GlobalId,planned_start,planned_finish\n{gid},2030-01-01,2030-02-01\n")
    assert _tasks(schedule_table(csv, [ifc_4d], "digest-1", cache))[gid][0].start == date(2030, 1, 1)
    csv.write_text(f"GlobalId,planned_start,planned_finish\n{gid},2031-01-01,2031-02-01\n")
    assert _tasks(schedule_table(csv, [ifc_4d], "digest-1", cache))[gid][0].start == date(2031, 1, 1)
    # the CSV dropped from the site file: the IFC's own dates again, not the CSV's left in the cache
    assert _tasks(schedule_table(None, [ifc_4d], "digest-1", cache))[gid][0].start.year < 2030
