"""Nightly runs that stay correct, through the command line: bad input refused before anything is
written, overlapping runs into one output, what killed runs leave behind, unexpected errors."""

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from bimlabel_core.files.atomic_files import temporary_name
from tests.flows.test_label_site import bimlabel, tree_digest

BROKEN_IFC = ("ISO-10303-21;\nHEADER;\nFILE_DESCRIPTION((''),'2;1');\nFILE_NAME('x','',(''),(''),'','','');\n"
              "FILE_SCHEMA(('IFC4'));\nENDSEC;\nDATA;\n#1=IFCWALL(garbage((((;\nENDSEC;\nEND-ISO-10303-21;\n")


def site_copy(truth_site: Path, folder: Path) -> Path:
    shutil.copytree(truth_site.parent, folder)
    return folder / truth_site.name


def edit(site: Path, old: str, new: str) -> None:
    text = site.read_text()
    if old not in text:
        raise AssertionError(f"{old!r} not in the site file")
    site.write_text(text.replace(old, new, 1))


def broken_ifc_syntax(site: Path) -> str:
    (site.parent / "model" / "frame.ifc").write_text(BROKEN_IFC)
    return "frame.ifc: cannot parse IFC"


def ifczip_bomb(site: Path) -> str:
    bomb = site.parent / "model" / "bomb.ifczip"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf, zf.open("bomb.ifc", "w") as fh:
        fh.write(b"ISO-10303-21;\n" + b" " * (300 << 20) + b"END-ISO-10303-21;\n")
    edit(site, 'ifc = ["model/frame.ifc"]', 'ifc = ["model/frame.ifc", "model/bomb.ifczip"]')
    return "bomb.ifczip: bomb.ifc expands to"


def bad_schedule(site: Path) -> str:
    path = site.parent / "schedule.csv"
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    row = lines[1].split(",")
    row[head.index("planned_finish")] = "next tuesday"
    path.write_text("\n".join([lines[0], ",".join(row), *lines[2:]]) + "\n")
    return "schedule.csv:2: planned_finish 'next tuesday'"


def binary_schedule(site: Path) -> str:
    (site.parent / "schedule.csv").write_bytes(b"\xff\xfe\x00garbage\x00\x81\x82")
    return "schedule.csv"


def bad_as_built(site: Path) -> str:
    (site.parent / "as_built.csv").write_text("GlobalId,status\n0bL2FK4Gv6XBe5$G3Z2Gyz,maybe\n")
    edit(site, 'reconstruction = "truth/2026-04-15"',
         'reconstruction = "truth/2026-04-15"\nas_built = "as_built.csv"')
    return "as_built.csv:2: status 'maybe'"


def bad_colmap_model(site: Path) -> str:
    model = site.parent / "truth" / "2026-04-15"
    for path in model.iterdir():
        if path.name.startswith("cameras"):
            path.write_bytes(b"\x00\x01garbage" * 7)
    return "truth/2026-04-15"


def unknown_storage_option(site: Path) -> str:
    edit(site, 'schedule = "schedule.csv"', 'schedule = "schedule.csv"\n\n[storage.smb]\nhostname = "nas"')
    return "storage.smb.hostname"


def nested_secret(site: Path) -> str:
    edit(site, 'schedule = "schedule.csv"',
         'schedule = "schedule.csv"\n\n[storage.s3]\nclient_kwargs = {aws_secret_access_key = "abc"}')
    return "aws_secret_access_key"


def category_named_like_a_path(site: Path) -> str:
    (site.parent / "categories.toml").write_text(
        '[[rule]]\nifc_class = "IfcColumn"\ncategory = "/tmp/evil"\n')
    edit(site, 'schedule = "schedule.csv"', 'schedule = "schedule.csv"\ncategories = "categories.toml"')
    edit(site, "min_visible_px = 100", "min_visible_px = 100\ncrops = true")
    return "category '/tmp/evil' is not a valid name"


def remote_bad_schedule(site: Path) -> str:
    bad_schedule(site)
    edit(site, 'schedule = "schedule.csv"', f'schedule = "file://{site.parent}/schedule.csv"')
    return f"file://{site.parent}/schedule.csv:2: planned_finish 'next tuesday'"


def remote_broken_ifc(site: Path) -> str:
    broken_ifc_syntax(site)
    edit(site, 'ifc = ["model/frame.ifc"]', f'ifc = ["file://{site.parent}/model/frame.ifc"]')
    return "frame.ifc: cannot parse IFC"


def missing_remote_as_built(site: Path) -> str:
    edit(site, 'reconstruction = "truth/2026-04-15"',
         f'reconstruction = "truth/2026-04-15"\nas_built = "file://{site.parent}/nowhere.csv"')
    return f"file://{site.parent}/nowhere.csv"


def bad_4d_date_in_the_ifc(site: Path) -> str:
    shared = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ifc" / "samples"
    lines = (shared / "construction-scheduling-task.ifc").read_text().splitlines(keepends=True)
    row = next(i for i, line in enumerate(lines) if "IFCTASKTIME(" in line)
    lines[row] = re.sub(r"'\d{4}-\d\d-\d\dT[\d:]+'", "'next tuesday'", lines[row], count=1)
    (site.parent / "model" / "frame.ifc").write_text("".join(lines))
    edit(site, 'schedule = "schedule.csv"\n', "")
    return "frame.ifc: cannot read the 4D schedule"


@pytest.mark.parametrize("make_bad", [broken_ifc_syntax, ifczip_bomb, bad_schedule, binary_schedule, bad_as_built,
                                      bad_colmap_model, unknown_storage_option, nested_secret,
                                      category_named_like_a_path, remote_bad_schedule, remote_broken_ifc,
                                      missing_remote_as_built, bad_4d_date_in_the_ifc])
