"""The Prefect API app of the servers bimlabel starts itself (`bimlabel server start`, and the temporary
server of a run when none is up): Prefect's own app, with its SQLite transactions begun IMMEDIATE.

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
    from prefect.server.api.server import create_app as prefect_create_app

    return prefect_create_app()  # ephemeral, final, webserver-only: from the environment, as Prefect sets them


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
