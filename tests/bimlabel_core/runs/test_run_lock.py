"""bimlabel_core.runs.run_lock: one run at a time per output folder, and the leftovers of killed runs."""

import subprocess
import sys
import time

import pytest

from bimlabel_core.files.atomic_files import temporary_name
from bimlabel_core.runs.run_lock import LOCK_FILE, OutputBusy, output_lock

HOLD = """
import sys, time
from bimlabel_core.runs.run_lock import output_lock
with output_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def hold_in_another_process(folder, seconds: float) -> subprocess.Popen:
    process = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), str(seconds)], stdout=subprocess.PIPE,
                               text=True)
    assert process.stdout.readline().strip() == "held"
    return process


def test_a_second_run_that_may_not_wait_is_refused_naming_the_holder(tmp_path):
    holder = hold_in_another_process(tmp_path, 30)
    try:
        with pytest.raises(OutputBusy, match=rf"another bimlabel run is writing here \(pid {holder.pid} on "):
            with output_lock(tmp_path, wait=False):
                pass
    finally:
        holder.kill()
        holder.wait()


def test_a_second_run_waits_for_the_first_and_says_for_whom(tmp_path):
    holder = hold_in_another_process(tmp_path, 1.5)
    told = []
    start = time.monotonic()
    with output_lock(tmp_path, on_wait=told.append):
        waited = time.monotonic() - start
    holder.wait()
    assert waited > 0.5
    assert len(told) == 1 and f"pid {holder.pid}" in told[0]


def test_a_killed_holder_releases_the_lock(tmp_path):
    holder = hold_in_another_process(tmp_path, 60)
    holder.kill()
    holder.wait()
    with output_lock(tmp_path, wait=False, timeout_s=0):
        pass


def test_waiting_gives_up_after_the_timeout(tmp_path):
    holder = hold_in_another_process(tmp_path, 30)
    try:
        with pytest.raises(OutputBusy):
            with output_lock(tmp_path, timeout_s=0.6):
                pass
    finally:
        holder.kill()
        holder.wait()


def test_taking_the_lock_removes_what_killed_runs_left_behind(tmp_path):
    batches = tmp_path / "cache" / "batches"
    images = tmp_path / "cache" / "images" / "2015-06-26" / "cam1"
    batches.mkdir(parents=True)
    images.mkdir(parents=True)
    done = batches / "0123abcd"
    done.mkdir()
    left = [temporary_name(tmp_path / "dataset"), temporary_name(batches / "0123abcd"),
            temporary_name(images / "a.jpg", "part"), temporary_name(tmp_path / "dataset", "old")]
    for path in left:
        path.mkdir() if path.suffix != ".jpg" else path.write_bytes(b"partial")
    with output_lock(tmp_path):
        assert not any(path.exists() for path in left)
        assert done.is_dir()
    assert (tmp_path / LOCK_FILE).is_file()