def test_bad_input_is_one_line_exit_2_and_nothing_written(truth_site, tmp_path, make_bad):
    site = site_copy(truth_site, tmp_path / "site")
    expected = make_bad(site)
    out = tmp_path / "out"
    result = bimlabel("label", site, "--out", out)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert expected in lines[0] and "Traceback" not in result.stdout
    assert not out.exists() or not any(out.rglob("*")), sorted(out.rglob("*"))
    assert not Path("/tmp/evil").exists()


def test_two_runs_at_once_into_one_output_each_leave_the_clean_dataset(clean_run, truth_site, tmp_path):
    clean = tree_digest(clean_run[0] / "demo_truth" / "dataset")
    command = [sys.executable, "-m", "flows.cli", "label", str(truth_site), "--quiet"]
    for trial in range(3):
        out = tmp_path / f"out{trial}"
        # the first trial on a Prefect home of its own: both runs' servers find a database to migrate
        env = {**os.environ, "PREFECT_HOME": str(tmp_path / "new-prefect-home")} if trial == 0 else None
        runs = [subprocess.Popen([*command, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, env=env) for _ in range(2)]
        results = [(run.wait(timeout=600), run.stdout.read(), run.stderr.read()) for run in runs]
        for code, stdout, stderr in results:
            assert code == 0, stdout + stderr
        assert tree_digest(out / "demo_truth" / "dataset") == clean
        assert not [p for p in (out / "demo_truth").iterdir() if p.name.startswith(".") and p.name != ".bimlabel.lock"]


def test_a_run_that_may_not_wait_names_the_run_holding_the_output(truth_site, tmp_path):
    from bimlabel_core.runs.run_lock import output_lock

    out = tmp_path / "out"
    with output_lock(out / "demo_truth"):
        result = bimlabel("label", truth_site, "--out", out, "--no-wait", "--quiet")
    assert result.returncode == 2
    (line,) = result.stderr.strip().splitlines()
    assert re.search(r"another bimlabel run is writing here \(pid \d+ on ", line), line
    assert not (out / "demo_truth" / "dataset").exists()


def test_a_rerun_removes_what_a_killed_run_left_and_restores_a_deleted_dataset_file(clean_run, truth_site,
                                                                                     tmp_path):
    out = tmp_path / "out"
    shutil.copytree(clean_run[0], out)
    site_out = out / "demo_truth"
    left = [temporary_name(site_out / "dataset"), temporary_name(site_out / "cache" / "batches" / "x")]
    for path in left:
        path.mkdir(parents=True)
        (path / "part").write_text("partial")
    images = sorted((site_out / "dataset").rglob("*.jpg"))
    images[0].unlink()
    result = bimlabel("label", truth_site, "--out", out, "--quiet")
    assert result.returncode == 0, result.stderr
    assert not any(path.exists() for path in left)
    assert tree_digest(site_out / "dataset") == tree_digest(clean_run[0] / "demo_truth" / "dataset")


def test_an_unexpected_error_is_one_line_naming_the_log_with_its_traceback(tmp_path, monkeypatch, capsys):
    from flows import cli

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))

    def broken(args):
        raise RuntimeError("something nobody expected\nsecond line")

    monkeypatch.setattr(cli, "_inspect", broken)
    code = cli.main(["inspect", str(tmp_path / "m.ifc")])
    assert code == cli.EXIT_INTERNAL
    (line,) = capsys.readouterr().err.strip().splitlines()
    match = re.fullmatch(r"bimlabel inspect: internal error: RuntimeError: something nobody expected second line "
                         r"\(traceback in (.+)\)", line)
    assert match, line
    log = Path(match.group(1))
    assert log.parent == tmp_path / "state" / "bimlabel" / "logs"
    assert "Traceback" in log.read_text() and "def broken" not in line


def test_failed_runs_tracebacks_go_to_the_log_file_not_the_terminal(tmp_path, monkeypatch):
    import io
    import logging

    from flows.run_log import RunLog

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    terminal = io.StringIO()
    console = logging.StreamHandler(terminal)
    root = logging.getLogger()
    root.addHandler(console)
    try:
        log = RunLog("label")
        log.divert_run_errors()
        try:
            raise ValueError("x.csv:2: planned_finish 'next tuesday' is not an ISO date")
        except ValueError:
            logging.getLogger("prefect.test.task_runs").error("Task run failed with exception", exc_info=True)
        logging.getLogger("prefect.test.flow_runs").warning("Finished in state Failed")
        logging.getLogger("bimlabel").error("an error of our own stays on the terminal")
    finally:
        root.removeHandler(console)
    shown = terminal.getvalue()
    assert "Traceback" not in shown and "Task run failed" not in shown
    assert "Finished in state Failed" in shown and "an error of our own" in shown
    assert log.hint() == f" (details in {log.path})"
    assert "Traceback" in log.path.read_text() and "next tuesday" in log.path.read_text()


def test_a_site_without_a_schedule_whose_model_holds_no_4d_data_labels_every_element_as_due(truth_site, tmp_path):
    site = site_copy(truth_site, tmp_path / "site")
    text = site.read_text()
    site.write_text(text.replace('schedule = "schedule.csv"\n', ""))
    assert 'schedule = "schedule.csv"' in text and "schedule" not in site.read_text()
    out = tmp_path / "out"
    result = bimlabel("label", site, "--out", out, "--quiet", "--date", "2026-04-15")
    assert result.returncode == 0, result.stderr
    report = json.loads(next(out.glob("*/report/run.json")).read_text())
    (observation,) = report["observations"]
    assert list(observation["element_states"]) == ["no_schedule"] and observation["labels"] > 0  # all due
