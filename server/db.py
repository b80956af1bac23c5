"""Engines, sessions, migrations and notifications for SQLite and PostgreSQL.

``make_engine`` is the only place an engine is built, so every connection (app,
migrations, tests) gets the same SQLite pragmas. ``upgrade`` runs the Alembic
migrations in ``migrations/`` programmatically; the URL travels to ``env.py`` in
``Config.attributes["url"]``.

:class:`Database` is one process's database: a write engine and a read engine, and on
SQLite the process's :class:`WriteLock`. Every writer of an app process (request
handlers, the game, the keypress writer, the trainer, the health check) writes through
:meth:`Database.write` or waits its :meth:`Database.write_turn`, so none of them sleeps
in SQLite's busy handler behind another. :func:`listen` is the one PostgreSQL LISTEN
loop (the claim watch and the model watcher use it).
"""

from __future__ import annotations

import logging
import secrets
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import psycopg
import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from psycopg import sql as psql
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import ConnectionPoolEntry

logger = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"

# Milliseconds a SQLite connection waits for another writer's lock before failing.
SQLITE_BUSY_TIMEOUT_MS = 30000


def normalize_url(url: str | URL) -> URL:
    """Parse ``url``; ``postgres://`` and ``postgresql://`` mean psycopg 3."""
    parsed = make_url(url)
    if parsed.drivername in ("postgres", "postgresql"):
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed


def _sqlite_pragmas(synchronous: str) -> Any:
    def set_pragmas(dbapi_connection: Any, _record: Any) -> None:
        # Transactions are begun explicitly (_sqlite_begin), not by the driver.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            # WAL: readers never block the writer. synchronous NORMAL is durable across
            # crashes of the process (a power cut may lose the last commits, never
            # corrupt); FULL syncs every commit, so a power cut loses nothing acknowledged.
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute(f"PRAGMA synchronous={synchronous.upper()}")
            cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        finally:
            cursor.close()

    return set_pragmas


def _sqlite_begin(conn: sa.Connection) -> None:
    # Take the write lock when the transaction starts. pysqlite's own deferred BEGIN
    # comes late (a SAVEPOINT released before it commits for real), and a read that is
    # later upgraded to a write fails with "database is locked" instead of waiting.
    conn.exec_driver_sql("BEGIN IMMEDIATE")


def _sqlite_begin_read(conn: sa.Connection) -> None:
    # A reader's transaction: in WAL mode it reads one snapshot and never blocks (or
    # waits for) the writers. Only for engines that never write (make_engine(readonly)).
    conn.exec_driver_sql("BEGIN DEFERRED")


def make_engine(
    url: str | URL, *, readonly: bool = False, synchronous: str = "normal", **kwargs: Any
) -> sa.Engine:
    """An engine for ``url``; extra keyword arguments go to :func:`sqlalchemy.create_engine`.

    ``readonly``: for long reads that must not hold up writers (the trainer's data, an
    export). On SQLite its transactions begin DEFERRED, so they read a WAL snapshot
    without taking the write lock; on PostgreSQL its sessions are read-only (a write
    fails). ``synchronous``: SQLite's pragma, ``normal`` or ``full`` (the setting
    ``sqlite_synchronous``).
    """
    if synchronous not in ("normal", "full"):
        raise ValueError(f"synchronous must be 'normal' or 'full', got {synchronous!r}")
    parsed = normalize_url(url)
    if "pool_size" not in kwargs and "poolclass" not in kwargs:
        # websocket handlers and requests run in a thread pool of 40: let them all hold
        # a connection for their short transactions instead of queueing for 5.
        kwargs.update(pool_size=10, max_overflow=30)
    if parsed.get_backend_name() == "sqlite":
        connect_args = {"check_same_thread": False, **kwargs.pop("connect_args", {})}
        engine = sa.create_engine(parsed, connect_args=connect_args, **kwargs)
        sa.event.listen(engine, "connect", _sqlite_pragmas(synchronous))
        sa.event.listen(engine, "begin", _sqlite_begin_read if readonly else _sqlite_begin)
        return engine
    kwargs.setdefault("pool_pre_ping", True)
    if readonly:
        kwargs.setdefault("execution_options", {"postgresql_readonly": True})
    return sa.create_engine(parsed, **kwargs)


