"""Render and label one batch of photos (thin wrapper over bimlabel_core.label_batch)."""

from __future__ import annotations

import json
from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.label_job import LabelJob


@task(cache_policy=NO_CACHE, task_run_name="label-{batch_name}")
def label_batch(job: LabelJob, batches_dir: str, batch_name: str, fetched: dict | None = None) -> dict:
    """The batch's folder, from the cache when its inputs are unchanged; photos that failed to fetch
    are reported as failed and not labelled."""
    failed_fetch = dict(map(tuple, (fetched or {}).get("failed", [])))
    if failed_fetch:
        job = LabelJob(**{**job.__dict__, "image_names": tuple(n for n in job.image_names if n not in failed_fetch)})
    folder = Path(batches_dir) / job.cache_key()[:32]
    if (folder / "records.json").is_file():
        records = json.loads((folder / "records.json").read_text())
        cached = True
    else:
        from bimlabel_core.label_batch import run_label_job  # numba, OpenCV: not needed for a cached batch

        records = run_label_job(job, folder)
        cached = False
    failed = records["failed"] + [[n, f"fetch failed: {r}"] for n, r in sorted(failed_fetch.items())]
    labels = sum(len(r["labels"]) for r in records["images"])
    get_run_logger().info("%s: %d photos, %d labels, %d failed%s", batch_name, len(records["images"]), labels,
                          len(failed), " (cached)" if cached else "")
    return {"folder": str(folder), "images": len(records["images"]), "labels": labels, "failed": failed,
            "cached": cached}
