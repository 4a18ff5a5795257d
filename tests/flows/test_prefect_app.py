"""flows.prefect_app: the app of the servers bimlabel starts (its changes to Prefect's own app)."""

import pytest

# importing Prefect's server in this process imports FastAPI's telemetry, which imports a deprecated
# opentelemetry module (not ours to fix)
pytestmark = pytest.mark.filterwarnings("ignore:The opentelemetry._logs module is deprecated:DeprecationWarning")


@pytest.fixture()
def prefect_server(monkeypatch):
    """prefect.server.api.server, its create_app and SQLite begin restored after the test."""
    from prefect.server.api import server
    from prefect.server.database import configurations

    monkeypatch.setattr(server, "create_app", server.create_app)
    sqlite = configurations.AioSqliteConfiguration
    monkeypatch.setattr(sqlite, "begin_transaction", sqlite.begin_transaction)
    return server


def test_in_process_clients_get_the_app_without_rebuilding_settings(prefect_server, monkeypatch):
    from prefect.logging import configuration

    from flows import prefect_app

    app = prefect_app.create_app()
    calls = []
    monkeypatch.setattr(configuration, "setup_logging", lambda *a, **k: calls.append(1))
    assert prefect_server.create_app() is app
    from prefect.server.api.clients import OrchestrationClient

    assert OrchestrationClient()._http_client._transport.app is app
    assert calls == []  # neither call re-ran Prefect's logging set-up
    other = prefect_server.create_app(ignore_cache=True)  # anything but a plain call is Prefect's own
    assert other is not app and calls == [1]


def test_sqlite_transactions_begin_immediate(prefect_server, tmp_path):
    import asyncio

    import sqlalchemy as sa
    from prefect.server.database import configurations
    from sqlalchemy.ext.asyncio import AsyncSession, create_async_engine

    from flows import prefect_app

    prefect_app.create_app()
    modes = []

    async def run() -> None:
        engine = create_async_engine(f"sqlite+aiosqlite:///{tmp_path / 'db.sqlite'}")
        config = configurations.AioSqliteConfiguration(connection_url=str(engine.url))
        async with AsyncSession(engine) as session:
            async with config.begin_transaction(session, with_for_update=False):
                modes.append(configurations.SQLITE_BEGIN_MODE.get())
                await session.execute(sa.text("SELECT 1"))
        await engine.dispose()

    asyncio.run(run())
    assert modes == ["IMMEDIATE"]
