"""Fetch photos and inputs from local folders, SMB, SFTP or S3 (thin wrappers over bimlabel_core.storage)."""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.config.site import Site, is_url
from bimlabel_core.storage.errors import StorageError
from bimlabel_core.storage.gates import TransferGates
from bimlabel_core.storage.inputs import fetch_location, input_copy_path
from bimlabel_core.storage.options import storage_options_for
from bimlabel_core.storage.photos import RemoteFile, fetch_files, list_images

_GATES = TransferGates()


def transfer_gates() -> TransferGates:
    """The per-server login lock and transfer slots of this process: the fetch tasks running at once share
    smbclient's one pooled connection per server, so they all take turns through these. The tasks reach
    them through this function, not a global they refer to, so that Dask pickles them by reference (the
    gates hold locks, which do not pickle)."""
    return _GATES


def _transient_failure(task, task_run, state) -> bool:
    """Prefect's retry condition: try a listing again only when the server could not be reached; a
    refused login, a missing folder or a wrong option fails at once (list_images has already retried
    what it could)."""
    try:
        state.result()
    except StorageError as exc:
        return exc.transient
    except ValueError:
        return False
    except Exception:
        return True
    return True


@task(retries=3, retry_delay_seconds=[2, 5, 15], retry_condition_fn=_transient_failure, cache_policy=NO_CACHE,
      task_run_name="list-{url}")
def list_photos(url: str, site: Site) -> list[RemoteFile]:
    return list_images(url, storage_options_for(url, site), gates=transfer_gates())


@task(cache_policy=NO_CACHE, task_run_name="fetch-{batch_name}")
def fetch_photos(files: list[RemoteFile], url: str, site: Site, dest_dir: str, batch_name: str) -> dict:
    """Photos of one batch into dest_dir (files already complete are kept); per-file failures are
    reported, not raised."""
    report = fetch_files(files, url, dest_dir, storage_options_for(url, site), gates=transfer_gates())
    if report.fetched:
        get_run_logger().info("%s: fetched %d photos (%d bytes), %d already there", batch_name,
                              len(report.fetched), report.bytes_fetched, len(report.skipped))
    return {"failed": [list(f) for f in report.failed], "bytes": report.bytes_fetched}


def local_input(location: str, site: Site, cache_dir: Path, name: str) -> str:
    """A local path for an input (model file, reconstruction, table): itself, or its copy in the cache,
    revalidated against the storage on every call (fetched again when the remote one changed)."""
    if not is_url(location):
        return location
    dest = input_copy_path(location, cache_dir, name)
    return str(fetch_location(location, dest, storage_options_for(location, site), gates=transfer_gates()))
