"""The Prefect flows: a site flow, a subflow per observation, photo batches mapped as tasks.

Pipeline: fetch photos -> load model -> poses -> select elements -> render and label batches ->
write dataset -> report. Every step reads and writes paths and small records; big things go through
the cache under OUT/<name>/cache, keyed by the hashes of their inputs, so a rerun with nothing
changed renders nothing and writes byte-identical files.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Literal

from prefect import get_run_logger
from prefect.task_runners import ThreadPoolTaskRunner

from bimlabel_core.bim.categories import CategoryConfig, read_category_config
from bimlabel_core.bim.ifc_model import IngestSettings, ZipLimits
from bimlabel_core.config.site import COMPUTED, Site, is_url, read_site
from bimlabel_core.dataset.writer import DatasetSettings
from bimlabel_core.runs.observation_batches import ObservationBatches, PhotoBatch, observation_batches
from bimlabel_core.runs.observation_manifest import observation_folder, read_manifests, write_manifest
from bimlabel_core.runs.preflight import check_site_inputs
from bimlabel_core.runs.run_lock import output_lock
from bimlabel_core.storage.inputs import input_copy_path
from flows.failed_runs import failing_in_one_line
from flows.plain_parameters import plain_parameter_flow
from flows.task_runners import DASK_WORKERS, THREAD_WORKERS, task_runner_for
from tasks.fetch import fetch_photos, list_photos, local_input
from tasks.model import load_model_folder
from tasks.poses import observation_cameras
from tasks.render import cached_batches, label_batch, release_labelling_memory
from tasks.report import write_clashes, write_report, write_visibility
from tasks.select import computed_as_built, select_elements, site_schedule
from tasks.write import write_site_dataset


def _progress(futures: list, label: str):
    """A progress bar over the batches on a terminal (the CLI sets BIMLABEL_PROGRESS), else the futures."""
    import os

    if os.environ.get("BIMLABEL_PROGRESS") != "1":
        return futures
    from tqdm import tqdm

    return tqdm(futures, desc=label, unit="batch", leave=False)


@plain_parameter_flow(name="label-observation", flow_run_name="{site_name}-{date}",
                      task_runner=ThreadPoolTaskRunner(max_workers=THREAD_WORKERS))
@failing_in_one_line
def label_observation(site_file: str, site_name: str, date: str, model_folder: str, categories: tuple[str, ...],
                      schedule: str | None, ifc_paths: list[str], site_out: str, backend: str,
                      batch_size: int) -> dict:
    """One observation: poses, element states, then photo batches (fetch overlapped with rendering).
    Parameters are paths and small values (they are stored with the flow run)."""
    site = read_site(site_file)
    (observation,) = site.observations_for([date])
    cache = Path(site_out) / "cache"
    folder = str(observation_folder(cache, date))
    reconstruction = local_input(observation.reconstruction, site, cache, f"{date}-reconstruction")
    photos = list_photos(observation.images, site)
    cameras = observation_cameras(reconstruction, observation.registration, ifc_paths[0], folder, date,
                                  observation.images, photos, site, model_folder)
    if observation.as_built == COMPUTED:
        as_built = computed_as_built(model_folder, reconstruction, cameras["registration"]["world_from_sfm"], folder,
                                     date)
    elif observation.as_built:
        as_built = local_input(observation.as_built, site, cache, f"{date}-as_built.csv")
    else:
        as_built = None
    states = select_elements(model_folder, schedule, as_built, date, folder)
    plan = observation_batches(site_name, observation, site.labels,
                               replace(site.render, backend=backend, batch_size=batch_size), model_folder,
                               categories, states["states"], cameras["cameras"], cameras["images"], photos, cache,
                               cameras["points"])
    labelling = [_label(batch, plan, observation.images, site) for batch in plan.to_label]
    earlier = cached_batches(plan.labelled_folders, f"{site_name}-{date}") if plan.labelled_folders else []
    results = plan.in_order(earlier, [f.result() for f in _progress(labelling, f"{site_name} {date}")])
    return write_manifest(plan, results, cameras, states, cache)


def _label(batch: PhotoBatch, plan: ObservationBatches, images: str, site: Site):
    """The batch's label task, after a fetch task of its photos when they are remote."""
    fetched = fetch_photos.submit([*batch.photos, *batch.neighbour_photos], images, site, plan.images_dir, batch.name) \
        if plan.images_in_cache else None
    return label_batch.submit(batch.job, plan.batches_dir, batch.name, fetched)


