"""Load the site's BIM model through the user's model cache (thin wrapper over bimlabel_core.bim.model_cache)."""

from __future__ import annotations

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.bim.ifc_model import IngestSettings
from bimlabel_core.bim.model_cache import is_cached_model, load_model, model_cache_dir, model_cache_folder
from bimlabel_core.config.site import CacheSettings


@task(cache_policy=NO_CACHE, task_run_name="load-model")
def load_model_folder(ifc_paths: list[str], settings: IngestSettings, cache: CacheSettings) -> str:
    """The model's folder in the user's model cache (triangulated when no run made it before, read
    otherwise); held in use until this process ends, so no other run evicts it while this run reads it."""
    cache_dir = model_cache_dir(cache)
    folder = model_cache_folder(ifc_paths, settings, cache_dir)
    cached = is_cached_model(folder)
    model = load_model(ifc_paths, settings, cache_dir, size_limit_bytes=cache.size_limit_bytes, hold=True)
    get_run_logger().info("model: %d elements, %d triangles, %s %s", model.num_elements, len(model.faces),
                          "read from the model cache" if cached else "triangulated into the model cache", folder)
    return str(folder)
