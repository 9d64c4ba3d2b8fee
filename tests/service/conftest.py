"""Fixtures: every database test runs on SQLite (a temp file) and on PostgreSQL (a fresh schema).

PostgreSQL comes from DA_TEST_POSTGRES_URL (the Makefile sets it); each test gets its own schema via
`search_path`, so parallel runs and other tests never see each other's rows.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import pytest
import uvicorn
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from service.app import create_app
from service.client import Client
from service.db.models import Campaign, Job
from service.db.session import Database
from service.settings import Settings

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

POSTGRES_ENV = "DA_TEST_POSTGRES_URL"
T = TypeVar("T")


def _postgres_schema_url(base: str) -> Iterator[str]:
    schema = f"dalab_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    url = make_url(base).update_query_dict({"options": f"-csearch_path={schema}"})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'dalab.db'}"
        return
    base = os.environ.get(POSTGRES_ENV)
    if not base:
        pytest.skip(f"{POSTGRES_ENV} is not set, so there is no PostgreSQL server to test against")
    yield from _postgres_schema_url(base)


def make_settings(db_url: str, data_dir: Path, **overrides: object) -> Settings:
    values: dict[str, object] = dict(
        database_url=db_url,
        data_dir=data_dir,
        executor="inline",
        model_id="random:clip-tiny",
        lease_s=2.0,
        heartbeat_s=0.2,
        poll_s=0.05,
        retry_backoff_s=0.0,
        reap_every_s=0.2,
    )
    values.update(overrides)
    return Settings(**values)  # type: ignore[arg-type]


@pytest.fixture
def settings(db_url: str, tmp_path: Path) -> Settings:
    return make_settings(db_url, tmp_path / "data")


@pytest.fixture
def db(settings: Settings) -> Iterator[Database]:
    database = Database(settings.resolved_database_url)
    database.migrate()
    yield database
    database.dispose()


def one_job_campaign(db: Database, trials: int) -> int:
    """A running campaign holding one `swap_eval` job of the subset {road} (the fake runner scores 0.7)."""
    with db.session() as session:
        campaign = Campaign(kind="debug", status="running", stage=1, model_id="m", policy="p")
        session.add(campaign)
        session.flush()
        session.add(
            Job(
                campaign_id=campaign.id,
                key="k" * 64,
                kind="swap_eval",
                stage=1,
                max_attempts=3,
                config={"trials": trials, "params": {"subset": ["road"]}, "label": "road"},
            )
        )
        session.commit()
        return campaign.id


def wait_for(probe: Callable[[], T | None], timeout_s: float, what: str) -> T:
    """Poll `probe` until it returns something other than None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if (value := probe()) is not None:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


# --- runners, servers ----------------------------------------------------------------------------

TESTS_DIR = Path(__file__).resolve().parent
if str(TESTS_DIR) not in sys.path:
    sys.path.insert(0, str(TESTS_DIR))  # the runner plugin modules below are imported by name


@pytest.fixture
def fake_engine(monkeypatch: pytest.MonkeyPatch) -> None:
    """Swap evaluations run the deterministic test runner (this tests the service, not the engine)."""
    from dalab_fake_runner import fake_swap_eval

    from service.jobs.runners import RUNNERS, builtin_runners

    builtin_runners()
    monkeypatch.setitem(RUNNERS, "swap_eval", fake_swap_eval)


@dataclass
class RunningServer:
    url: str
    api_key: str
    settings: Settings
    app: Any

    def client(self, api_key: str | None = None) -> Client:
        return Client(self.url, api_key or self.api_key, timeout_s=30)


@contextlib.contextmanager
def serve(settings: Settings) -> Iterator[RunningServer]:
    """A real uvicorn server on an ephemeral loopback port, in a thread of this process."""
    app = create_app(settings)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        key = settings.resolved_key_file.read_text().strip()
        yield RunningServer(f"http://127.0.0.1:{port}", key, settings, app)
    finally:
        server.should_exit = True
        thread.join(30)


@pytest.fixture
def server(settings: Settings, fake_engine: None) -> Iterator[RunningServer]:
    with serve(settings) as running:
        yield running