@plain_parameter_flow(name="label-site", flow_run_name="{site_file}")
@failing_in_one_line
def label_site(site_file: str, out: str = "out", dates: list[str] | None = None, backend: str | None = None,
               seed: int | None = None, batch_size: int | None = None,
               runner: Literal["threads", "dask"] = "threads", dask_address: str | None = None,
               dask_workers: int = DASK_WORKERS, wait_for_lock: bool = True, preflight: bool = True) -> dict:
    """Label a site: every observation, or only `dates`; the dataset always holds every observation
    whose results are in the cache (so a rerun of one date keeps the others). runner: where the photo
    batches run (flows.task_runners): threads in this process, or a Dask cluster (the scheduler at
    dask_address, else a temporary local one of dask_workers processes for the whole run).

    One run at a time writes OUT/<name> (bimlabel_core.runs.run_lock): wait_for_lock, wait for a run that
    holds it, else fail at once naming it. preflight: parse every local input first, before anything
    is written (the command line has done it already when it passes False)."""
    site = read_site(site_file)
    site_out = Path(out) / site.name
    if preflight:
        check_site_inputs(site, dates, site_out)

    def waiting(holder: str) -> None:
        get_run_logger().warning("%s: waiting for the run that holds it (%s)", site_out, holder)

    with output_lock(site_out, wait=wait_for_lock, on_wait=waiting):
        try:
            return _label_site(site, site_out, dates, backend, seed, batch_size, runner, dask_address, dask_workers)
        except ValueError as exc:  # a remote input's problem names its URL, not its copy in the cache
            named = _name_remote_inputs(str(exc), site, site_out / "cache")
            if named == str(exc):
                raise
            raise ValueError(named) from None


def _name_remote_inputs(message: str, site, cache: Path) -> str:
    """`message` with each copy of a remote input (bimlabel_core.storage.inputs.input_copy_path) replaced by its URL."""
    import re

    locations = [*site.ifc, site.schedule, site.categories]
    for observation in site.observations:
        locations += [observation.reconstruction, observation.as_built]
    by_folder = {input_copy_path(url, cache, "x").parent.name: url for url in locations if url and is_url(url)}
    pattern = re.escape(str(cache / "inputs")) + r"/([0-9a-f]{16})/[^\s:]+"
    return re.sub(pattern, lambda m: by_folder.get(m.group(1), m.group(0)), message)


def _label_site(site, site_out: Path, dates: list[str] | None, backend: str | None, seed: int | None,
                batch_size: int | None, runner: str, dask_address: str | None, dask_workers: int) -> dict:
    """label_site's body, with the output's lock held."""
    cache = site_out / "cache"
    config = read_category_config(local_input(site.categories, site, cache, "categories.toml")) \
        if site.categories else CategoryConfig()
    ifc_paths = [local_input(p, site, cache, Path(p).name) for p in site.ifc]
    zip_limits = ZipLimits(site.model.ifczip_max_bytes, site.model.ifczip_max_ratio)
    model_folder = load_model_folder(ifc_paths, IngestSettings(categories=config, zip_limits=zip_limits),
                                     site.cache)
    schedule_path = local_input(site.schedule, site, cache, "schedule.csv") if site.schedule else None
    schedule = site_schedule(schedule_path, ifc_paths, model_folder, str(cache))
    backend = backend or site.render.backend
    batch_size = batch_size or site.render.batch_size
    with task_runner_for(runner, dask_address, dask_workers) as task_runner:
        observe = label_observation.with_options(task_runner=task_runner)
        for observation in site.observations_for(dates):
            date = observation.date.isoformat()
            observe(str(site.path), site.name, date, model_folder, config.categories, schedule, ifc_paths,
                    str(site_out), backend, batch_size)
    release_labelling_memory()  # the photo buffers and ray tables, before the dataset's records load
    manifests = read_manifests(site, cache)
    summary = write_site_dataset(site.name, manifests, DatasetSettings.for_site(site, config.categories, seed),
                                 str(site_out))
    visibility = write_visibility(model_folder, manifests, str(site_out))
    clashes = write_clashes(model_folder, manifests, str(site_out))
    report = {"site": site.name, "dataset": summary, "visibility": visibility, "clashing_pairs": clashes,
              "observations": [{**m, "batches": m["batches_total"]} for m in manifests]}
    get_run_logger().info("site %s: %d observations written", site.name, len(manifests))
    return write_report(report, str(site_out))
