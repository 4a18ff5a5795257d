"""The Prefect flows: a site flow, a subflow per observation, photo batches mapped as tasks.

Pipeline: fetch photos -> load model -> poses -> select elements -> render and label batches ->
write dataset -> report. Every step reads and writes paths and small records; big things go through
the cache under OUT/<name>/cache, keyed by the hashes of their inputs, so a rerun with nothing
changed renders nothing and writes byte-identical files.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.task_runners import ThreadPoolTaskRunner

from bimlabel_core.bim.categories import CategoryConfig, read_category_config
from bimlabel_core.bim.ifc_model import IngestSettings, ZipLimits
from bimlabel_core.config.site import COMPUTED, is_url, read_site
from bimlabel_core.dataset.writer import DatasetSettings
from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.fourd.schedule_cache import schedule_table
from bimlabel_core.labels.batch_summary import is_labelled_batch
from bimlabel_core.labels.label_job import LabelJob
from bimlabel_core.runs.preflight import check_site_inputs
from bimlabel_core.runs.run_lock import output_lock
from bimlabel_core.storage.fetch import input_copy_path, is_fetched
from flows.plain_parameters import plain_parameter_flow
from flows.task_runners import DASK_WORKERS, THREAD_WORKERS, task_runner_for
from tasks.fetch import fetch_photos, list_photos, local_input
from tasks.model import load_model_folder
from tasks.poses import observation_cameras
from tasks.render import cached_batches, label_batch, release_labelling_memory
from tasks.report import write_clashes, write_report, write_visibility
from tasks.select import computed_as_built, select_elements
from tasks.write import write_site_dataset

OVERLAYS_PER_OBSERVATION = 8


def _progress(futures: list, label: str):
    """A progress bar over the batches on a terminal (the CLI sets BIMLABEL_PROGRESS), else the futures."""
    import os

    if os.environ.get("BIMLABEL_PROGRESS") != "1":
        return futures
    from tqdm import tqdm

    return tqdm(futures, desc=label, unit="batch", leave=False)


@task(cache_policy=NO_CACHE, task_run_name="schedule")
def site_schedule(schedule_path: str | None, ifc_paths: list[str], model_folder: str, cache_dir: str) -> str | None:
    """The site's schedule as Parquet in the cache (None: no schedule, everything is due); the model
    folder's name, a digest of the IFC files, keys a schedule read from their 4D data."""
    table = schedule_table(schedule_path, ifc_paths, Path(model_folder).name, cache_dir)
    return None if table is None else str(table)


@plain_parameter_flow(name="label-observation", flow_run_name="{site_name}-{date}",
                      task_runner=ThreadPoolTaskRunner(max_workers=THREAD_WORKERS))
