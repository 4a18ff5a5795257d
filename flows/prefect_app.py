"""The Prefect API app of the servers bimlabel starts (`bimlabel server start`, and the temporary
server of a run when none is up): Prefect's own app, with its SQLite transactions begun IMMEDIATE and
its in-process clients served the app without rebuilding their settings (both patches, with their
reasons, are in flows.prefect_patches). Servers started by anyone else are left as they are.
"""

from __future__ import annotations

from flows import prefect_patches


def create_app():
    """Uvicorn factory (``--factory flows.prefect_app:create_app``)."""
    prefect_patches.begin_sqlite_transactions_immediate()
    from prefect.server.api import server

    app = server.create_app()  # ephemeral, final, webserver-only: from the environment, as Prefect sets them
    prefect_patches.serve_in_process_clients_from(app)
    return app
