"""Several processes starting at once: migrations and the bootstrap key happen exactly once."""

from __future__ import annotations

import multiprocessing as mp

from alembic.script import ScriptDirectory
from sqlalchemy import func, select, text

from service.app import initialise_database
from service.db.models import ApiKey
from service.db.session import Database, alembic_config
from service.settings import Settings


def start_process(settings: Settings, barrier: object, created: object) -> None:
    db = Database(settings.resolved_database_url)
    barrier.wait()  # type: ignore[attr-defined]
    if initialise_database(settings, db) is not None:
        created.value += 1  # type: ignore[attr-defined]
    db.dispose()


def test_concurrent_starts_migrate_once(settings: Settings) -> None:
    ctx = mp.get_context("spawn")
    barrier, created = ctx.Barrier(3), ctx.Value("i", 0)
    procs = [ctx.Process(target=start_process, args=(settings, barrier, created)) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0, 0]
    assert created.value == 1  # exactly one process created (and printed) the admin key
    db = Database(settings.resolved_database_url)
    with db.read_session() as session:
        assert session.scalar(select(func.count()).select_from(ApiKey)) == 1
        version = session.scalar(text("SELECT version_num FROM alembic_version"))
    assert version == ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert initialise_database(settings, db) is None  # a later start changes nothing
    db.dispose()
