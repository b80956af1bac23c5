"""Engines, sessions and migrations for SQLite and PostgreSQL.

``make_engine`` is the only place an engine is built, so every connection (app,
migrations, tests) gets the same SQLite pragmas. ``upgrade`` runs the Alembic
migrations in ``migrations/`` programmatically; the URL travels to ``env.py`` in
``Config.attributes["url"]``.
"""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker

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
