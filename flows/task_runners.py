"""Task runners by name for the photo batches of an observation: `threads` (default) or `dask` (prefect-dask).

threads: a pool of THREAD_WORKERS threads in the flow's process; rendering releases the GIL (numba),
and the process's labelling state bounds the photos in flight whatever the number of threads
(bimlabel_core.labels.labelling_state.PHOTOS_IN_FLIGHT), while downloads and PNG writes overlap them.

dask: the batches run in the worker processes of a dask.distributed cluster, either a temporary local
one (`workers` processes of 2 threads, started for the whole site run and closed after it) or the one
whose scheduler is at `dask_address`. Each worker keeps its model and renderer between batches
(the process's labelling state keeps them), so they are built once per worker and observation. Task runs
report to the Prefect API from the workers: the API this process uses (a server, or a temporary one of
the run's) is pinned in the settings the tasks carry, so a worker never starts an API of its own.
Workers of a remote cluster must reach that API, import bimlabel, and see the same paths (site inputs
and OUT) as this machine.
"""

from __future__ import annotations

import importlib.util
import ipaddress
import os
import socket
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from typing import TYPE_CHECKING
from urllib.parse import urlparse

from bimlabel_core.runtime.malloc_heap import ARENAS
from flows import prefect_patches

if TYPE_CHECKING:
    from prefect.task_runners import TaskRunner

RUNNERS = ("threads", "dask")
"""Task runner names, the choices of `bimlabel label --runner`."""
THREAD_WORKERS = 4
"""Threads of the `threads` runner (the label-observation flow's own default)."""
DASK_WORKERS = 2
"""Worker processes of the temporary local Dask cluster."""
DASK_THREADS_PER_WORKER = 2
"""Threads per local worker: a second batch writes or fetches while the first renders."""
MISSING_DASK = "--runner dask needs prefect-dask and distributed: pip install 'bimlabel[dask]'"
CONNECT_TIMEOUT_S = 5.0
"""How long a check waits for the Dask scheduler at --dask-address."""


def task_runner_for(name: str, dask_address: str | None = None,
                    workers: int = DASK_WORKERS) -> AbstractContextManager[TaskRunner]:
    """A context that yields the task runner `name` for label_observation.with_options(task_runner=...);
    for `dask` without an address it holds a temporary local cluster of `workers` processes for its
    duration. Call it inside a flow run (the dask runner reads which API the run reports to)."""
    if name == "threads":
        from prefect.task_runners import ThreadPoolTaskRunner

        return nullcontext(ThreadPoolTaskRunner(max_workers=THREAD_WORKERS))
    elif name == "dask":
        if workers < 1:
            raise ValueError(f"dask workers: {workers} (at least 1)")
        return _dask_runner(dask_address, workers)
    else:
        raise ValueError(f"task runner {name!r} is not known (choose from {', '.join(RUNNERS)})")


