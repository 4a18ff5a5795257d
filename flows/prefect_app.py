"""The Prefect API app of the servers bimlabel starts itself (`bimlabel server start`, and the temporary
server of a run when none is up): Prefect's own app, with its SQLite transactions begun IMMEDIATE and
its in-process clients served without rebuilding their settings.

Prefect begins most SQLite transactions DEFERRED. When the API and the task-run recorder both write
(a subflow's task run is created while the states of the tasks before it are recorded), the deferred
one cannot upgrade its read lock and fails at once with "database is locked" (SQLite does not wait
for a lock it could deadlock on); the client then gets a 503 and sleeps 2 s before its retry, in about
every second short run here (PrefectHQ/prefect#18934). Begun IMMEDIATE, a writer takes the lock
first and waits its turn under the busy timeout instead. Servers started by anyone else are left as
they are; PostgreSQL databases are not touched.
"""

from __future__ import annotations

from collections.abc import AsyncGenerator
from contextlib import asynccontextmanager


def create_app():
    """Uvicorn factory (``--factory flows.prefect_app:create_app``)."""
    _begin_sqlite_transactions_immediate()
    from prefect.server.api import server

    app = server.create_app()  # ephemeral, final, webserver-only: from the environment, as Prefect sets them
    _serve_in_process_clients_from(server, app)
    return app


def _serve_in_process_clients_from(server, app) -> None:
    """The server's own services reach the API through in-process clients, each made by calling
    `create_app()` with no arguments, which returns the app already built (Prefect caches it by a hash
    of the settings) but first hashes every setting and reapplies the logging configuration: about
    0.1 s a call, two of them before the server answers its first request. In this process the
    settings never change after the start, so such a call returns the app at once."""
    original = server.create_app
    if getattr(original, "bimlabel_app", None) is not None:
        return

    def create_app(settings=None, ephemeral: bool = False, webserver_only: bool = False, final: bool = False,
                   ignore_cache: bool = False):
        if settings is None and not (ephemeral or webserver_only or final or ignore_cache):
            return app
        return original(settings, ephemeral, webserver_only, final, ignore_cache)

    create_app.bimlabel_app = app
    server.create_app = create_app


def _begin_sqlite_transactions_immediate() -> None:
    from prefect.server.database import configurations

    sqlite = configurations.AioSqliteConfiguration
    original = sqlite.begin_transaction
    if getattr(original, "bimlabel_immediate", False):
        return

    @asynccontextmanager
    async def begin_transaction(self, session, with_for_update: bool = False) -> AsyncGenerator:
        async with original(self, session, with_for_update=True) as transaction:
            yield transaction

    begin_transaction.bimlabel_immediate = True
    sqlite.begin_transaction = begin_transaction
