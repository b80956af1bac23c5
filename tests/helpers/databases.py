"""Databases for tests: one PostgreSQL server database per xdist worker, and migrated
databases copied from a template that is migrated once per test process.

Running ``migrations/`` takes 0.3 s on SQLite and over 1 s on PostgreSQL (more on a
loaded machine), and most tests start from a database at head. :func:`migrate` brings an
*empty* database to head by copying a template that :func:`server.db.upgrade` migrated
once in this process: a file copy on SQLite, ``CREATE DATABASE ... TEMPLATE`` on
PostgreSQL. The copy is the database the migrations make, byte for byte on SQLite; a
database that is not empty is migrated by :func:`server.db.upgrade` itself, so
``migrate`` can stand wherever ``upgrade(url)`` stood on a fresh database.
``tests/study/test_migrations.py`` still runs every migration (up and down) on both
backends.
"""

from __future__ import annotations

import os
import secrets
import shutil
import sqlite3
import tempfile
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import URL

from server.db import make_engine, normalize_url, upgrade

__all__ = ["drop_templates", "migrate", "worker_database_url"]

_sqlite_template: Path | None = None
_postgres_templates: dict[str, str] = {}  # server URL -> template database name


def worker_database_url(server_url: str, worker: str) -> str:
    """``server_url`` with its database renamed for xdist worker ``worker``
    (``.../test`` -> ``.../test_gw0``), created through the ``postgres`` maintenance
    database if it does not exist yet. Two workers then never share a database."""
    url = normalize_url(server_url)
    name = f"{url.database}_{worker}"
    admin = _admin(url.set(database="postgres"))
    try:
        with admin.connect() as conn:
            exists = conn.execute(
                sa.text("SELECT 1 FROM pg_database WHERE datname = :name"), {"name": name}
            ).first()
            if exists is None:
                conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
    finally:
        admin.dispose()
    return make_url_string(url.set(database=name))


def make_url_string(url: URL) -> str:
    return url.render_as_string(hide_password=False)


def migrate(url: str) -> None:
    """Bring the database at ``url`` to the migrations' head: a copy of this process's
    migrated template if the database is empty, :func:`server.db.upgrade` otherwise."""
    parsed = normalize_url(url)
    if parsed.get_backend_name() == "sqlite":
        _migrate_sqlite(parsed)
    elif parsed.get_backend_name() == "postgresql":
        _migrate_postgres(parsed)
    else:
        upgrade(url)


def _migrate_sqlite(url: URL) -> None:
    global _sqlite_template
    path = Path(url.database or "")
    if not url.database or url.database == ":memory:" or _sqlite_has_data(path):
        upgrade(url)
        return
    if _sqlite_template is None:
        template = Path(tempfile.mkdtemp(prefix="assistlab-template-")) / "template.db"
        upgrade(f"sqlite:///{template}")
        # every page in the main file: no -wal file is copied with it
        with sqlite3.connect(template) as conn:
            conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        conn.close()
        _sqlite_template = template
    shutil.copyfile(_sqlite_template, path)


def _sqlite_has_data(path: Path) -> bool:
    return path.exists() and path.stat().st_size > 0


def _migrate_postgres(url: URL) -> None:
    name = url.database
    assert name, url
    if _postgres_tables(url) > 0:
        upgrade(url)
        return
    maintenance = url.set(database="postgres")
    server = make_url_string(maintenance)
    template = _postgres_templates.get(server)
    admin = _admin(maintenance)
    try:
        with admin.connect() as conn:
            if template is None:
                template = f"assistlab_template_{os.getpid()}_{secrets.token_hex(4)}"
                conn.exec_driver_sql(f'CREATE DATABASE "{template}"')
                upgrade(url.set(database=template))
                # a template takes no connections of its own while it is copied
                conn.exec_driver_sql(f'ALTER DATABASE "{template}" WITH ALLOW_CONNECTIONS false')
                _postgres_templates[server] = template
            conn.exec_driver_sql(f'DROP DATABASE "{name}" WITH (FORCE)')
            conn.exec_driver_sql(f'CREATE DATABASE "{name}" TEMPLATE "{template}"')
    finally:
        admin.dispose()


def _postgres_tables(url: URL) -> int:
    engine = make_engine(url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            return int(
                conn.execute(
                    sa.text("SELECT count(*) FROM pg_tables WHERE schemaname = 'public'")
                ).scalar_one()
            )
    finally:
        engine.dispose()


def drop_templates() -> None:
    """Remove the templates this process made (called once, at the session's end)."""
    global _sqlite_template
    if _sqlite_template is not None:
        shutil.rmtree(_sqlite_template.parent, ignore_errors=True)
        _sqlite_template = None
    for server, template in _postgres_templates.items():
        admin = _admin(normalize_url(server))
        try:
            with admin.connect() as conn:
                conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{template}" WITH (FORCE)')
        finally:
            admin.dispose()
    _postgres_templates.clear()


def _admin(url: URL) -> sa.Engine:
    return make_engine(url, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
