"""An observation's manifest: what its run labelled, failed and skipped, the registration's residuals and
the element states, in OUT/<name>/cache/observations/<date>/manifest.json; the dataset and the report
are written from the manifests of every observation the cache holds."""

from __future__ import annotations

import json
from pathlib import Path

from bimlabel_core.config.site import Site
from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.runs.observation_batches import ObservationBatches

MANIFEST_FILE = "manifest.json"


def observation_folder(cache: str | Path, date: str) -> Path:
    """OUT/<name>/cache/observations/<date>: the observation's cameras, states and manifest."""
    return Path(cache) / "observations" / date


def write_manifest(plan: ObservationBatches, results: list[dict], cameras: dict, states: dict,
                   cache: str | Path) -> dict:
    """The observation's manifest, written to its folder and returned.

    Parameters
    ----------
    plan
        Its batches (observation_batches).
    results
        Per batch in plan order: ``folder``, ``images``, ``labels``, ``failed`` ([photo, reason]) and
        ``cached`` (labelled by an earlier run).
    cameras
        The poses step's ``skipped`` ([photo, reason]) and ``registration`` (its residual report).
    states
        The element states step's ``counts`` and ``unscheduled``.
    """
    manifest = {
        "date": plan.date, "images_dir": plan.images_dir, "images_in_cache": plan.images_in_cache,
        "batches": [r["folder"] for r in results], "photos": plan.posed,
        "labelled_photos": sum(r["images"] for r in results), "labels": sum(r["labels"] for r in results),
        "failed": [list(m) for m in plan.missing] + [f for r in results for f in r["failed"]],
        "skipped": cameras["skipped"], "cached_batches": sum(r["cached"] for r in results),
        "batches_total": len(results), "element_states": states["counts"],
        "unscheduled_elements": states["unscheduled"], "registration": cameras["registration"],
    }
    text = json.dumps(manifest, indent=1, sort_keys=True) + "\n"
    write_bytes_atomically(observation_folder(cache, plan.date) / MANIFEST_FILE, text.encode())
    return manifest


def read_manifests(site: Site, cache: str | Path) -> list[dict]:
    """The manifests of the site's observations that the cache holds, in the site file's order (a run
    of some dates keeps the others' results)."""
    manifests = []
    for observation in site.observations:
        path = observation_folder(cache, observation.date.isoformat()) / MANIFEST_FILE
        if path.is_file():
            manifests.append(json.loads(path.read_text()))
    return manifests
