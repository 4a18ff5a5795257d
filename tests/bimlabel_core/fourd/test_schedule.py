"""Tests of bimlabel_core.fourd.schedule: schedule.csv, IFC 4D data, MS Project XML, and element states."""

import csv
from collections import Counter
from datetime import date
from pathlib import Path

import ifcopenshell
import ifcopenshell.api.sequence
import ifcopenshell.guid
import pytest

from bimlabel_core.fourd.schedule import (
    Schedule,
    Task,
    element_states,
    has_ifc_schedule,
    load_schedule,
    merge_schedules,
    read_msproject_tasks,
    read_schedule_csv,
    schedule_from_ifc,
    schedule_from_msproject,
)
from bimlabel_core.synth.ifc_builder import ModelBuilder

OBSERVATIONS = (date(2015, 6, 26), date(2015, 9, 11))


@pytest.fixture(scope="module")
def root_csv(shared_data) -> Path:
    return shared_data / "schedule" / "schependomlaan" / "root_elements_4d.csv"


@pytest.fixture(scope="module")
def root_model(shared_data):
    from bimlabel_core.bim.ifc_model import read_models

    return read_models(sorted((shared_data / "ifc" / "schependomlaan").glob("ROOT-*.ifczip")))


def _due_per_class_by_hand(path: Path, on: date) -> Counter:
    """Independent count: per GlobalId the task with the earliest (start, finish); due if finish <= on."""
    first: dict[str, tuple[str, str, str]] = {}
    with open(path, newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            if row["planned_start"]:
                key = (row["planned_start"], row["planned_finish"], row["ifc_class"])
                first[row["GlobalId"]] = min(first.get(row["GlobalId"], key), key)
    return Counter(ifc_class for _, finish, ifc_class in first.values() if finish <= on.isoformat())


@pytest.mark.parametrize("on", OBSERVATIONS, ids=str)
def test_elements_due_per_ifc_class_match_a_count_from_the_csv(root_csv, root_model, on):
    schedule = read_schedule_csv(root_csv)
    states = element_states(root_model.column("global_id"), root_model.column("category"), on, schedule)
    due = Counter(c for c, r in zip(root_model.column("ifc_class"), states.reason, strict=True) if r == "due")
    assert due == _due_per_class_by_hand(root_csv, on)
    assert sum(due.values()) == {date(2015, 6, 26): 219, date(2015, 9, 11): 368}[on]


def test_elements_the_csv_lists_without_a_task_occlude_but_are_not_labelled(root_csv, root_model):
    states = element_states(root_model.column("global_id"), root_model.column("category"), OBSERVATIONS[0],
                            read_schedule_csv(root_csv))
    unscheduled = [i for i, r in enumerate(states.reason) if r == "unscheduled"]
    assert states.unscheduled == len(unscheduled) == 260
    assert states.exists[unscheduled].all() and not states.labelled[unscheduled].any()
    assert states.counts == {"due": 219, "not_due": 298, "unscheduled": 260}


def test_identical_rows_of_one_element_in_two_files_count_once(root_csv):
    schedule = read_schedule_csv(root_csv)
    tasks = schedule.tasks_for("0KNmVKmh519eKhcfjdm0L1")
    assert [(t.name, t.start.isoformat(), t.finish.isoformat()) for t in tasks] == [
        ("Metselwerk", "2015-07-09", "2015-07-21"), ("Afbouw", "2015-09-07", "2015-12-31")]


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(("text", "message"), [
    ("GlobalId,planned_start,planned_finish\nA,2015-06-01,2015-06-02\nB,2015-13-01,2015-06-02\n",
     r"schedule.csv:3: planned_start '2015-13-01' of B is not an ISO date"),
    ("GlobalId,planned_start\nA,2015-06-01\n", r"schedule.csv:1: missing column\(s\) planned_finish"),
    ("GlobalId,planned_start,planned_finish\nA,2015-06-05,2015-06-02\n", r"schedule.csv:2: planned_finish"),
    ("GlobalId,planned_start,planned_finish,temporary\nA,2015-06-01,2015-06-02,maybe\n",
     r"schedule.csv:2: temporary 'maybe'"),
])
def test_a_bad_schedule_csv_names_file_and_line(tmp_path, text, message):
    with pytest.raises(ValueError, match=message):
        read_schedule_csv(_write(tmp_path / "schedule.csv", text))


def test_the_sample_builds_the_slab_before_the_four_walls_in_their_sequence(shared_data):
    path = shared_data / "ifc" / "samples" / "construction-scheduling-task.ifc"
    assert has_ifc_schedule(path)
    schedule = schedule_from_ifc(path)
    file = ifcopenshell.open(str(path))
    slab = file.by_type("IfcSlab")[0].GlobalId
    walls = [w.GlobalId for w in sorted(file.by_type("IfcWall"), key=lambda w: w.Name)]
    finish = {g: schedule.tasks_for(g)[0].finish for g in [slab, *walls]}
    assert all(finish[slab] < finish[w] for w in walls)
    assert [finish[w] for w in walls] == sorted(finish[w] for w in walls) == [
        date(2010, 9, 21), date(2010, 9, 22), date(2010, 9, 23), date(2010, 9, 24)]
    # every FINISH_START IfcRelSequence between element tasks holds in the dates read
    output = {rel.RelatedObjects[0].id(): rel.RelatingProduct.GlobalId
              for rel in file.by_type("IfcRelAssignsToProduct")}
    pairs = [(output[r.RelatingProcess.id()], output[r.RelatedProcess.id()])
             for r in file.by_type("IfcRelSequence")]
    assert len(pairs) == 7 and all(finish[a] < finish[b] for a, b in pairs)
    ids = [slab, *walls]
    due = [element_states(ids, ["slab", *["wall"] * 4], date(2010, 9, d), schedule).labelled.tolist()
           for d in (19, 20, 22, 24)]
    assert due == [[False] * 5, [True] + [False] * 4, [True] * 3 + [False] * 2, [True] * 5]


def test_a_file_without_4d_data_has_no_schedule_and_raises_when_asked(shared_data):
    path = shared_data / "ifc" / "samples" / "duplex.ifc"
    assert not has_ifc_schedule(path)
    with pytest.raises(ValueError, match=r"duplex.ifc: the file holds no 4D data"):
        schedule_from_ifc(path)
    assert load_schedule(None, [path]) is None


def _model_with_tasks():
    """A wall built by a nested task without dates, a slab by start + work-time duration, a column by
    actual dates; links both ways."""
    builder = ModelBuilder.new()
    wall = builder.box("IfcWall", "Wall", (0, 0, 0), (4, 0.2, 3))
    slab = builder.box("IfcSlab", "Slab", (0, 0, -0.2), (4, 4, 0.2))
    column = builder.box("IfcColumn", "Column", (0, 0, 0), (0.3, 0.3, 3))
    file = builder.file
    work_schedule = ifcopenshell.api.sequence.add_work_schedule(file, name="Plan")
    parent = ifcopenshell.api.sequence.add_task(file, work_schedule=work_schedule, name="Level 0")
    time = ifcopenshell.api.sequence.add_task_time(file, task=parent)
    time.ScheduleStart, time.ScheduleFinish = "2024-03-04T08:00:00", "2024-03-15T16:00:00"
    child = ifcopenshell.api.sequence.add_task(file, parent_task=parent, name="Walls")
    ifcopenshell.api.sequence.assign_process(file, relating_process=child, related_object=wall)
    pour = ifcopenshell.api.sequence.add_task(file, parent_task=parent, name="Slab")
    time = ifcopenshell.api.sequence.add_task_time(file, task=pour)
    time.ScheduleStart, time.ScheduleDuration, time.DurationType = "2024-03-07T08:00:00", "PT24H", "WORKTIME"
    ifcopenshell.api.sequence.assign_product(file, relating_product=slab, related_object=pour)
    erect = ifcopenshell.api.sequence.add_task(file, parent_task=parent, name="Column")
    time = ifcopenshell.api.sequence.add_task_time(file, task=erect)
    time.ScheduleStart, time.ScheduleFinish = "2024-03-05T08:00:00", "2024-03-05T16:00:00"
    time.ActualStart, time.ActualFinish = "2024-03-11T08:00:00", "2024-03-12T16:00:00"
    ifcopenshell.api.sequence.assign_product(file, relating_product=column, related_object=erect)
    return file, wall.GlobalId, slab.GlobalId, column.GlobalId


def test_nested_tasks_inherit_dates_and_a_work_time_duration_gives_the_finish():
    file, wall, slab, column = _model_with_tasks()
    schedule = schedule_from_ifc(file)
    assert schedule.tasks_for(wall) == (Task(date(2024, 3, 4), date(2024, 3, 15), "Walls"),)
    # Thursday + 24 working hours = three 8-hour days, over the weekend: Thursday, Friday, Monday
    assert schedule.tasks_for(slab) == (Task(date(2024, 3, 7), date(2024, 3, 11), "Slab"),)
    assert schedule.tasks_for(column)[0].finish == date(2024, 3, 5)


def test_actual_times_replace_the_planned_ones_when_asked():
    file, wall, _, column = _model_with_tasks()
    schedule = schedule_from_ifc(file, times="actual")
    assert schedule.tasks_for(column) == (Task(date(2024, 3, 11), date(2024, 3, 12), "Column"),)
    assert schedule.tasks_for(wall)[0].finish == date(2024, 3, 15)  # no actual dates: the planned ones


def test_a_task_linked_to_a_storey_applies_to_its_elements_without_tasks():
    builder = ModelBuilder.new()
    wall = builder.box("IfcWall", "Wall", (0, 0, 0), (4, 0.2, 3))
    task = ifcopenshell.api.sequence.add_task(
        builder.file, work_schedule=ifcopenshell.api.sequence.add_work_schedule(builder.file), name="Storey")
    time = ifcopenshell.api.sequence.add_task_time(builder.file, task=task)
    time.ScheduleStart, time.ScheduleFinish = "2024-05-02", "2024-05-03"
    ifcopenshell.api.sequence.assign_product(builder.file, relating_product=builder.storey,
                                             related_object=task)
    assert schedule_from_ifc(builder.file).tasks_for(wall.GlobalId)[0].finish == date(2024, 5, 3)


def test_a_later_element_is_neither_labelled_nor_there_and_a_built_one_occludes_unlabelled():
    schedule = Schedule({
        "early": (Task(date(2024, 1, 1), date(2024, 1, 10), "pour"),),
        "late": (Task(date(2024, 3, 1), date(2024, 3, 10), "pour"),),
        "checked": (Task(date(2024, 1, 1), date(2024, 1, 10), "pour"),),
        "gone": (Task(date(2024, 1, 1), date(2024, 1, 10), "pour"),),
        "listed": (),
    })
    ids = ["early", "late", "checked", "gone", "listed", "unlisted", "seen", "unmapped"]
    as_built = {"checked": "built", "gone": "not_built", "seen": "detected", "stranger": "built"}
    states = element_states(ids, ["wall"] * 7 + [""], date(2024, 2, 1), schedule, as_built)
    assert states.reason == ("due", "not_due", "built", "not_built", "unscheduled", "unscheduled",
                             "detected", "unscheduled")
    assert states.exists.tolist() == [True, False, True, False, True, True, True, True]
    assert states.labelled.tolist() == [True, False, False, False, False, False, True, False]
    assert states.unscheduled == 3 and states.as_built_unknown == ("stranger",)
    assert states.to_table().column("reason").to_pylist() == list(states.reason)


def test_temporary_formwork_exists_only_between_start_and_finish():
    schedule = Schedule({
        "formwork": (Task(date(2024, 1, 5), date(2024, 1, 20), "shuttering"),),
        "scaffold": (Task(date(2024, 1, 5), date(2024, 1, 20), "scaffold", temporary=True),),
    })
    on_site = []
    for day in (4, 5, 12, 20, 21):
        states = element_states(["formwork", "scaffold"], ["formwork", ""], date(2024, 1, day), schedule)
        on_site.append(states.exists.tolist())
        assert states.labelled.tolist() == [states.exists[0], False]  # the unmapped one is never labelled
    assert on_site == [[False, False], [True, True], [True, True], [True, True], [False, False]]


def test_presence_from_the_last_task_waits_for_it_and_no_schedule_means_all_due():
    tasks = (Task(date(2024, 1, 1), date(2024, 1, 2), "place"),
             Task(date(2024, 2, 1), date(2024, 2, 2), "finish"))
    schedule = Schedule({"a": tasks})
    mid_january = date(2024, 1, 15)
    assert element_states(["a"], ["wall"], mid_january, schedule).reason == ("due",)
    assert element_states(["a"], ["wall"], mid_january, schedule, presence="last").reason == ("not_due",)
    assert element_states(["a", "b"], ["wall", "slab"], date(2000, 1, 1)).labelled.tolist() == [True, True]
    with pytest.raises(ValueError, match="presence"):
        element_states(["a"], ["wall"], date(2024, 1, 15), schedule, presence="middle")


def test_merged_schedules_keep_every_task():
    a = Schedule({"x": (Task(date(2024, 1, 2), date(2024, 1, 3)),)}, "a.ifc")
    b = Schedule({"x": (Task(date(2024, 1, 1), date(2024, 1, 1)),), "y": ()}, "b.ifc")
    merged = merge_schedules([a, b])
    assert [t.start.day for t in merged.tasks_for("x")] == [1, 2] and "y" not in merged and len(merged) == 2


@pytest.fixture(scope="module")
def plan_xml(shared_data) -> Path:
    return shared_data / "schedule" / "schependomlaan" / "ms_project_plan_2015-02-18.xml"


def test_the_4d_task_codes_are_the_plans_ids_plus_six(root_csv, plan_xml, tmp_path):
    """The link table's `task` STnnnn0 is the plan's <ID> nnnn + 6: names agree for every linked row."""
    plan = {t["id"]: t for t in read_msproject_tasks(plan_xml)}
    assert len(plan) == 157
    link = tmp_path / "link.csv"
    dates_agree, codes = set(), set()
    with open(root_csv, newline="", encoding="utf-8") as fh, open(link, "w", newline="") as out:
        writer = csv.writer(out)
        writer.writerow(["GlobalId", "task_id"])
        for row in csv.DictReader(fh):
            if not row["task"] or row["task_name"] == "Afbouw":  # Afbouw is not in the 2015-02-18 plan
                continue
            task = plan[str(int(row["task"][2:]) // 10 + 6)]
            assert task["name"].strip() == row["task_name"].strip()
            codes.add(row["task"])
            planned = (row["planned_start"], row["planned_finish"])
            if (task["start"].isoformat(), task["finish"].isoformat()) == planned:
                dates_agree.add(row["task"])
            writer.writerow([row["GlobalId"], task["id"]])
    assert (len(codes), len(dates_agree)) == (49, 43)  # 6 tasks were moved after the plan of 2015-02-18
    schedule = schedule_from_msproject(plan_xml, link)
    assert len(schedule) == 429
    metselwerk = Task(date(2015, 7, 9), date(2015, 7, 21), "Metselwerk")
    assert schedule.tasks_for("0KNmVKmh519eKhcfjdm0L1") == (metselwerk,)


def test_msproject_links_by_uid_and_refuses_ambiguous_names_and_unknown_tasks(plan_xml, tmp_path):
    by_uid = _write(tmp_path / "uid.csv", "GlobalId,task_uid,temporary\nA,60,no\nB,139,yes\nC,\n")
    schedule = schedule_from_msproject(plan_xml, by_uid)
    assert schedule.tasks_for("A") == (Task(date(2015, 4, 21), date(2015, 4, 21), "Stelwerk kalkzandsteen"),)
    assert schedule.tasks_for("B")[0].temporary and schedule.tasks_for("C") == ()
    by_name = _write(tmp_path / "name.csv", "GlobalId,task_name\nA,Plaatsen stalen kolommen\nB,Stort\n")
    with pytest.raises(ValueError, match=r"name.csv:3: task name 'Stort' is not unique"):
        schedule_from_msproject(plan_xml, by_name)
    unknown = _write(tmp_path / "unknown.csv", "GlobalId,task_uid\nA,99999\n")
    with pytest.raises(ValueError, match=r"unknown.csv:2: task_uid '99999' is not a task"):
        schedule_from_msproject(plan_xml, unknown)


def test_load_schedule_prefers_the_csv_then_the_ifc(shared_data, root_csv):
    sample = shared_data / "ifc" / "samples" / "construction-scheduling-task.ifc"
    assert load_schedule(root_csv, [sample]).source == "root_elements_4d.csv"
    assert len(load_schedule(None, [sample])) == 5


def test_ifc2x3_task_times_come_from_the_schedule_time_control():
    file = ifcopenshell.file(schema="IFC2X3")
    new_id = ifcopenshell.guid.new
    wall = file.create_entity("IfcWallStandardCase", GlobalId=new_id(), Name="Wall")

    def when(day):
        return file.create_entity("IfcDateAndTime", file.create_entity("IfcCalendarDate", day, 6, 2015),
                                  file.create_entity("IfcLocalTime", 8))

    task = file.create_entity("IfcTask", GlobalId=new_id(), Name="Metselwerk", TaskId="T1")
    control = file.create_entity("IfcScheduleTimeControl", GlobalId=new_id(), ScheduleStart=when(22),
                                 ScheduleFinish=when(26))
    plan = file.create_entity("IfcWorkSchedule", GlobalId=new_id(), Identifier="P")
    file.create_entity("IfcRelAssignsTasks", GlobalId=new_id(), RelatedObjects=[task], RelatingControl=plan,
                       TimeForTask=control)
    file.create_entity("IfcRelAssignsToProcess", GlobalId=new_id(), RelatedObjects=[wall],
                       RelatingProcess=task)
    assert schedule_from_ifc(file).tasks_for(wall.GlobalId) == (
        Task(date(2015, 6, 22), date(2015, 6, 26), "Metselwerk"),)


def test_a_schedule_survives_its_parquet_table(tmp_path):
    from datetime import date

    from bimlabel_core.fourd.schedule import Schedule, Task, read_schedule_table, write_schedule_table

    schedule = Schedule({"a": (Task(date(2026, 1, 1), date(2026, 2, 1), "pour", False),
                               Task(date(2026, 3, 1), date(2026, 3, 5), "strip", True)),
                         "b": ()}, "plan.csv")
    back = read_schedule_table(write_schedule_table(schedule, tmp_path / "s.parquet"))
    assert back.tasks == schedule.tasks and back.source == "plan.csv"