@contextmanager
def readonly_session(url: str | URL) -> Iterator[Session]:
    """A session on a read-only engine of its own (one connection, no pool), disposed
    when the block ends: for a read that must not take SQLite's write lock (the app's
    own engine begins every transaction IMMEDIATE)."""
    engine = make_engine(url, readonly=True, poolclass=sa.pool.NullPool)
    try:
        with session_factory(engine)() as session:
            yield session
    finally:
        engine.dispose()


def session_factory(engine: sa.Engine) -> sessionmaker[Session]:
    """Sessions bound to ``engine``; objects stay readable after commit (serialise them)."""
    return sessionmaker(engine, expire_on_commit=False)


def alembic_config(url: str | URL) -> Config:
    """An Alembic config for ``migrations/`` that ``env.py`` reads ``url`` from."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.attributes["url"] = normalize_url(url).render_as_string(hide_password=False)
    return config


def upgrade(url: str | URL, revision: str = "head") -> None:
    """Migrate the database at ``url`` up to ``revision``; a no-op when already there."""
    command.upgrade(alembic_config(url), revision)


def downgrade(url: str | URL, revision: str) -> None:
    """Migrate the database at ``url`` down to ``revision`` (``"base"``: drop every table)."""
    command.downgrade(alembic_config(url), revision)


def head_revision() -> str | None:
    """The newest revision in ``migrations/`` (what ``upgrade`` goes to)."""
    return ScriptDirectory(str(MIGRATIONS_DIR)).get_current_head()


def current_revision(url: str | URL) -> str | None:
    """The revision the database at ``url`` is at; None before the first migration."""
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()


def ping(engine: sa.Engine | None) -> tuple[bool, str]:
    """``(True, "ok")`` if the database answers ``SELECT 1``, else ``(False, why)``."""
    if engine is None:
        return False, "not connected"
    try:
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
    except sa.exc.SQLAlchemyError as exc:
        return False, f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
    return True, "ok"


def current_revision_of(engine: sa.Engine) -> str | None:
    """The migration revision of the database behind ``engine`` (None: not migrated)."""
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


@contextmanager
def fresh_postgres_database(server_url: str, prefix: str = "assistlab_t") -> Iterator[str]:
    """A new, empty database on the PostgreSQL server at ``server_url`` (its user needs
    CREATEDB); yields its URL and drops it afterwards, open connections included."""
    name = f"{prefix}_{secrets.token_hex(6)}"
    admin = make_engine(server_url, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
    with admin.connect() as conn:
        conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
    try:
        yield normalize_url(server_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.dispose()


# --- one database of a process: its write lock and two engines -------------------------


class WriteLock:
    """SQLite's one writer at a time, within the process, with the keypress writer first.

    A plain lock is not fair: under a burst of joins (each a unit of work of a few
    milliseconds, forty request threads queued) the keypress writer, which stores every
    socket's keys at once, waited up to a second for each batch while one request after
    another took the lock. Here an ``urgent`` holder (the writer) waits at most for the
    unit of work holding the lock. Units of work are not starved either: after an urgent
    holder, a waiting unit goes before the next urgent one, so under load they take
    turns (a batch, a unit, a batch...). Waiters are woken one at a time (no thundering
    herd of request threads on each release).
    """

    def __init__(self) -> None:
        self._mutex = threading.Lock()
        self._urgent_turn = threading.Condition(self._mutex)
        self._turn = threading.Condition(self._mutex)
        self._held = False
        self._urgent = 0  # urgent holders waiting
        self._waiting = 0  # other holders waiting
        self._their_turn = False  # an urgent holder just left: a waiting unit goes next

    @contextmanager
    def hold(self, *, urgent: bool = False) -> Iterator[None]:
        with self._mutex:
            if urgent:
                self._urgent += 1
                try:
                    while self._held or self._their_turn:
                        self._urgent_turn.wait()
                finally:
                    self._urgent -= 1
            else:
                self._waiting += 1
                try:
                    while self._held or (self._urgent and not self._their_turn):
                        self._turn.wait()
                finally:
                    self._waiting -= 1
                self._their_turn = False
            self._held = True
        try:
            yield
        finally:
            with self._mutex:
                self._held = False
                self._their_turn = urgent and self._waiting > 0
                if self._urgent and not self._their_turn:
                    self._urgent_turn.notify()
                else:
                    self._turn.notify()


class Database:
    """A database's two engines: one for units of work that write (on SQLite their
    transactions begin IMMEDIATE: writers queue for the lock instead of failing), one for
    reads (DEFERRED on SQLite: a WAL snapshot that never waits for a writer; read-only
    sessions on PostgreSQL)."""

    def __init__(self, url: str, *, synchronous: str = "normal") -> None:
        self.url = url
        self.engine: sa.Engine = make_engine(url, synchronous=synchronous)
        self.read_engine: sa.Engine = make_engine(url, readonly=True)
        self.sessions: sessionmaker[Session] = session_factory(self.engine)
        self.read_sessions: sessionmaker[Session] = session_factory(self.read_engine)
        # SQLite has one writer at a time, and a connection waiting for its lock sleeps
        # in SQLite's busy handler (up to 100 ms a try), so under load a unit of work
        # could lose to the keypress writer for seconds. Writers of this process queue
        # here instead and get the lock as soon as it is free.
        self._write_lock = WriteLock() if self.is_sqlite else None
        # Set by dispose(): from then on a connection is closed as it is given back.
        self._disposed = False
        for engine in (self.engine, self.read_engine):
            # on the engine: the listener moves to the pool each dispose() recreates
            sa.event.listen(engine, "checkin", self._close_once_disposed)

    @property
    def disposed(self) -> bool:
        """:meth:`dispose` was called: every connection is closed as it is given back."""
        return self._disposed

    @property
    def is_sqlite(self) -> bool:
        return self.engine.dialect.name == "sqlite"

    @contextmanager
    def write(self, *, urgent: bool = False) -> Iterator[Session]:
        """One unit of work: committed when the block ends, rolled back if it raises.
        ``urgent`` (the keypress writer's batches): first in the queue for SQLite's lock."""
        with self.write_turn(urgent=urgent), self.sessions.begin() as session:
            yield session

    @contextmanager
    def write_turn(self, *, urgent: bool = False) -> Iterator[None]:
        """The process's turn to write (SQLite; nothing to wait for on PostgreSQL), for
        a writer with a connection of its own (the keypress writer)."""
        if self._write_lock is None:
            yield
            return
        with self._write_lock.hold(urgent=urgent):
            yield

    @contextmanager
    def read(self) -> Iterator[Session]:
        """A read-only session; whatever it did is rolled back when the block ends."""
        with self.read_sessions() as session:
            yield session

    def dispose(self) -> None:
        """Close the pools' connections, and from now on every connection as it is given
        back: one checked out at this moment (a unit of work still running, the thread of
        a background job that outlived its join) or taken afterwards (the pools
        ``Engine.dispose`` recreates: a read of what the app stored, after it stopped).

        ``Engine.dispose`` alone closes only the connections in its pool: the others went
        back to the old pool, or stayed in the new one, open until the garbage collector
        found it (psycopg's "Connection ... was deleted while still open" ResourceWarning,
        in whichever later test that happened to be)."""
        self._disposed = True
        self.engine.dispose()
        self.read_engine.dispose()

    def _close_once_disposed(self, _dbapi_connection: object, entry: ConnectionPoolEntry) -> None:
        if self._disposed:
            entry.close()  # the entry stays in its pool, without a connection


# --- PostgreSQL notifications ---------------------------------------------------------


def listen(
    url: str | URL,
    channel: str,
    on_payload: Callable[[str], None],
    stop: threading.Event,
    *,
    what: str,
    timeout: float = 1.0,
    retry_seconds: float = 2.0,
) -> None:
    """LISTEN on ``channel`` of the PostgreSQL database at ``url`` and call
    ``on_payload`` with each notification's payload, until ``stop`` is set (checked at
    least every ``timeout`` seconds). A dropped connection is logged (``what`` names the
    listener) and opened again after ``retry_seconds``: every listener here only wakes a
    poll that runs anyway, so a lost notification costs latency, never correctness.

    Runs in the caller's thread (the claim watch and the model watcher each start one).
    A connection of its own, in autocommit: a LISTEN inside a pooled transaction would
    hear nothing until that transaction ended."""
    dsn = normalize_url(url).set(drivername="postgresql").render_as_string(hide_password=False)
    while not stop.is_set():
        try:
            with psycopg.connect(dsn, autocommit=True) as conn:
                conn.execute(psql.SQL("LISTEN {}").format(psql.Identifier(channel)))
                while not stop.is_set():
                    for note in conn.notifies(timeout=timeout):
                        on_payload(note.payload)
        except Exception:  # the connection dropped: the poll still runs; retry
            logger.warning("%s lost its connection; retrying", what, exc_info=True)
            stop.wait(retry_seconds)
