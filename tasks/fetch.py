"""Fetch photos and inputs from local folders, SMB, SFTP or S3 (thin wrappers over bimlabel_core.storage.fetch)."""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.config.site import Site, is_url
from bimlabel_core.storage import fetch


def _transient_failure(task, task_run, state) -> bool:
    """Prefect's retry condition: try a listing again only when the server could not be reached; a
    refused login, a missing folder or a wrong option fails at once (list_images has already retried
    what it could)."""
    try:
        state.result()
    except fetch.StorageError as exc:
        return exc.transient
    except ValueError:
        return False
    except Exception:
        return True
    return True


@task(retries=3, retry_delay_seconds=[2, 5, 15], retry_condition_fn=_transient_failure, cache_policy=NO_CACHE,
      task_run_name="list-{url}")
def list_photos(url: str, site: Site) -> list[fetch.RemoteFile]:
    return fetch.list_images(url, fetch.storage_options_for(url, site))


@task(cache_policy=NO_CACHE, task_run_name="fetch-{batch_name}")
def fetch_photos(files: list[fetch.RemoteFile], url: str, site: Site, dest_dir: str, batch_name: str) -> dict:
    """Photos of one batch into dest_dir (files already complete are kept); per-file failures are
    reported, not raised."""
    report = fetch.fetch_files(files, url, dest_dir, fetch.storage_options_for(url, site))
    if report.fetched:
        get_run_logger().info("%s: fetched %d photos (%d bytes), %d already there", batch_name,
                              len(report.fetched), report.bytes_fetched, len(report.skipped))
    return {"failed": [list(f) for f in report.failed], "bytes": report.bytes_fetched}


def local_input(location: str, site: Site, cache_dir: Path, name: str) -> str:
    """A local path for an input (model file, reconstruction, table): itself, or its copy in the cache,
    revalidated against the storage on every call (fetched again when the remote one changed)."""
    if not is_url(location):
        return location
    dest = fetch.input_copy_path(location, cache_dir, name)
    return str(fetch.fetch_location(location, dest, fetch.storage_options_for(location, site)))
