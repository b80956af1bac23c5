"""``assistlab db``: migrations (Alembic), and backup and restore of an SQLite database
file with SQLite's online backup API (docs/operations.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from server.commands.options import (
    Parser,
    database_url_option,
    migrate,
    missing_sqlite_file,
    settings_from,
)

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "db",
        help="database migrations; backup and restore of an SQLite database",
        description="Apply or inspect the database migrations (Alembic), or back up and "
        "restore an SQLite database file (PostgreSQL: pg_dump and pg_restore, "
        "docs/operations.md).",
    )
    p.add_argument(
        "action",
        choices=("upgrade", "current", "backup", "restore"),
        help="upgrade: apply every migration; current: print the revision; backup PATH: "
        "copy the SQLite database to PATH (safe while the server runs); restore PATH: "
        "replace the SQLite database with the backup at PATH (stop the server first)",
    )
    p.add_argument(
        "path", nargs="?", type=Path, metavar="PATH", help="backup and restore: the file"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="backup: replace an existing PATH; restore: replace a database that has tables",
    )
    database_url_option(p)
    return p


def run(args: argparse.Namespace, parser: Parser) -> int:
    from server.db import current_revision

    settings = settings_from(args, parser, database_url=args.database_url)
    if args.action in ("backup", "restore"):
        if args.path is None:
            parser.error(f"db {args.action} needs a PATH: assistlab db {args.action} PATH")
        return _db_copy(args.action, settings.database_url, args.path, args.overwrite, parser)
    if args.path is not None:
        parser.error(f"db {args.action} takes no PATH (only backup and restore do)")
    if args.action == "upgrade":
        migrate(settings.database_url, parser)
    elif missing_sqlite_file(settings.database_url):
        # `current` must not create the file by opening it: no file, no tables
        sys.stdout.write("(empty)\n")
        return 0
    sys.stdout.write(f"{current_revision(settings.database_url) or '(empty)'}\n")
    return 0


def _sqlite_path(url: str, action: str, parser: Parser) -> Path:
    """The file of an SQLite ``url``; exit 2 with one line for any other database."""
    from server.db import normalize_url

    parsed = normalize_url(url)
    if parsed.get_backend_name() != "sqlite" or parsed.database in (None, "", ":memory:"):
        parser.error(
            f"db {action} copies SQLite database files; for {parsed.get_backend_name()} use "
            "pg_dump --format=custom and pg_restore (docs/operations.md)"
        )
    return Path(str(parsed.database))


def _sqlite_check(conn: Any, what: str, parser: Parser) -> str:
    """The Alembic revision of the SQLite database ``conn``; exit 2 unless it is an
    intact assistlab database."""
    import sqlite3

    try:
        problems = [row[0] for row in conn.execute("PRAGMA integrity_check")]
        revision = conn.execute("SELECT version_num FROM alembic_version").fetchone()
    except sqlite3.DatabaseError as exc:
        parser.error(f"{what} is not an assistlab SQLite database: {exc}")
    if problems != ["ok"]:
        parser.error(f"{what} fails SQLite's integrity check: {problems[0]}")
    if revision is None:
        parser.error(f"{what} has no migration revision: not an assistlab database")
    return str(revision[0])


def _db_copy(action: str, url: str, path: Path, overwrite: bool, parser: Parser) -> int:
    """``db backup`` and ``db restore`` of an SQLite file, with SQLite's online backup
    API: the copy is one consistent snapshot, taken under a read transaction, so a
    backup is safe while the server writes (WAL mode lets it go on writing)."""
    import sqlite3

    database = _sqlite_path(url, action, parser)
    if action == "backup":
        source, target = database, path
        if not source.is_file():
            parser.error(f"no database file {str(source)!r}: check --database-url")
        if target.exists() and not overwrite:
            parser.error(f"{target} exists: choose a new PATH or pass --overwrite")
    else:
        source, target = path, database
        if not source.is_file():
            parser.error(f"no backup file {str(source)!r}")
    # read the source without creating or changing it; write a temporary file beside the
    # target and rename it, so that a failed copy never leaves half a database
    src = sqlite3.connect(f"{source.resolve().as_uri()}?mode=ro", uri=True)
    try:
        revision = _sqlite_check(src, str(source), parser)
        if action == "restore" and target.is_file() and not overwrite:
            old = sqlite3.connect(f"{target.resolve().as_uri()}?mode=ro", uri=True)
            try:
                tables = old.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table'")
                has_tables = bool(tables.fetchone()[0])
            finally:
                old.close()
            if has_tables:
                parser.error(
                    f"{target} has tables: stop the server, then pass --overwrite to "
                    "replace them with the backup"
                )
        if action == "backup":
            partial = target.with_name(f".{target.name}.partial")
            partial.unlink(missing_ok=True)
            dst = sqlite3.connect(partial)
            try:
                src.backup(dst)
                dst.execute("PRAGMA journal_mode=DELETE")  # one self-contained file
                _sqlite_check(dst, str(partial), parser)
            finally:
                dst.close()
            partial.replace(target)
        else:
            # into the live file through SQLite itself (its WAL and locks included),
            # not by replacing the file under connections that may still hold it
            dst = sqlite3.connect(target, timeout=30)
            try:
                src.backup(dst)
                dst.execute("PRAGMA journal_mode=WAL")
                _sqlite_check(dst, str(target), parser)
            finally:
                dst.close()
    finally:
        src.close()
    verb = "backed up" if action == "backup" else "restored"
    sys.stdout.write(
        f"{verb} {source} to {target} ({target.stat().st_size} bytes, revision {revision})\n"
    )
    return 0
