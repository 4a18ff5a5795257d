"""The user's model cache through the command line: a new output folder reuses the triangulated model."""

from bimlabel_core.bim.ifc_model import IngestSettings
from bimlabel_core.bim.model_cache import model_cache_folder
from bimlabel_core.config.site import read_site
from tests.flows.test_label_site import bimlabel

TRIANGULATED = "triangulated into the model cache"
READ = "read from the model cache"


def test_a_second_label_run_into_a_new_output_folder_does_not_triangulate_again(truth_site, tmp_path):
    env = {"BIMLABEL_CACHE_DIR": str(tmp_path / "user-cache")}
    site = read_site(truth_site)
    date = site.observations[0].date.isoformat()
    first = bimlabel("label", truth_site, "--out", tmp_path / "out1", "--date", date, env=env)
    assert first.returncode == 0, first.stderr
    assert TRIANGULATED in first.stdout + first.stderr and READ not in first.stdout + first.stderr
    (entry,) = [p for p in (tmp_path / "user-cache" / "models").iterdir() if p.is_dir()]
    assert entry == model_cache_folder(list(site.ifc), IngestSettings(), tmp_path / "user-cache" / "models")
    meta = (entry / "meta.json").stat()

    second = bimlabel("label", truth_site, "--out", tmp_path / "out2", "--date", date, env=env)
    assert second.returncode == 0, second.stderr
    log = second.stdout + second.stderr
    assert READ in log and TRIANGULATED not in log
    assert (entry / "meta.json").stat().st_ino == meta.st_ino  # the same entry, not one written again
    assert [p for p in (tmp_path / "user-cache" / "models").iterdir() if p.is_dir()] == [entry]
    assert not (tmp_path / "out2" / site.name / "cache" / "models").exists()
    assert (tmp_path / "out2" / site.name / "dataset" / "annotations" / "instances_train.json").is_file()
