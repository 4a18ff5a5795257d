"""bimlabel_core.atomic_files: a file is replaced whole or not at all."""

import pytest

from bimlabel_core import atomic_files


def test_an_atomic_write_that_fails_leaves_the_old_file(tmp_path):
    path = atomic_files.write_bytes_atomically(tmp_path / "x.json", b"old")

    def failing(tmp):
        tmp.write_bytes(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_files.write_file_atomically(path, failing)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]