@contextmanager
def _dask_runner(address: str | None, workers: int) -> Iterator[TaskRunner]:
    import logging

    distributed = _import_distributed()
    from prefect.settings import PREFECT_API_URL, temporary_settings
    from prefect_dask import DaskTaskRunner

    # tasks carry the settings to the workers: with the run's API URL in them, a worker reports there
    # (without it, each worker would start a temporary API of its own, seconds each, over one database)
    api_url = run_api_url()
    if address:
        with temporary_settings(updates={PREFECT_API_URL: api_url}):
            yield DaskTaskRunner(address=address)
        return
    # the local workers share this machine's cores: numba threads per worker so that they add up to them
    threads = max(1, (os.cpu_count() or 1) // workers)
    env = {"PREFECT_API_URL": api_url, "NUMBA_NUM_THREADS": str(threads), "DASK_LOGGING__DISTRIBUTED": "warning",
           "MALLOC_ARENA_MAX": str(ARENAS)}
    log = logging.getLogger("distributed")
    level = log.level
    log.setLevel(logging.WARNING)  # its INFO lines are the cluster's start and stop
    try:  # dashboard (or its HTTP server without bokeh) on a free port: never another run's 8787
        with temporary_settings(updates={PREFECT_API_URL: api_url}), \
                distributed.LocalCluster(n_workers=workers, threads_per_worker=DASK_THREADS_PER_WORKER,
                                         processes=True, dashboard_address=":0", env=env) as cluster:
            yield DaskTaskRunner(address=cluster.scheduler_address)
    finally:
        log.setLevel(level)


def run_api_url() -> str:
    """The URL of the Prefect API the current flow run reports to: PREFECT_API_URL's (a server, or the
    temporary one the CLI starts), else the temporary server Prefect 3 itself starts on 127.0.0.1."""
    from prefect.context import FlowRunContext

    context = FlowRunContext.get()
    if context is None or context.client is None:
        raise RuntimeError("run_api_url() is only known inside a flow run")
    url = str(context.client.api_url)
    if prefect_patches.is_in_process_api(url):  # no URL another process could use
        raise ValueError("the dask runner needs a Prefect API over HTTP: start one with `bimlabel server start`")
    return url


def check_runner_options(name: str, dask_address: str | None, dask_workers: int | None) -> None:
    """ValueError (one line) for runner options that do not go together: an unknown name, dask options
    without the dask runner, --dask-workers beside --dask-address, or the dask runner without prefect-dask."""
    if name not in RUNNERS:
        raise ValueError(f"task runner {name!r} is not known (choose from {', '.join(RUNNERS)})")
    if name != "dask":
        if dask_address or dask_workers is not None:
            raise ValueError("--dask-address and --dask-workers need --runner dask")
        return
    if dask_address and dask_workers is not None:
        raise ValueError("--dask-workers sizes the temporary local cluster; a cluster at --dask-address has its own")
    if dask_workers is not None and dask_workers < 1:
        raise ValueError(f"--dask-workers {dask_workers}: at least 1")
    # find_spec, not import: Prefect (which prefect_dask imports) must load after the CLI configures it
    if not all(importlib.util.find_spec(m) for m in ("distributed", "prefect_dask")):
        raise ValueError(MISSING_DASK)


def check_dask_scheduler(address: str) -> tuple[str, ...]:
    """The hosts of the workers of the Dask scheduler at `address`, checked before a run starts anything:
    ValueError (one line, naming the address) when it does not answer within CONNECT_TIMEOUT_S or has no
    workers. Imports distributed only, not Prefect (so the CLI may call it before configuring Prefect)."""
    try:
        import distributed
        from distributed.comm import get_address_host, parse_address, parse_host_port
    except ImportError:
        raise ValueError(MISSING_DASK) from None
    try:
        scheme, location = parse_address(address)
        host_port = parse_host_port(location, 8786) if scheme in ("tcp", "tls") else None
    except ValueError as exc:
        raise ValueError(f"--dask-address {address!r}: {exc}") from None
    if host_port:  # a refused connection fails now, not after the scheduler timeout
        try:
            socket.create_connection(host_port, timeout=CONNECT_TIMEOUT_S).close()
        except OSError as exc:
            raise ValueError(f"no dask scheduler answers at {address} ({exc.strerror or exc})") from None
    try:
        with distributed.Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False) as client:
            workers = list(client.scheduler_info()["workers"])
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f"no dask scheduler answers at {address} ({exc})") from None
    if not workers:
        raise ValueError(f"the dask scheduler at {address} has no workers")
    return tuple(sorted({get_address_host(w) for w in workers}))


def check_workers_reach_api(address: str, worker_hosts: tuple[str, ...]) -> None:
    """ValueError when workers of the scheduler at `address` run on other machines while the Prefect API
    listens on this machine's loopback (a temporary API always does). Call it after Prefect is configured."""
    from prefect.settings import PREFECT_API_URL

    api_host = urlparse(PREFECT_API_URL.value() or "http://127.0.0.1").hostname
    remote = [h for h in worker_hosts if not is_this_machine(h)]
    if remote and is_loopback(api_host):
        raise ValueError(f"dask workers at {', '.join(remote)} (scheduler {address}) cannot reach the Prefect API "
                         f"on {api_host}: run a Prefect server they can reach and set PREFECT_API_URL")


def is_loopback(host: str | None) -> bool:
    """Whether `host` (a name or an IP address) is this machine's loopback interface."""
    if host in (None, "localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def is_this_machine(host: str) -> bool:
    """Whether `host` is an address of this machine (a socket can be bound to it)."""
    if is_loopback(host):
        return True
    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.bind((host, 0))
        return True
    except OSError:
        return False


def _import_distributed():
    try:
        import distributed
        import prefect_dask  # noqa: F401
    except ImportError:
        raise ValueError(MISSING_DASK) from None
    return distributed
