"""bimlabel_core.files.user_cache: where the user cache lies, entries published whole, leases, LRU eviction."""

import multiprocessing
import os
import threading
import time
from pathlib import Path

import pytest

from bimlabel_core.files import user_cache
from bimlabel_core.files.atomic_files import TEMPORARY_PATTERN, temporary_name

DAY_NS = 86_400 * 10**9


def _entry(folder: Path, name: str, size: int, used_ns: int) -> Path:
    """An entry of `size` bytes last used at `used_ns`."""
    entry = folder / name
    entry.mkdir(parents=True)
    (entry / "data.bin").write_bytes(b"x" * size)
    os.utime(entry, ns=(used_ns, used_ns))
    return entry


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.is_dir())


# --- where it lies -----------------------------------------------------------------------------------


def test_the_default_folder_is_the_platforms_user_cache_and_honours_xdg_cache_home(tmp_path, monkeypatch):
    monkeypatch.delenv(user_cache.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert user_cache.user_cache_folder() == tmp_path / "xdg" / "bimlabel"


def test_the_environment_overrides_the_default_and_an_explicit_folder_overrides_both(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv(user_cache.CACHE_ENV, str(tmp_path / "from-env"))
    assert user_cache.user_cache_folder() == tmp_path / "from-env"
    assert user_cache.user_cache_folder(tmp_path / "from-site") == tmp_path / "from-site"
    monkeypatch.setenv(user_cache.CACHE_ENV, "  ")
    assert user_cache.user_cache_folder() == tmp_path / "xdg" / "bimlabel"


def test_the_tests_never_use_the_users_own_cache():
    home_cache = Path("~/.cache/bimlabel").expanduser()
    assert os.environ[user_cache.CACHE_ENV]
    assert user_cache.user_cache_folder() != home_cache


# --- publishing --------------------------------------------------------------------------------------


def test_the_first_published_entry_wins_and_a_second_writer_drops_its_copy(tmp_path):
    entry = tmp_path / "models" / "bim-1"
    assert user_cache.publish_entry(entry, lambda tmp: (tmp / "a.txt").write_text("first"))
    assert not user_cache.publish_entry(entry, lambda tmp: (tmp / "a.txt").write_text("second"))
    assert (entry / "a.txt").read_text() == "first"
    assert os.listdir(tmp_path / "models") == ["bim-1"]


def test_a_writer_that_fails_leaves_no_entry_and_no_temporary(tmp_path):
    def failing(tmp):
        (tmp / "a.txt").write_text("part")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        user_cache.publish_entry(tmp_path / "bim-1", failing)
    assert os.listdir(tmp_path) == []


def test_a_lease_records_the_use_of_an_existing_entry(tmp_path):
    entry = _entry(tmp_path, "bim-1", 10, used_ns=DAY_NS)
    with user_cache.lease_entry(entry):
        assert entry.stat().st_mtime_ns > time.time_ns() - 60 * 10**9
    assert user_cache.lock_path(entry).is_file()


# --- eviction ----------------------------------------------------------------------------------------


def test_eviction_removes_least_recently_used_entries_until_under_the_limit(tmp_path):
    now = time.time_ns()
    for k, age_days in enumerate((5, 1, 3, 4)):
        _entry(tmp_path, f"bim-{k}", 100, used_ns=now - age_days * DAY_NS)
    removed = user_cache.evict(tmp_path, size_limit_bytes=250)
    assert sorted(p.name for p in removed) == ["bim-0", "bim-3"]  # the two used longest ago
    assert _names(tmp_path) == ["bim-1", "bim-2"]
    assert user_cache.evict(tmp_path, size_limit_bytes=250) == []


def test_eviction_never_removes_the_entry_to_keep(tmp_path):
    now = time.time_ns()
    oldest = _entry(tmp_path, "bim-old", 100, used_ns=now - 9 * DAY_NS)
    _entry(tmp_path, "bim-new", 100, used_ns=now)
    removed = user_cache.evict(tmp_path, size_limit_bytes=10, keep=[oldest])
    assert [p.name for p in removed] == ["bim-new"]
    assert _names(tmp_path) == ["bim-old"]


def _hold(entry: str, held, release) -> None:
    with user_cache.lease_entry(entry):
        held.set()
        release.wait(60)


def test_eviction_skips_an_entry_another_process_uses_and_removes_it_once_released(tmp_path):
    now = time.time_ns()
    used = _entry(tmp_path, "bim-used", 100, used_ns=now - 9 * DAY_NS)
    _entry(tmp_path, "bim-idle", 100, used_ns=now - DAY_NS)
    context = multiprocessing.get_context("spawn")
    held, release = context.Event(), context.Event()
    holder = context.Process(target=_hold, args=(str(used), held, release))
    holder.start()
    try:
        assert held.wait(60)
        os.utime(used, ns=(now - 9 * DAY_NS, now - 9 * DAY_NS))  # the oldest again, though in use
        removed = user_cache.evict(tmp_path, size_limit_bytes=50)
        assert [p.name for p in removed] == ["bim-idle"]
        assert _names(tmp_path) == ["bim-used"]
    finally:
        release.set()
        holder.join(60)
    assert holder.exitcode == 0
    assert [p.name for p in user_cache.evict(tmp_path, size_limit_bytes=50)] == ["bim-used"]
    assert os.listdir(tmp_path) == [user_cache.EVICTION_LOCK]  # the entry's lock file went with it


def test_an_entry_held_for_the_process_is_kept_until_released(tmp_path):
    entry = _entry(tmp_path, "bim-1", 100, used_ns=DAY_NS)
    user_cache.hold_entry(entry)
    try:
        assert user_cache.evict(tmp_path, size_limit_bytes=0) == []
    finally:
        user_cache.release_held_entries()
    assert user_cache.evict(tmp_path, size_limit_bytes=0) == [entry]


def test_eviction_removes_what_killed_processes_left_but_not_a_fresh_temporary(tmp_path):
    now = time.time_ns()
    entry = _entry(tmp_path, "bim-1", 10, used_ns=now)
    stale = temporary_name(tmp_path / "bim-2")
    stale.mkdir()
    old_ns = now - (user_cache.STALE_TEMPORARY_S + 60) * 10**9
    os.utime(stale, ns=(old_ns, old_ns))
    fresh = temporary_name(tmp_path / "bim-3")
    fresh.mkdir()
    half_removed = temporary_name(tmp_path / "bim-4", "old")
    half_removed.mkdir()
    orphan = user_cache.lock_path(tmp_path / "bim-5")
    orphan.touch()
    user_cache.lock_path(entry).touch()
    assert user_cache.evict(tmp_path, size_limit_bytes=10**6) == []
    assert sorted(os.listdir(tmp_path)) == sorted([user_cache.EVICTION_LOCK, "bim-1", "bim-1.lock", fresh.name])
    assert TEMPORARY_PATTERN.match(fresh.name)


def test_a_lease_that_waited_on_a_removed_lock_file_locks_the_new_one(tmp_path):
    import fcntl

    entry = tmp_path / "bim-1"
    lock = user_cache.lock_path(entry)
    evicting = os.open(lock, os.O_RDWR | os.O_CREAT)
    fcntl.flock(evicting, fcntl.LOCK_EX)  # an eviction under way
    leases = []
    waiter = threading.Thread(target=lambda: leases.append(user_cache.lease_entry(entry)))
    waiter.start()
    time.sleep(0.3)
    assert leases == []  # waits for the eviction
    lock.unlink()
    os.close(evicting)
    waiter.join(10)
    (lease,) = leases
    try:
        assert os.path.samestat(os.fstat(lease._fd), os.stat(lock))
        blocked = os.open(lock, os.O_RDWR)
        with pytest.raises(BlockingIOError):
            fcntl.flock(blocked, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.close(blocked)
    finally:
        lease.release()


def test_without_fcntl_leases_still_work_and_eviction_keeps_recently_used_entries(tmp_path, monkeypatch):
    monkeypatch.setattr(user_cache, "fcntl", None)
    now = time.time_ns()
    recent = _entry(tmp_path, "bim-recent", 100, used_ns=now - 3600 * 10**9)
    _entry(tmp_path, "bim-old", 100, used_ns=now - 9 * DAY_NS)
    with user_cache.lease_entry(recent):
        pass
    assert [p.name for p in user_cache.evict(tmp_path, size_limit_bytes=0)] == ["bim-old"]
    assert _names(tmp_path) == ["bim-recent"]
