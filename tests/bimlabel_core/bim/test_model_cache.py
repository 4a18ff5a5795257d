"""bimlabel_core.bim.model_cache: the model cache every run of the user shares, safe for concurrent runs."""

import hashlib
import multiprocessing
import os
import textwrap
import time

import numpy as np

from bimlabel_core.bim.ifc_model import IngestSettings
from bimlabel_core.bim.model_cache import (
    is_cached_model,
    load_model,
    model_cache_dir,
    model_cache_folder,
    read_cached_model,
)
from bimlabel_core.config.site import CacheSettings, read_site
from bimlabel_core.files.user_cache import CACHE_ENV, lock_path, release_held_entries
from bimlabel_core.synth.ifc_builder import ModelBuilder

OPEN_HOUSE = ("ifc", "samples", "IfcOpenHouse_IFC4.ifc")
DAY_NS = 86_400 * 10**9


def _model_digest(model) -> str:
    digest = hashlib.sha256()
    for array in (model.vertices_m, model.faces, model.face_element):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def _load_at_once(paths: list[str], cache_dir: str, start, results) -> None:
    start.wait(60)
    model = load_model(paths, IngestSettings(), cache_dir)
    results.put((model.num_elements, _model_digest(model)))


def test_two_processes_loading_one_model_at_once_both_get_it_and_one_entry_results(shared_data, tmp_path):
    paths = [str(shared_data.joinpath(*OPEN_HOUSE))]
    cache_dir = tmp_path / "models"
    context = multiprocessing.get_context("spawn")
    start, results = context.Barrier(2), context.Queue()
    loaders = [context.Process(target=_load_at_once, args=(paths, str(cache_dir), start, results))
               for _ in range(2)]
    for loader in loaders:
        loader.start()
    got = [results.get(timeout=120) for _ in loaders]
    for loader in loaders:
        loader.join(60)
    assert [loader.exitcode for loader in loaders] == [0, 0]
    folder = model_cache_folder(paths, IngestSettings(), cache_dir)
    assert sorted(os.listdir(cache_dir)) == [folder.name, lock_path(folder).name]  # no temporaries left
    cached = read_cached_model(folder)
    assert got == [(cached.num_elements, _model_digest(cached))] * 2
    assert cached.num_elements > 0


def test_the_site_files_cache_folder_wins_over_the_environment_which_wins_over_the_default(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(CACHE_ENV)
    assert model_cache_dir(CacheSettings()) == tmp_path / "xdg" / "bimlabel" / "models"
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "env"))
    assert model_cache_dir(CacheSettings()) == tmp_path / "env" / "models"
    site_file = tmp_path / "site" / "site.toml"
    site_file.parent.mkdir()
    site_file.write_text(textwrap.dedent("""\
        name = "mini"
        ifc = "model.ifc"

        [cache]
        folder = "shared-cache"

        [[observations]]
        date = 2015-06-26
        images = "photos"
        reconstruction = "sfm"
        registration = "identity"
        """))
    assert model_cache_dir(read_site(site_file).cache) == tmp_path / "site" / "shared-cache" / "models"


def _box_model(tmp_path, name: str, x_m: float):
    """A model of two columns at x_m (models of the same size, told apart by x_m)."""
    builder = ModelBuilder.new()
    for k in range(2):
        builder.box("IfcColumn", f"C{k}", (x_m + k, 0.0, 0.0), (0.4, 0.4, 3.0))
    return [builder.write(tmp_path / f"{name}.ifc")]


def _age(folder, days: int) -> None:
    used = time.time_ns() - days * DAY_NS
    os.utime(folder, ns=(used, used))


def test_a_new_model_evicts_the_least_recently_used_beyond_the_limit_never_itself(tmp_path):
    cache_dir = tmp_path / "models"
    settings = IngestSettings()
    a, b, c = (_box_model(tmp_path, name, x_m) for name, x_m in (("a", 0.0), ("b", 10.0), ("c", 20.0)))
    load_model(a, settings, cache_dir)
    load_model(b, settings, cache_dir)
    folders = {name: model_cache_folder(paths, settings, cache_dir)
               for name, paths in zip("abc", (a, b, c), strict=True)}
    _age(folders["a"], 2)
    _age(folders["b"], 3)
    load_model(a, settings, cache_dir)  # a use: now a is the most recently used
    limit = int(sum(f.stat().st_size for f in folders["a"].iterdir()) * 2.5)  # room for two models
    load_model(c, settings, cache_dir, size_limit_bytes=limit)
    assert is_cached_model(folders["a"]) and is_cached_model(folders["c"])
    assert not folders["b"].exists()
    load_model(b, settings, cache_dir, size_limit_bytes=1)  # the one just written stays, even alone
    assert [p.name for p in cache_dir.iterdir() if p.is_dir()] == [folders["b"].name]


def test_a_model_held_for_the_run_is_not_evicted_by_a_later_one(tmp_path):
    cache_dir = tmp_path / "models"
    settings = IngestSettings()
    a, b = _box_model(tmp_path, "a", 0.0), _box_model(tmp_path, "b", 10.0)
    try:
        load_model(a, settings, cache_dir, hold=True)
        _age(model_cache_folder(a, settings, cache_dir), 9)
        load_model(b, settings, cache_dir, size_limit_bytes=1)
        assert is_cached_model(model_cache_folder(a, settings, cache_dir))
    finally:
        release_held_entries()
    load_model(_box_model(tmp_path, "c", 20.0), settings, cache_dir, size_limit_bytes=1)
    assert not model_cache_folder(a, settings, cache_dir).exists()
