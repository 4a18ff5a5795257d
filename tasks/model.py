"""Load the site's BIM model through the Parquet cache (thin wrapper over bimlabel_core.bim.model_cache)."""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.bim.ifc_model import IngestSettings
from bimlabel_core.bim.model_cache import load_model, model_cache_folder


@task(cache_policy=NO_CACHE, task_run_name="load-model")
def load_model_folder(ifc_paths: list[str], settings: IngestSettings, cache_dir: str) -> str:
    """The cached model folder (built on the first run, read afterwards)."""
    model = load_model(ifc_paths, settings, Path(cache_dir))
    get_run_logger().info("model: %d elements, %d triangles", model.num_elements, len(model.faces))
    return str(model_cache_folder(ifc_paths, settings, Path(cache_dir)))
