"""4D sources -> planned tasks per element, and the state of every element at an observation date.

Three sources give a :class:`Schedule`: the contract's schedule.csv, an IFC file's own 4D data
(IfcWorkSchedule / IfcTask / IfcTaskTime) and an MS Project XML plan with a GlobalId -> task table.
:func:`element_states` then applies the contract: an as-built row decides an element; otherwise it is
due when the finish of its first construction task is on or before the date; an element the schedule
does not list counts as `built` (occludes, not labelled); no schedule at all means everything is due.
Temporary elements (formwork, scaffolding) exist only from the start to the finish of their task.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import date, datetime, timedelta
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from bimlabel_core.fourd.as_built import STATUSES
from bimlabel_core.fourd.csv_rows import iter_csv_rows

Presence = Literal["first", "last"]
TaskTimes = Literal["schedule", "actual"]
WORK_HOURS_PER_DAY = 8.0
"""Hours in a working day for IfcTaskTime WORKTIME durations (IFC and MS Project default, 480 min)."""
TEMPORARY_CATEGORIES = ("formwork", "scaffolding")


@dataclass(frozen=True)
class Task:
    """One task of an element; dates are whole days, both inclusive."""

    start: date
    finish: date
    name: str = ""
    temporary: bool = False
    """The element exists only from start to finish (formwork, scaffolding), not from finish on."""

    def __post_init__(self) -> None:
        if not (isinstance(self.start, date) and isinstance(self.finish, date)):
            raise ValueError(f"task {self.name!r}: start and finish must be dates")
        if self.finish < self.start:
            raise ValueError(f"task {self.name!r}: finish {self.finish} is before start {self.start}")


@dataclass(frozen=True)
class Schedule:
    """GlobalId -> tasks sorted by (start, finish, name); an empty tuple: listed without a task."""

    tasks: Mapping[str, tuple[Task, ...]]
    source: str = ""
    """Where the schedule came from (a file name), for messages."""

    def __contains__(self, global_id: str) -> bool:
        """The element has at least one task."""
        return bool(self.tasks.get(global_id))

    def __len__(self) -> int:
        return len(self.tasks)

    def tasks_for(self, global_id: str) -> tuple[Task, ...]:
        return self.tasks.get(global_id, ())


def _schedule(tasks: Mapping[str, Iterable[Task]], source: str) -> Schedule:
    ordered = {g: tuple(sorted(set(t), key=lambda t: (t.start, t.finish, t.name, t.temporary)))
               for g, t in sorted(tasks.items())}
    return Schedule(ordered, source)


def merge_schedules(schedules: Sequence[Schedule]) -> Schedule:
    """One schedule holding every task of every given schedule (e.g. one per federated IFC file)."""
    tasks: dict[str, list[Task]] = {}
    for schedule in schedules:
        for gid, element_tasks in schedule.tasks.items():
            tasks.setdefault(gid, []).extend(element_tasks)
    return _schedule(tasks, "+".join(s.source for s in schedules))


def _parse_date(text: str) -> date:
    """An ISO date, or the date of an ISO date-time; ValueError otherwise."""
    try:
        return date.fromisoformat(text)
    except ValueError:
        return datetime.fromisoformat(text).date()


def _check_times(times: str) -> None:
    if times not in ("schedule", "actual"):
        raise ValueError(f"task times {times!r} must be 'schedule' or 'actual'")


_BOOLEANS = {**dict.fromkeys(("1", "true", "yes", "y", "t"), True),
             **dict.fromkeys(("", "0", "false", "no", "n", "f"), False)}


def _parse_bool(text: str, where: str) -> bool:
    if text.strip().lower() not in _BOOLEANS:
        raise ValueError(f"{where}: temporary {text!r} is not a boolean (true/false, 1/0, yes/no)")
    return _BOOLEANS[text.strip().lower()]


# --- (a) the contract's schedule.csv -------------------------------------------------------------------


def read_schedule_csv(path: str | os.PathLike) -> Schedule:
    """`GlobalId,planned_start,planned_finish` (+ optional `task_name`/`task`, `temporary`), one row per
    element and task. A row with both dates empty lists the element without a task (it counts as
    unscheduled); identical rows (an element in two federated files) count once."""
    tasks: dict[str, list[Task]] = {}
    for line, row in iter_csv_rows(path, ("GlobalId", "planned_start", "planned_finish")):
        where = f"{path}:{line}"
        gid = row["GlobalId"]
        if not gid:
            raise ValueError(f"{where}: empty GlobalId")
        element_tasks = tasks.setdefault(gid, [])
        if not row["planned_start"] and not row["planned_finish"]:
            continue
        for column in ("planned_start", "planned_finish"):
            try:
                row[column] = _parse_date(row[column])
            except ValueError:
                raise ValueError(f"{where}: {column} {row[column]!r} of {gid} is not an ISO date") from None
        if row["planned_finish"] < row["planned_start"]:
            raise ValueError(f"{where}: planned_finish {row['planned_finish']} of {gid} is before its start")
        name = row.get("task_name") or row.get("task") or ""
        temporary = _parse_bool(row.get("temporary", ""), where)
        element_tasks.append(Task(row["planned_start"], row["planned_finish"], name, temporary))
    return _schedule(tasks, Path(path).name)


# --- (b) the IFC file's own 4D data ----------------------------------------------------------------------


def _as_ifc(ifc_file):
    if isinstance(ifc_file, str | os.PathLike):
        from bimlabel_core.bim.ifc_model import open_ifc

        return open_ifc(ifc_file), Path(ifc_file).name
    return ifc_file, "IFC model"


def has_ifc_schedule(ifc_file) -> bool:
    """True when the file (path or ifcopenshell.file) links at least one dated IfcTask to an element."""
    file, _ = _as_ifc(ifc_file)
    if not file.by_type("IfcTask"):
        return False
    return any(_ifc_element_tasks(file, "schedule").values())


def ifc_schedule_or_none(ifc_file, times: TaskTimes = "schedule") -> Schedule | None:
    """The file's own 4D data (schedule_from_ifc), or None when it links no dated IfcTask to an element:
    a model without 4D data is not an error, its elements are then all due (load_schedule)."""
    return _ifc_schedule(*_as_ifc(ifc_file), times)


def schedule_from_ifc(ifc_file, times: TaskTimes = "schedule") -> Schedule:
    """Tasks of every element linked to an IfcTask, by IfcRelAssignsToProduct (task -> the product it
    outputs, as ifcopenshell.api and the buildingSMART samples write it) or IfcRelAssignsToProcess
    (products -> the task, as Synchro and older exporters write it). A task linked to a storey or an
    assembly applies to the elements it contains that have no task of their own.

    Dates per task, `times="schedule"` (the default: planned dates are what "due" means; as-built
    evidence comes from as_built.csv): ScheduleStart/ScheduleFinish, else EarlyStart/EarlyFinish, a
    missing finish from the start plus ScheduleDuration (WORKTIME: 8-hour days, Monday to Friday;
    calendars and holidays are not applied). `times="actual"`: ActualStart/ActualFinish where given,
    else as "schedule". A task without dates takes its parent's (IfcRelNests), else the span of its
    nested tasks. IFC2X3 times come from IfcScheduleTimeControl (IfcRelAssignsTasks.TimeForTask).
    A task is temporary when its ObjectType is "TEMPORARY". ValueError when nothing is linked.
    """
    file, name = _as_ifc(ifc_file)
    schedule = _ifc_schedule(file, name, times)
    if schedule is None:
        raise ValueError(f"{name}: the file holds no 4D data (no dated IfcTask linked to an element)")
    return schedule


def _ifc_schedule(file, name: str, times: TaskTimes) -> Schedule | None:
    _check_times(times)
    tasks = _ifc_element_tasks(file, times)
    return _schedule(tasks, name) if any(tasks.values()) else None


def _ifc_element_tasks(file, times: TaskTimes) -> dict[str, list[Task]]:
    import ifcopenshell.util.element as ue

    pairs = [(r.RelatingProduct, o) for r in file.by_type("IfcRelAssignsToProduct") for o in r.RelatedObjects]
    pairs += [(o, r.RelatingProcess) for r in file.by_type("IfcRelAssignsToProcess")
              for o in r.RelatedObjects]
    links: dict[int, set] = {}  # product id -> tasks
    for product, task in pairs:
        if product is not None and task is not None and task.is_a("IfcTask") and product.is_a("IfcProduct"):
            links.setdefault(product.id(), set()).add(task)
    dates: dict[int, tuple[date, date] | None] = {}
    out: dict[str, list[Task]] = {}
    for product_id in sorted(links):
        product = file.by_id(product_id)
        members = [product] if product.is_a("IfcElement") else []
        members += [e for e in ue.get_decomposition(product) if e.is_a("IfcElement") and e.id() not in links]
        for task in sorted(links[product_id], key=lambda t: t.id()):
            span = _task_dates(task, times, dates)
            for element in members:
                element_tasks = out.setdefault(element.GlobalId, [])
                if span is not None:
                    temporary = (getattr(task, "ObjectType", None) or "").strip().upper() == "TEMPORARY"
                    element_tasks.append(Task(span[0], span[1], task.Name or "", temporary))
    return out


def _task_dates(task, times: TaskTimes, memo: dict, parents: bool = True, children: bool = True):
    """(start, finish) of a task: its own, else its parent's, else its nested tasks' span; or None."""
    key = (task.id(), parents, children)
    if key not in memo:
        memo[key] = None  # guards against cyclic nesting
        span = _own_dates(task, times)
        if span is None and parents:
            parent = next((r.RelatingObject for r in task.Nests or ()
                           if r.RelatingObject.is_a("IfcTask")), None)
            span = None if parent is None else _task_dates(parent, times, memo, True, False)
        if span is None and children:
            nested = [o for r in task.IsNestedBy or () for o in r.RelatedObjects if o.is_a("IfcTask")]
            spans = [s for s in (_task_dates(n, times, memo, False, True) for n in nested) if s]
            span = (min(s[0] for s in spans), max(s[1] for s in spans)) if spans else None
        memo[key] = span
    return memo[key]


def _own_dates(task, times: TaskTimes) -> tuple[date, date] | None:
    tt = getattr(task, "TaskTime", None)
    if tt is None:  # IFC2X3: IfcScheduleTimeControl through IfcRelAssignsTasks
        tt = next((r.TimeForTask for r in task.HasAssignments or ()
                   if r.is_a("IfcRelAssignsTasks") and r.TimeForTask is not None), None)
    if tt is None:
        return None
    worktime = getattr(tt, "DurationType", None) == "WORKTIME"
    get = lambda name: _ifc_datetime(getattr(tt, name, None))  # noqa: E731
    duration = _ifc_duration(getattr(tt, "ScheduleDuration", None))
    s_start, e_start = get("ScheduleStart"), get("EarlyStart")
    start = s_start or e_start
    finish = (get("ScheduleFinish") or (s_start and duration and _add(s_start, duration, worktime))
              or get("EarlyFinish") or (start and duration and _add(start, duration, worktime)))
    if times == "actual" and get("ActualStart") is not None:
        start = get("ActualStart")
        actual = _ifc_duration(getattr(tt, "ActualDuration", None))
        finish = get("ActualFinish") or (actual and _add(start, actual, worktime)) or finish
    start, finish = start or finish, finish or start
    if start is None:
        return None
    start_day, finish_day = _day(start), _day(finish)
    return start_day, max(start_day, finish_day)


def _day(value) -> date:
    return value.date() if isinstance(value, datetime) else value


def _ifc_datetime(value):
    """IfcDateTime / IfcDate text, or an IFC2X3 IfcCalendarDate / IfcDateAndTime -> date(time); None."""
    if value is None or value == "":
        return None
    if isinstance(value, str):
        try:
            return datetime.fromisoformat(value) if "T" in value else date.fromisoformat(value)
        except ValueError:
            raise ValueError(f"IfcTaskTime date {value!r} is not ISO 8601") from None
    if value.is_a("IfcDateAndTime"):
        value = value.DateComponent
    if value.is_a("IfcCalendarDate"):
        return date(value.YearComponent, value.MonthComponent, value.DayComponent)
    return None


def _ifc_duration(value) -> timedelta | None:
    """IfcDuration (ISO 8601 text) or IFC2X3 IfcTimeMeasure (seconds) -> timedelta; None when absent."""
    if value is None or value == "":
        return None
    if isinstance(value, int | float):
        return timedelta(seconds=float(value))
    import isodate

    try:
        parsed = isodate.parse_duration(value)
    except (isodate.ISO8601Error, ValueError):
        raise ValueError(f"IfcTaskTime duration {value!r} is not ISO 8601") from None
    if isinstance(parsed, isodate.Duration):  # years and months: 30-day months, as ifcopenshell counts
        parsed = timedelta(days=float(parsed.years) * 360 + float(parsed.months) * 30) + parsed.tdelta
    return parsed


def _add(start, duration: timedelta, worktime: bool):
    """The finish of a task starting at `start` lasting `duration`; WORKTIME counts 8-hour weekdays."""
    if not worktime:
        return start + duration
    days = math.ceil(duration.total_seconds() / 3600.0 / WORK_HOURS_PER_DAY - 1e-9)
    day = _day(start)
    for _ in range(max(days - 1, 0)):
        day += timedelta(days=1)
        while day.weekday() >= 5:
            day += timedelta(days=1)
    return day


# --- (c) an MS Project XML plan and a link table ------------------------------------------------------

TaskKey = Literal["auto", "uid", "id", "name"]
_KEY_COLUMNS = {"uid": "task_uid", "id": "task_id", "name": "task_name"}


def read_msproject_tasks(xml_path: str | os.PathLike, times: TaskTimes = "schedule") -> list[dict]:
    """Every non-null task of an MS Project XML (MSPDI) file: uid, id, name, start, finish, summary."""
    _check_times(times)
    try:
        root = ET.parse(xml_path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise ValueError(f"{xml_path}: cannot read MS Project XML: {exc}") from None
    strip = lambda tag: tag.rsplit("}", 1)[-1]  # noqa: E731
    if strip(root.tag) != "Project":
        raise ValueError(f"{xml_path}: root element is {strip(root.tag)!r}, not an MS Project <Project>")
    out = []
    for node in root.iter():
        if strip(node.tag) != "Task":
            continue
        values = {strip(c.tag): (c.text or "").strip() for c in node}
        if values.get("IsNull") == "1" or not values.get("UID"):
            continue
        start, finish = values.get("Start", ""), values.get("Finish", "")
        if times == "actual" and values.get("ActualStart"):
            start, finish = values["ActualStart"], values.get("ActualFinish") or finish
        try:
            start_day, finish_day = _parse_date(start), _parse_date(finish or start)
        except ValueError:
            raise ValueError(f"{xml_path}: task UID {values['UID']} has no valid Start/Finish "
                             f"({start!r}, {finish!r})") from None
        out.append(dict(uid=values["UID"], id=values.get("ID", ""), name=values.get("Name", ""),
                        start=start_day, finish=max(start_day, finish_day),
                        summary=values.get("Summary") == "1"))
    return out


def schedule_from_msproject(xml_path: str | os.PathLike, link_csv_path: str | os.PathLike,
                            task_key: TaskKey = "auto", times: TaskTimes = "schedule") -> Schedule:
    """Tasks from an MS Project XML plan, linked to elements by a CSV `GlobalId,<task column>[,temporary]`.

    The task column is `task_uid` (MSPDI <UID>, stable across edits), `task_id` (<ID>, the row number
    shown in Project) or `task_name` (<Name>, only where names are unique in the plan); "auto" takes the
    first of those the table has. Dates are the plan's Start/Finish (`times="actual"`: ActualStart/
    ActualFinish where recorded). Schependomlaan: the 4D link table's `task` codes (STnnnn0) are
    Synchro step numbers, not UIDs; code nnnn0 is the plan's <ID> nnnn + 6 for 49 of its 50 tasks
    (names agree; "Afbouw" is not in the plan) and task names repeat ("Stort" six times).
    """
    tasks = read_msproject_tasks(xml_path, times)
    header = next(iter_csv_rows(link_csv_path, ("GlobalId",)), (0, {}))[1].keys()
    if task_key == "auto":
        task_key = next((k for k, c in _KEY_COLUMNS.items() if c in header), "uid")
    if task_key not in _KEY_COLUMNS:
        raise ValueError(f"task_key {task_key!r} must be one of auto, {', '.join(_KEY_COLUMNS)}")
    column = _KEY_COLUMNS[task_key]
    by_key: dict[str, list[dict]] = {}
    for task in tasks:
        key = task[task_key].strip() if task_key == "name" else task[task_key]
        by_key.setdefault(key, []).append(task)
    out: dict[str, list[Task]] = {}
    for line, row in iter_csv_rows(link_csv_path, ("GlobalId", column)):
        where = f"{link_csv_path}:{line}"
        gid, key = row["GlobalId"], row[column]
        if not gid:
            raise ValueError(f"{where}: empty GlobalId")
        element_tasks = out.setdefault(gid, [])
        if not key:
            continue
        found = by_key.get(key, [])
        if not found:
            raise ValueError(f"{where}: {column} {key!r} is not a task of {xml_path}")
        if len(found) > 1:
            raise ValueError(f"{where}: task name {key!r} is not unique in {xml_path} (UIDs "
                             f"{', '.join(t['uid'] for t in found)}): link by task_uid instead")
        t = found[0]
        temporary = _parse_bool(row.get("temporary", ""), where)
        element_tasks.append(Task(t["start"], t["finish"], t["name"], temporary))
    return _schedule(out, Path(xml_path).name)


# --- the state of every element at an observation -------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ElementStates:
    """Per element at one date: whether it exists (occludes) and whether it is labelled, and why."""

    date: date
    global_ids: tuple[str, ...]
    exists: npt.NDArray[np.bool_]
    """(n,) bool: physically there, so it occludes."""
    labelled: npt.NDArray[np.bool_]
    """(n,) bool: exists, due or confirmed, and of a label category (category "" is never labelled)."""
    reason: tuple[str, ...]
    """One of REASONS per element."""
    counts: Mapping[str, int] = field(default_factory=dict)
    """reason -> number of elements, for the reasons that occur."""
    unscheduled: int = 0
    """Elements a given schedule does not list (or lists without a task) that no as-built row names;
    the contract counts them as `built`: they occlude and are not labelled."""
    as_built_unknown: tuple[str, ...] = ()
    """As-built GlobalIds that are not among the elements (sorted)."""

    def to_table(self) -> pa.Table:
        return pa.table({"global_id": list(self.global_ids), "exists": self.exists, "labelled": self.labelled,
                         "reason": list(self.reason)})


_STATE = {"detected": (True, True), "built": (True, False), "not_built": (False, False), "due": (True, True),
          "not_due": (False, False), "unscheduled": (True, False), "no_schedule": (True, True),
          "temporary_on_site": (True, True), "temporary_off_site": (False, False)}
"""reason -> (exists, labelled)."""
REASONS = tuple(_STATE)
"""detected/built/not_built: an as-built row; due/not_due: the first (or last) construction task's
finish vs the date; unscheduled: the schedule lists no task; no_schedule: none given, all due;
temporary_*: a temporary element inside / outside its tasks' start..finish."""


