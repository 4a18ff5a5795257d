"""bimlabel_core.files.atomic_files: a file is replaced whole or not at all."""

import pytest

from bimlabel_core.files import atomic_files


def test_an_atomic_write_that_fails_leaves_the_old_file(tmp_path):
    path = atomic_files.write_bytes_atomically(tmp_path / "x.json", b"old")

    def failing(tmp):
        tmp.write_bytes(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_files.write_file_atomically(path, failing)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_temporary_names_are_unique_hidden_and_recognised(tmp_path):
    names = {atomic_files.temporary_name(tmp_path / "dataset") for _ in range(100)}
    assert len(names) == 100
    for name in names:
        assert name.name.startswith(".dataset.")
        assert atomic_files.TEMPORARY_PATTERN.match(name.name)
    assert atomic_files.temporary_name(tmp_path / "a.json").suffix == ".json"
    assert not atomic_files.TEMPORARY_PATTERN.match("dataset")
    assert not atomic_files.TEMPORARY_PATTERN.match(".bimlabel.lock")


def test_a_folder_written_atomically_replaces_the_old_one_whole(tmp_path):
    folder = tmp_path / "batch"

    def first(tmp):
        (tmp / "a.txt").write_text("1")
        (tmp / "b.txt").write_text("1")

    atomic_files.write_folder_atomically(folder, first)
    atomic_files.write_folder_atomically(folder, lambda tmp: (tmp / "a.txt").write_text("2"))
    assert sorted(p.name for p in folder.iterdir()) == ["a.txt"]
    assert (folder / "a.txt").read_text() == "2"
    assert [p.name for p in tmp_path.iterdir()] == ["batch"]  # no temporary nor old folder left


def test_a_failing_folder_writer_leaves_the_old_folder_and_no_temporary(tmp_path):
    folder = atomic_files.write_folder_atomically(tmp_path / "batch", lambda tmp: (tmp / "a").write_text("old"))

    def failing(tmp):
        (tmp / "a").write_text("partial")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        atomic_files.write_folder_atomically(folder, failing)
    assert (folder / "a").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["batch"]


def test_folders_put_in_place_by_two_processes_at_once_are_each_whole(tmp_path):
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    with context.Pool(2) as pool:
        pool.starmap(_write_numbered_folder, [(str(tmp_path / "f"), i) for i in range(40)])
    files = sorted(p.name for p in (tmp_path / "f").iterdir())
    assert len(files) == 50 and len({p.read_text() for p in (tmp_path / "f").iterdir()}) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["f"]


def _write_numbered_folder(folder: str, number: int) -> None:
    def writer(tmp):
        for k in range(50):
            (tmp / f"{k:02d}").write_text(str(number))

    atomic_files.write_folder_atomically(folder, writer)


def test_stale_temporaries_are_removed_and_nothing_else(tmp_path):
    keep = [tmp_path / "dataset", tmp_path / ".bimlabel.lock", tmp_path / "x.json"]
    keep[0].mkdir()
    keep[1].write_text("")
    keep[2].write_text("{}")
    stale_folder = atomic_files.temporary_name(tmp_path / "dataset")
    stale_folder.mkdir()
    (stale_folder / "inner").write_text("x")
    stale_file = atomic_files.temporary_name(tmp_path / "x.json")
    stale_file.write_text("partial")
    old = atomic_files.temporary_name(tmp_path / "dataset", "old")
    old.mkdir()
    removed = atomic_files.remove_stale_temporaries(tmp_path)
    assert sorted(removed) == sorted([stale_folder, stale_file, old])
    assert sorted(tmp_path.iterdir()) == sorted(keep)


def test_a_file_in_the_way_of_a_folder_is_an_error_naming_it(tmp_path):
    (tmp_path / "f").write_text("a file, not a folder")
    with pytest.raises(OSError):
        atomic_files.write_folder_atomically(tmp_path / "f", lambda tmp: (tmp / "x").write_text("x"))
    assert (tmp_path / "f").read_text() == "a file, not a folder"
    assert [p.name for p in tmp_path.iterdir()] == ["f"]  # no temporary left
