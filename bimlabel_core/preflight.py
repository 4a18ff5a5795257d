"""The pre-flight check: every local input of a site parsed before a run writes anything.

A run that would fail on its input fails here, with one ValueError line naming the file and the
problem, before the output folder is touched: the storage options, the category rules, every IFC
file (syntax, schema, .ifczip expansion limits), the schedule, each observation's as-built table,
reconstruction and registration, and the photos' presence. Remote inputs (URLs) are parsed by the
run right after it fetches them. What an earlier run already parsed from the same bytes (the model
cache, an observation's camera digest) is not parsed again, so a rerun stays cheap.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

from bimlabel_core.site import COMPUTED, Site, is_url

T = TypeVar("T")


def parsed(path: str | Path, what: str, parse: Callable[[], T]) -> T:
    """parse(), with any parsing error turned into one ValueError line that starts with `path`."""
    try:
        return parse()
    except (ValueError, csv.Error, OSError, KeyError, IndexError, TypeError) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        if isinstance(exc, UnicodeDecodeError):
            text = f"not UTF-8 text ({exc.reason} at byte {exc.start})"
        if text.startswith(str(path)):
            raise ValueError(text) from None
        raise ValueError(f"{path}: cannot read the {what}: {text}") from None


def check_site_inputs(site: Site, dates: Sequence[str] | None, site_out: str | Path) -> None:
    """Parse every local input of `site` for the observations of `dates` (all: None); ValueError
    naming the file and the problem. `site_out` (OUT/<name>) is only read: its caches say what was
    parsed before."""
    from bimlabel_core.categories import CategoryConfig, read_category_config
    from bimlabel_core.fetch import check_storage_options

    check_storage_options(site)
    config = parsed(site.categories, "category rules", lambda: read_category_config(site.categories)) \
        if site.categories and not is_url(site.categories) else CategoryConfig()
    cache = Path(site_out) / "cache"
    _check_ifc_files(site, config, cache)
    if site.schedule and not is_url(site.schedule):
        check_schedule(site.schedule)
    local_ifc = site.ifc[0] if not is_url(site.ifc[0]) else None
    for observation in site.observations_for(dates):
        if observation.as_built and observation.as_built != COMPUTED and not is_url(observation.as_built):
            check_as_built(observation.as_built)
        if not is_url(observation.reconstruction):
            _check_reconstruction(site, observation, local_ifc, cache / "observations" / observation.date.isoformat())


def _check_ifc_files(site: Site, config, cache: Path) -> None:
    """Each local IFC file opens (syntax, schema, zip limits), unless the model cache already holds
    a model made from exactly these files."""
    from bimlabel_core.cache import model_cache_folder
    from bimlabel_core.ifc_model import IngestSettings, ZipLimits, open_ifc

    local = [p for p in site.ifc if not is_url(p)]
    if not local:
        return
    for path in local:
        if not Path(path).is_file():
            raise ValueError(f"{site.path}: ifc: {path} does not exist")
    if len(local) == len(site.ifc):
        settings = IngestSettings(categories=config)  # as the run's model cache is keyed
        if (model_cache_folder(local, settings, cache / "models") / "meta.json").is_file():
            return
    limits = ZipLimits(site.model.ifczip_max_bytes, site.model.ifczip_max_ratio)
    for path in local:
        open_ifc(path, limits)


def check_schedule(path: str | Path) -> None:
    """The contract's schedule.csv parses (columns, ISO dates, finish not before start)."""
    from bimlabel_core.schedule import read_schedule_csv

    parsed(path, "schedule", lambda: read_schedule_csv(path))


def check_as_built(path: str | Path) -> None:
    """An as_built.csv parses (columns, statuses)."""
    from bimlabel_core.as_built import read_as_built_csv

    parsed(path, "as-built table", lambda: read_as_built_csv(path))


def _check_reconstruction(site: Site, observation, ifc_path: str | None, folder: Path) -> None:
    """The observation's reconstruction loads and registers, unless its camera table in the cache was
    made from the same files (bimlabel_core.pose_registration's digest)."""
    from bimlabel_core.pose_registration import observation_inputs_digest, register_reconstruction

    spec = observation.registration.to_spec()
    if isinstance(spec, dict) and spec.get("ifc_map_conversion") and ifc_path is None:
        return  # the model is remote: registered by the run once it is fetched
    reconstruction = observation.reconstruction
    digest = parsed(reconstruction, "reconstruction",
                    lambda: observation_inputs_digest(reconstruction, spec, site.base_dir, ifc_path))
    try:
        if (folder / "cameras.digest").read_text().strip() == digest and (folder / "cameras.parquet").is_file():
            return
    except OSError:
        pass
    parsed(reconstruction, "reconstruction",
           lambda: register_reconstruction(reconstruction, spec, site.base_dir, ifc_path))
