"""Engine and session handling for SQLite and PostgreSQL, and migrations that are safe to race.

SQLite: WAL journal, a busy timeout, and `BEGIN IMMEDIATE` for write sessions so two writers queue on
the lock instead of failing when a read transaction tries to upgrade. PostgreSQL: plain READ COMMITTED;
the job claim takes row locks with SKIP LOCKED.

Several processes (API, workers) may start at once; each runs `Database.migrate()` and all but the
first wait on a lock (PostgreSQL advisory lock, or a lock file beside the SQLite database), then find
the schema already at head.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from filelock import FileLock
from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import SingletonThreadPool

MIGRATIONS_DIR = Path(__file__).parent / "migrations"
# Arbitrary but fixed: every dalab process agrees on it; other applications are unlikely to use it.
_PG_STARTUP_LOCK_ID = 0x6461_6C61_62  # "dalab"
# Connections of a SQLite file database's main pool (see `_sqlite_engine`).
SQLITE_POOL_SIZE, SQLITE_MAX_OVERFLOW = 20, 20


class Database:
    """One engine per process; `session()` for writes, `read_session()` for reads."""

    def __init__(self, url: str | URL, *, echo: bool = False) -> None:
        self.url = make_url(url)
        if self.dialect not in ("sqlite", "postgresql"):
            raise ValueError(f"database_url: unsupported dialect {self.dialect!r}; use sqlite or postgresql")
        # Short reads that an async endpoint may run on the event-loop thread itself (`loop_reader`).
        self.loop_reader: Engine | None = None
        if self.dialect == "sqlite":
            self.engine = _sqlite_engine(self.url, echo=echo)
            writer = self.engine.execution_options(sqlite_immediate=True)
            if self.url.database not in (None, "", ":memory:"):
                # A WAL reader never waits for a writer, and a polled read takes a few hundred
                # microseconds: less than the thread-pool hop it replaces (that hop cost ~1 ms of
                # CPU per GET with 20 clients, `python -m bench.service`). Its own pool, one connection
                # per thread, so the loop never waits for a connection of the main pool: a thread-pool
                # request holding one may need the (then blocked) loop to give it back.
                self.loop_reader = _sqlite_engine(self.url, echo=echo, per_thread=True)
        else:
            self.engine = create_engine(
                self.url, echo=echo, pool_pre_ping=True, pool_size=10, max_overflow=20
            )
            writer = self.engine
        self._write = sessionmaker(writer, expire_on_commit=False)
        self._read = sessionmaker(self.engine, expire_on_commit=False)

    @property
    def dialect(self) -> str:
        return self.url.get_backend_name()

    def session(self) -> Session:
        return self._write()

    def read_session(self) -> Session:
        return self._read()

    @contextlib.contextmanager
    def startup_lock(self) -> Iterator[None]:
        """Exclusive across every process that shares this database, held for one-time setup."""
        if self.dialect == "postgresql":
            with self.engine.connect() as conn:
                conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": _PG_STARTUP_LOCK_ID})
                conn.commit()
                try:
                    yield
                finally:
                    conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _PG_STARTUP_LOCK_ID})
                    conn.commit()
            return
        path = self.url.database
        if not path or path == ":memory:":
            yield  # a private in-memory database has no other process to race
            return
        with FileLock(f"{path}.startup.lock", timeout=120):
            yield

    def migrate(self, then: Callable[[Session], Any] | None = None) -> None:
        """Upgrade the schema to head under the startup lock; `then(session)` runs under the same lock."""
        if self.dialect == "sqlite" and self.url.database not in (None, "", ":memory:"):
            Path(self.url.database).parent.mkdir(parents=True, exist_ok=True)
        with self.startup_lock():
            with self.engine.begin() as conn:
                config = alembic_config()
                config.attributes["connection"] = conn
                command.upgrade(config, "head")
            if then is not None:
                with self.session() as session:
                    then(session)
                    session.commit()

    def dispose(self) -> None:
        self.engine.dispose()
        if self.loop_reader is not None:
            self.loop_reader.dispose()


def alembic_config() -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    return config


def _sqlite_engine(url: URL, *, echo: bool, per_thread: bool = False) -> Engine:
    in_memory = url.database in (None, "", ":memory:")
    # A file database gets a QueuePool. Idle connections cost little (their page cache) and opening one
    # runs the PRAGMAs below, so it keeps as many as a burst of concurrent API requests uses (the
    # default keeps 5). An in-memory database has one connection per thread and takes no pool sizes;
    # so does `per_thread`, whose checkout never waits.
    if in_memory:
        pool: dict[str, Any] = {}
    elif per_thread:
        pool = {"poolclass": SingletonThreadPool}
    else:
        pool = {"pool_size": SQLITE_POOL_SIZE, "max_overflow": SQLITE_MAX_OVERFLOW}
    engine = create_engine(url, echo=echo, connect_args={"check_same_thread": False, "timeout": 30}, **pool)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        # Take transaction control from pysqlite so `_on_begin` decides DEFERRED vs IMMEDIATE.
        dbapi_conn.isolation_level = None
        cursor = dbapi_conn.cursor()
        if not in_memory:
            cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        immediate = conn.get_execution_options().get("sqlite_immediate", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine
