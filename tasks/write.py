"""Write the site's dataset from its observations (thin wrapper over bimlabel_core.dataset.writer)."""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.dataset.writer import DatasetSettings, write_dataset


@task(cache_policy=NO_CACHE, task_run_name="write-dataset")
def write_site_dataset(site: str, manifests: list[dict], settings: DatasetSettings, site_out: str) -> dict:
    summary = write_dataset(site, manifests, settings, Path(site_out))
    get_run_logger().info("dataset: %s", {k: v for k, v in summary.items() if not isinstance(v, dict)})
    return summary