def element_reason(tasks: Sequence[Task], on: date, temporary_element: bool,
                   presence: Presence = "first") -> str:
    """The schedule's reason for one element with these tasks at date `on` (no as-built row)."""
    if not tasks:
        return "unscheduled"
    construction = [t for t in tasks if not t.temporary]
    if temporary_element or not construction:
        return "temporary_on_site" if any(t.start <= on <= t.finish for t in tasks) else "temporary_off_site"
    if presence == "first":
        task = min(construction, key=lambda t: (t.start, t.finish))
    elif presence == "last":
        task = max(construction, key=lambda t: (t.finish, t.start))
    else:
        raise ValueError(f"presence {presence!r} must be 'first' or 'last'")
    return "due" if task.finish <= on else "not_due"


def element_states(global_ids: Sequence[str], categories: Sequence[str], date: date,
                   schedule: Schedule | None = None, as_built: Mapping[str, str] | None = None,
                   presence: Presence = "first",
                   temporary_categories: Sequence[str] = TEMPORARY_CATEGORIES) -> ElementStates:
    """The contract's rules, element by element (see REASONS); `categories` "" = unmapped."""
    if len(global_ids) != len(categories):
        raise ValueError(f"{len(global_ids)} GlobalIds but {len(categories)} categories")
    if presence not in ("first", "last"):
        raise ValueError(f"presence {presence!r} must be 'first' or 'last'")
    as_built = dict(as_built or {})
    bad = sorted({s for s in as_built.values() if s not in STATUSES})
    if bad:
        raise ValueError(f"as-built status {bad[0]!r} is not one of {', '.join(STATUSES)}")
    temporary = set(temporary_categories)
    reasons = []
    for gid, category in zip(global_ids, categories, strict=True):
        if gid in as_built:
            reasons.append(as_built[gid])
        elif schedule is None:
            reasons.append("no_schedule")
        else:
            reasons.append(element_reason(schedule.tasks_for(gid), date, category in temporary, presence))
    exists = np.array([_STATE[r][0] for r in reasons], bool)
    labelled = np.array([_STATE[r][1] for r in reasons], bool) & np.array([bool(c) for c in categories], bool)
    exists.setflags(write=False)
    labelled.setflags(write=False)
    counts = {r: reasons.count(r) for r in REASONS if r in reasons}
    return ElementStates(date, tuple(global_ids), exists, labelled, tuple(reasons), counts,
                         counts.get("unscheduled", 0), tuple(sorted(set(as_built) - set(global_ids))))


