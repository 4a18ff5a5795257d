"""Remote inputs through the command line: an as-built table on the Samba share that changes between two
nightly runs gives the dataset a clean run of the new table gives."""

import os
import shutil
from pathlib import Path

from tests.flows.test_label_site import bimlabel, tree_digest

DATE = "2026-04-15"


def as_built_table(truth_site: Path, prefix: str) -> str:
    """``GlobalId,status``: every scheduled element whose name starts with `prefix` is not built."""
    rows = [line.split(",") for line in (truth_site.parent / "schedule.csv").read_text().splitlines()[1:]]
    ids = sorted(row[0] for row in rows if row[3].startswith(prefix))
    if not ids:
        raise AssertionError(f"no element named {prefix}* in the schedule")
    return "GlobalId,status\n" + "".join(f"{guid},not_built\n" for guid in ids)


def site_with_as_built(truth_site: Path, folder: Path, as_built: str, storage: str = "") -> Path:
    """A copy of the truth site whose first observation reads its as-built table from `as_built`."""
    folder.mkdir(parents=True)
    for name in ("model", "truth", "photos"):
        (folder / name).symlink_to(truth_site.parent / name)
    shutil.copy(truth_site.parent / "schedule.csv", folder / "schedule.csv")
    text = truth_site.read_text().replace('schedule = "schedule.csv"\n', f'schedule = "schedule.csv"\n{storage}', 1)
    text = text.replace(f'images = "photos/{DATE}"\n', f'images = "photos/{DATE}"\nas_built = "{as_built}"\n', 1)
    (folder / truth_site.name).write_text(text)
    return folder / truth_site.name


def test_an_as_built_table_changed_on_smb_between_runs_gives_the_dataset_of_a_clean_run(truth_site, smb_server,
                                                                                         tmp_path):
    remote = smb_server.root / "remote-inputs" / "as_built.csv"
    remote.parent.mkdir(exist_ok=True)
    remote.write_text(as_built_table(truth_site, "C"))  # the columns are not built yet
    storage = (f'\n[storage.smb]\nusername = "{smb_server.username}"\n'
               'password_env = "BIMLABEL_SMB_PASSWORD"\n')
    site = site_with_as_built(truth_site, tmp_path / "site", smb_server.url("remote-inputs", "as_built.csv"),
                              storage)
    env = {"BIMLABEL_SMB_PASSWORD": smb_server.password}
    out = tmp_path / "out"
    first = bimlabel("label", site, "--out", out, "--date", DATE, "--quiet", env=env)
    assert first.returncode == 0, first.stderr[-3000:]
    before = tree_digest(out / "demo_truth" / "dataset")

    remote.write_text(as_built_table(truth_site, "B"))  # the next night: the beams are not built
    stat = remote.stat()
    os.utime(remote, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**10))
    second = bimlabel("label", site, "--out", out, "--date", DATE, "--quiet", env=env)
    assert second.returncode == 0, second.stderr[-3000:]
    after = tree_digest(out / "demo_truth" / "dataset")

    local = tmp_path / "clean" / "as_built.csv"
    local.parent.mkdir()
    local.write_text(remote.read_text())
    clean_site = site_with_as_built(truth_site, tmp_path / "clean" / "site", str(local))
    clean = bimlabel("label", clean_site, "--out", tmp_path / "clean" / "out", "--date", DATE, "--quiet")
    assert clean.returncode == 0, clean.stderr[-3000:]
    assert after == tree_digest(tmp_path / "clean" / "out" / "demo_truth" / "dataset")
    assert after != before  # the first night's table did label other elements


def test_prefect_retries_a_listing_only_when_the_server_was_unreachable():
    from prefect.states import Completed, Failed

    from bimlabel_core.storage.errors import StorageError
    from tasks.fetch import _transient_failure

    def retried(exc: Exception) -> bool:
        return _transient_failure(None, None, Failed(data=exc))

    assert not retried(StorageError("smb://nas/photos: the server refused the login of user 'x'", "auth"))
    assert not retried(StorageError("smb://nas/photos: folder not found", "missing"))
    assert not retried(StorageError("smb://nas/photos: listing refused: access denied", "permanent"))
    assert not retried(ValueError("site.toml: storage.smb.timout: 'timout' is not an option of smb://"))
    assert retried(StorageError("smb://nas/photos: cannot reach the server after 4 attempts", "unreachable"))
    assert retried(RuntimeError("something unexpected"))
    assert _transient_failure(None, None, Completed(data=[]))


def test_two_inputs_of_one_name_get_their_own_copies(tmp_path):
    from bimlabel_core.storage.inputs import input_copy_path

    first = input_copy_path("smb://nas/a/model.ifc", tmp_path, "model.ifc")
    second = input_copy_path("smb://nas/b/model.ifc", tmp_path, "model.ifc")
    assert first != second and first.name == second.name == "model.ifc"
    assert input_copy_path("smb://nas/a/model.ifc", tmp_path, "model.ifc") == first


def without_one_column(model: Path, target: Path) -> Path:
    """The model with its first column (by GlobalId) removed: what a weekly model update looks like."""
    import ifcopenshell

    file = ifcopenshell.open(str(model))
    column = sorted(file.by_type("IfcColumn"), key=lambda e: e.GlobalId)[0]
    file.remove(column)
    file.write(str(target))
    return target


def test_an_ifc_model_replaced_on_sftp_between_runs_gives_the_dataset_of_a_clean_run(truth_site, sftp_server,
                                                                                      tmp_path):
    remote = sftp_server.root / "remote-model" / "frame.ifc"
    remote.parent.mkdir()
    shutil.copy(truth_site.parent / "model" / "frame.ifc", remote)
    site = tmp_path / "site"
    site.mkdir()
    for name in ("truth", "photos"):
        (site / name).symlink_to(truth_site.parent / name)
    shutil.copy(truth_site.parent / "schedule.csv", site / "schedule.csv")
    storage = '\n[storage.sftp]\npassword_env = "BIMLABEL_SFTP_PASSWORD"\nlook_for_keys = false\n'
    url = sftp_server.url("remote-model", "frame.ifc")
    text = truth_site.read_text().replace('ifc = ["model/frame.ifc"]', f'ifc = ["{url}"]')
    text = text.replace('schedule = "schedule.csv"\n', f'schedule = "schedule.csv"\n{storage}', 1)
    (site / truth_site.name).write_text(text)
    env = {"BIMLABEL_SFTP_PASSWORD": sftp_server.password}
    out = tmp_path / "out"
    first = bimlabel("label", site / truth_site.name, "--out", out, "--date", DATE, "--quiet", env=env)
    assert first.returncode == 0, first.stderr[-3000:]
    before = tree_digest(out / "demo_truth" / "dataset")

    without_one_column(truth_site.parent / "model" / "frame.ifc", remote)  # the model of the next week
    stat = remote.stat()
    os.utime(remote, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**10))
    second = bimlabel("label", site / truth_site.name, "--out", out, "--date", DATE, "--quiet", env=env)
    assert second.returncode == 0, second.stderr[-3000:]
    after = tree_digest(out / "demo_truth" / "dataset")

    clean_site = tmp_path / "clean"
    shutil.copytree(truth_site.parent, clean_site, symlinks=True)
    shutil.copy(remote, clean_site / "model" / "frame.ifc")
    clean = bimlabel("label", clean_site / truth_site.name, "--out", tmp_path / "clean-out", "--date", DATE,
                     "--quiet")
    assert clean.returncode == 0, clean.stderr[-3000:]
    assert after == tree_digest(tmp_path / "clean-out" / "demo_truth" / "dataset")
    assert after != before
