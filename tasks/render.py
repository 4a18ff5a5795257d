"""Render and label one batch of photos (thin wrapper over bimlabel_core.labels.label_batch)."""

from __future__ import annotations

import threading
from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.labels.batch_summary import is_labelled_batch, read_batch_summary, summarise_records
from bimlabel_core.labels.label_job import LabelJob
from bimlabel_core.labels.labelling_state import LabellingState

_STATE: LabellingState | None = None
_STATE_LOCK = threading.Lock()


def labelling_state() -> LabellingState:
    """What this process keeps between the photo batches it labels (models, renderers, photo buffers, and
    the slots that bound photos in flight), made by the first batch it labels. One per process: Prefect
    runs the batch tasks in threads of one process, or in Dask worker processes, each with its own. The
    tasks reach it through this function, not a global they refer to, so that Dask pickles them by
    reference (a LabellingState holds locks, which do not pickle)."""
    global _STATE
    with _STATE_LOCK:
        if _STATE is None:
            _STATE = LabellingState()
        return _STATE


@task(cache_policy=NO_CACHE, task_run_name="label-{batch_name}")
def label_batch(job: LabelJob, batches_dir: str, batch_name: str, fetched: dict | None = None) -> dict:
    """The batch's folder, from the cache when its inputs are unchanged; photos that failed to fetch
    are reported as failed and not labelled."""
    failed_fetch = dict(map(tuple, (fetched or {}).get("failed", [])))
    own_failed = {n: r for n, r in failed_fetch.items() if n in job.image_names}
    if failed_fetch:  # a neighbour (occlusion = "multiview") that failed is left out of the comparisons
        job = LabelJob(**{**job.__dict__, "image_names": tuple(n for n in job.image_names if n not in failed_fetch),
                          "photo_versions": tuple(v for v in job.photo_versions if v[0] not in failed_fetch),
                          "neighbours": tuple((n, tuple(m for m in names if m not in failed_fetch))
                                              for n, names in job.neighbours if n not in failed_fetch)})
    folder = job.batch_folder(batches_dir)
    cached = is_labelled_batch(folder)
    if cached:
        summary = read_batch_summary(folder)
    else:
        from bimlabel_core.labels.label_batch import run_label_job  # numba, OpenCV: not needed for a cached batch

        summary = summarise_records(run_label_job(job, folder, labelling_state()))  # what it wrote, not read back
    result = batch_result(folder, summary, cached, own_failed)
    get_run_logger().info("%s: %d photos, %d labels, %d failed%s", batch_name, result["images"], result["labels"],
                          len(result["failed"]), " (cached)" if cached else "")
    return result


@task(cache_policy=NO_CACHE, task_run_name="cached-batches-{observation}")
def cached_batches(folders: list[str], observation: str) -> list[dict]:
    """Batches an earlier run labelled from the same inputs (the flow found them): their results,
    read from their summaries, in one task rather than one each."""
    results = [batch_result(Path(folder), read_batch_summary(folder), True) for folder in folders]
    get_run_logger().info("%s: %d batches cached (%d photos, %d labels)", observation, len(results),
                          sum(r["images"] for r in results), sum(r["labels"] for r in results))
    return results


def release_labelling_memory() -> None:
    """Free what this process keeps between photo batches (LabellingState.release): called after the
    last batch, so that writing the dataset does not come on top of it."""
    with _STATE_LOCK:
        state = _STATE
    if state is not None:
        state.release()


def batch_result(folder: Path, summary: dict, cached: bool, failed_fetch: dict[str, str] | None = None) -> dict:
    """What the observation's manifest keeps of a batch (batch_summary's summary of it): its folder,
    counts and failures."""
    failed = summary["failed"] + [[n, f"fetch failed: {r}"] for n, r in sorted((failed_fetch or {}).items())]
    return {"folder": str(folder), "images": summary["images"], "labels": summary["labels"], "failed": failed,
            "cached": cached}