def load_schedule(schedule_csv: str | os.PathLike | None, ifc_paths: Sequence[str | os.PathLike] = ()
                  ) -> Schedule | None:
    """The contract's choice: the schedule.csv when given, else the IFC files' own 4D data merged,
    else None (everything is due)."""
    if schedule_csv is not None:
        return read_schedule_csv(schedule_csv)
    found = [schedule for path in ifc_paths if (schedule := ifc_schedule_or_none(path)) is not None]
    return merge_schedules(found) if found else None


def write_schedule_table(schedule: Schedule, path: str | os.PathLike) -> Path:
    """The schedule as Parquet (one row per element and task; an element listed without a task has
    null dates), written atomically; read back with read_schedule_table."""
    rows = [(gid, t.start, t.finish, t.name, t.temporary) for gid, tasks in schedule.tasks.items() for t in tasks]
    rows += [(gid, None, None, "", False) for gid, tasks in schedule.tasks.items() if not tasks]
    table = pa.table({
        "global_id": pa.array([r[0] for r in rows], pa.string()),
        "start": pa.array([r[1] for r in rows], pa.date32()), "finish": pa.array([r[2] for r in rows], pa.date32()),
        "name": pa.array([r[3] for r in rows], pa.string()), "temporary": pa.array([r[4] for r in rows], pa.bool_()),
    }).replace_schema_metadata({"source": schedule.source})
    import pyarrow.parquet as pq

    from bimlabel_core.files.atomic_files import write_file_atomically

    return write_file_atomically(path, lambda tmp: pq.write_table(table, tmp))


def read_schedule_table(path: str | os.PathLike) -> Schedule:
    from bimlabel_core.files.parquet_tables import read_parquet

    table = read_parquet(path)
    tasks: dict[str, list[Task]] = {}
    for gid, start, finish, name, temporary in zip(*(table.column(c).to_pylist() for c in
                                                     ("global_id", "start", "finish", "name", "temporary")),
                                                   strict=True):
        tasks.setdefault(gid, [])
        if start is not None:
            tasks[gid].append(Task(start, finish, name, temporary))
    source = (table.schema.metadata or {}).get(b"source", b"").decode()
    return _schedule(tasks, source)