def label_observation(site_file: str, site_name: str, date: str, model_folder: str, categories: tuple[str, ...],
                      schedule: str | None, ifc_paths: list[str], site_out: str, backend: str,
                      batch_size: int) -> dict:
    """One observation: poses, element states, then photo batches (fetch overlapped with rendering).
    Parameters are paths and small values (they are stored with the flow run)."""
    site = read_site(site_file)
    (observation,) = site.observations_for([date])
    cache = Path(site_out) / "cache"
    folder = cache / "observations" / date
    reconstruction = local_input(observation.reconstruction, site, cache, f"{date}-reconstruction")
    cameras = observation_cameras(reconstruction, observation.registration.to_spec(), str(site.base_dir),
                                  ifc_paths[0], str(folder), date)
    if observation.as_built == COMPUTED:
        as_built = computed_as_built(model_folder, reconstruction, observation.registration.to_spec(),
                                     str(site.base_dir), ifc_paths[0], str(folder), date)
    else:
        as_built = local_input(observation.as_built, site, cache, f"{date}-as_built.csv") \
            if observation.as_built else None
    states = select_elements(model_folder, schedule, as_built, date, str(folder))
    listed = {f.name: f for f in list_photos(observation.images, site)}
    posed = cameras["images"]
    missing = [[name, "photo missing on the image source"] for name in posed if name not in listed]
    names = [name for name in posed if name in listed]
    remote = is_url(observation.images)
    images_dir = str(cache / "images" / date) if remote else observation.images
    step = max(1, len(names) // OVERLAYS_PER_OBSERVATION)
    overlays = set(names[::step][:OVERLAYS_PER_OBSERVATION])
    batches_dir = cache / "batches"
    slots = []  # per batch, in order: the folder an earlier run labelled it into, or its label task
    for start in range(0, len(names), batch_size):
        batch = names[start:start + batch_size]
        batch_name = f"{site_name}-{date}-{start // batch_size:04d}"
        job = LabelJob(model_folder=model_folder, states_path=states["states"], cameras_path=cameras["cameras"],
                       image_names=tuple(batch), images_dir=images_dir, observation_date=date, site=site_name,
                       categories=categories, backend=backend, min_visible_px=site.labels.min_visible_px,
                       min_visib_fract=site.labels.min_visib_fract,
                       overlay_names=tuple(n for n in batch if n in overlays), crops=site.labels.crops,
                       prefer=site.render.prefer, tie_tolerance_m=site.render.tie_tolerance_m,
                       photo_versions=tuple((n, f"{listed[n].size}:{listed[n].modified_us}") for n in batch))
        labelled_before = job.batch_folder(batches_dir)
        if is_labelled_batch(labelled_before) and (not remote or all(is_fetched(listed[n], images_dir) for n in batch)):
            slots.append(str(labelled_before))  # nothing to fetch or render: no tasks of its own
            continue
        fetched = fetch_photos.submit([listed[n] for n in batch], observation.images, site, images_dir,
                                      batch_name) if remote else None
        slots.append(label_batch.submit(job, str(batches_dir), batch_name, fetched))
    cached = [slot for slot in slots if isinstance(slot, str)]
    earlier = iter(cached_batches(cached, f"{site_name}-{date}") if cached else [])
    labelled = iter([f.result() for f in _progress([s for s in slots if not isinstance(s, str)],
                                                    f"{site_name} {date}")])
    results = [next(earlier) if isinstance(slot, str) else next(labelled) for slot in slots]
    manifest = {
        "date": date, "images_dir": images_dir, "images_in_cache": remote, "batches": [r["folder"] for r in results],
        "photos": len(posed), "labelled_photos": sum(r["images"] for r in results),
        "labels": sum(r["labels"] for r in results),
        "failed": missing + [f for r in results for f in r["failed"]],
        "skipped": cameras["skipped"], "cached_batches": sum(r["cached"] for r in results),
        "batches_total": len(results), "element_states": states["counts"],
        "unscheduled_elements": states["unscheduled"],
        "registration": json.loads((folder / "registration.json").read_text()),
    }
    write_bytes_atomically(folder / "manifest.json", (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
    return manifest


@plain_parameter_flow(name="label-site", flow_run_name="{site_file}")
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
    """`message` with each copy of a remote input (bimlabel_core.storage.fetch.input_copy_path) replaced by its URL."""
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
                                     str(cache / "models"))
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
    manifests = []
    for observation in site.observations:
        path = cache / "observations" / observation.date.isoformat() / "manifest.json"
        if path.is_file():
            manifests.append(json.loads(path.read_text()))
    settings = DatasetSettings(categories=config.categories, ratios=site.split.ratios,
                               split_by=site.split.split_by, seed=site.split.seed if seed is None else seed,
                               segmentation_format=site.labels.segmentation_format, photos=site.dataset.photos)
    summary = write_site_dataset(site.name, manifests, settings, str(site_out))
    visibility = write_visibility(model_folder, manifests, str(site_out))
    clashes = write_clashes(model_folder, manifests, str(site_out))
    report = {"site": site.name, "dataset": summary, "visibility": visibility, "clashing_pairs": clashes,
              "observations": [{**m, "batches": m["batches_total"]} for m in manifests]}
    get_run_logger().info("site %s: %d observations written", site.name, len(manifests))
    return write_report(report, str(site_out))
