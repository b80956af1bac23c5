"""Export of one study's rows: which tables and columns leave the database, pseudonyms,
and the CSV / JSONL / Parquet encodings (docs/export.md). No web code.

Rows are read in primary key order with a server-side cursor (``yield_per``), so an
export holds one batch in memory whatever the table's size, on a read-only engine
(:func:`server.db.make_engine` ``readonly=True``): on SQLite its transaction begins
DEFERRED and reads a WAL snapshot without ever taking the write lock, so the game's
writers are never held up; on PostgreSQL the session is read-only.

Encodings, per codebook type (``server/admin/codebook.py``):

- CSV: a header row; NULL is an empty cell; times ISO 8601 in UTC; JSON columns as
  compact JSON text; booleans ``true`` / ``false``; floats as Python's shortest repr.
- JSONL: one object per row, keys in column order; times ISO 8601 strings; JSON
  columns as nested values; NULL as ``null``.
- Parquet (files only, ``server/admin/export_files.py``): int64, float64, bool, string,
  ``timestamp[us, UTC]``; JSON columns as JSON text; written in batches.

The ``step`` table leaves with derived columns after its own (server/admin/timing.py:
``typed_ahead``, ``since_shown_ms``, ``shown_ms``, ``rtt_ms``), computed by the database
in the same query, marked ``derived`` in the codebook. ``leave_out`` drops participants
(``--max-rtt-ms``) with every row of theirs.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import sqlalchemy as sa

from server.admin.codebook import build_codebook
from server.admin.pseudonym import pseudonymise
from server.admin.queries import count_rows, scoped_rows
from server.admin.timing import DERIVED_STEP_COLUMNS, Derived, derived_step_columns
from server.db import make_engine
from server.study.models.base import Base

__all__ = [
    "BATCH_ROWS",
    "CHUNK_BYTES",
    "EXPORTED_TABLES",
    "FORMATS",
    "NEVER_EXPORTED_COLUMNS",
    "NEVER_EXPORTED_TABLES",
    "PSEUDONYMISED_COLUMNS",
    "TEXT_FORMATS",
    "UnknownExport",
    "compact_json",
    "column_entries",
    "encode",
    "export_codebook",
    "export_columns",
    "iter_rows",
    "parse_export_name",
    "snapshot",
    "stream_export",
    "table_count",
]

EXPORTED_TABLES = (
    "study",
    "participant",
    "model_version",
    "episode",
    "step",
    "keydown",
    "event",
    "survey_answer",
    "trainer_run",
)
NEVER_EXPORTED_TABLES = {
    "trainer_lease": "the trainer's lock (who may fit now): process state, not data",
    "api_token": "hashes of the researchers' API credentials",
    "researcher": "the console's accounts and their password hashes",
    "admin_session": "hashes of signed-in console sessions and their CSRF tokens",
    "login_attempt": "researchers' sign-in attempts: user names and network addresses",
    "payment": "the payment ledger: accounting under raw worker ids (the console and "
    "`assistlab mturk|prolific ledger` show it)",
    "posting": "the HITs and Prolific studies posted: the platforms' own records",
}
NEVER_EXPORTED_COLUMNS = {
    "participant": {
        "token_hash": "a hash of the participant's live session token: a credential "
        "with no analytic use",
        "live_socket": "the id of the game socket open at this moment: server state with "
        "no analytic use",
        "resume_hash": "a hash of the key that lets the participant's browser join again: "
        "a credential with no analytic use",
    },
    "episode": {
        "press_base": "the keydown number handed to the page playing the episode: server "
        "state (the keydown rows hold the numbers themselves)",
        "press_page": "the random id of the page playing the episode: server state with "
        "no analytic use",
    },
}
# Ids that name the worker on the platform (MTurk, Prolific): pseudonymised by default.
PSEUDONYMISED_COLUMNS = {
    "participant": ("worker_id", "assignment_id", "hit_id", "external_session_id")
}
TEXT_FORMATS = ("csv", "jsonl")
FORMATS = (*TEXT_FORMATS, "parquet")
BATCH_ROWS = 2000  # rows fetched per round trip (yield_per) and per Parquet row group
CHUNK_BYTES = 64 * 1024  # bytes of CSV / JSONL handed out at a time


class UnknownExport(LookupError):
    """A table or format that is not exported; the message lists the valid ones."""


def _table(name: str) -> sa.Table:
    if name not in EXPORTED_TABLES:
        raise UnknownExport(
            f"no exported table {name!r}; valid: {', '.join(EXPORTED_TABLES)}"
            + (" (never exported: see docs/export.md)" if name in NEVER_EXPORTED_TABLES else "")
        )
    return Base.metadata.tables[name]


def export_columns(table: str) -> list[sa.Column[Any]]:
    """The exported columns of ``table`` that it stores, in the model's order."""
    omit = NEVER_EXPORTED_COLUMNS.get(table, {})
    return [c for c in _table(table).columns if c.name not in omit]


def _derived(table: str) -> tuple[Derived, ...]:
    """The derived columns ``table`` leaves with, after its own."""
    return DERIVED_STEP_COLUMNS if table == "step" else ()


def column_entries(table: str) -> list[dict[str, Any]]:
    """The codebook entries of every column an export of ``table`` holds, in order: the
    stored ones (``derived`` false) and then the derived ones (nullable)."""
    (entry,) = build_codebook([table], omit=NEVER_EXPORTED_COLUMNS)["tables"]
    stored = [c | {"derived": False} for c in entry["columns"]]
    derived = [
        {
            "name": d.name,
            "type": d.type,
            "nullable": True,
            "unit": d.unit,
            "meaning": d.meaning,
            "derived": True,
        }
        for d in _derived(table)
    ]
    return stored + derived


def parse_export_name(filename: str, formats: Sequence[str] = TEXT_FORMATS) -> tuple[str, str]:
    """``"step.csv"`` -> ``("step", "csv")``; UnknownExport for any other table or format."""
    table, dot, fmt = filename.rpartition(".")
    if not dot or fmt not in formats:
        raise UnknownExport(
            f"{filename!r}: name a table and a format, TABLE.FORMAT, with FORMAT one of "
            f"{', '.join(formats)}, e.g. step.{formats[0]}"
        )
    _table(table)
    return table, fmt


def export_codebook(*, pseudonymised: bool) -> dict[str, Any]:
    """The codebook of what an export holds: the exported tables and columns, each column
    marked ``pseudonymised``, and what is never exported and why."""
    book = build_codebook(EXPORTED_TABLES, omit=NEVER_EXPORTED_COLUMNS)
    for table in book["tables"]:
        hidden = PSEUDONYMISED_COLUMNS.get(table["name"], ()) if pseudonymised else ()
        table["columns"] = column_entries(table["name"])
        for column in table["columns"]:
            column["pseudonymised"] = column["name"] in hidden
    book["pseudonymised"] = pseudonymised
    book["never_exported"] = {
        "tables": dict(NEVER_EXPORTED_TABLES),
        "columns": {
            f"{table}.{column}": why
            for table, columns in NEVER_EXPORTED_COLUMNS.items()
            for column, why in columns.items()
        },
    }
    book["notes"] = [
        "Pseudonymised columns hold the first 16 hex characters of HMAC-SHA256 of the raw "
        "id under the server's secret key (docs/export.md): stable within the study, not "
        "reversible without the key."
        if pseudonymised
        else "Worker ids are raw (exported with --raw-worker-ids by a write-scope token).",
        "CSV: an empty cell is NULL where the column is nullable, else the empty string.",
        "Derived columns (`derived`: true) are not stored: the export computes them from "
        'the stored ones (docs/data.md, "What the worker saw").',
    ]
    return book


@contextmanager
def snapshot(engine: sa.Engine) -> Iterator[sa.Connection]:
    """One read-only connection whose reads all see the same committed state: SQLite's
    deferred transaction reads one WAL snapshot; PostgreSQL's is REPEATABLE READ."""
    with engine.connect() as conn:
        if conn.dialect.name == "postgresql":
            conn = conn.execution_options(isolation_level="REPEATABLE READ")
        with conn.begin():
            yield conn


def table_count(
    conn: sa.Connection, table: str, study_id: str, *, leave_out: Collection[str] = ()
) -> int:
    """Rows :func:`iter_rows` gives for ``table``."""
    return int(conn.scalar(count_rows(_table(table), study_id, leave_out)) or 0)


def iter_rows(
    conn: sa.Connection,
    table: str,
    study_id: str,
    *,
    secret_key: str | None,
    batch_rows: int = BATCH_ROWS,
    leave_out: Collection[str] = (),
) -> Iterator[tuple[Any, ...]]:
    """``table``'s rows of ``study_id`` in primary key order, as tuples in the order of
    :func:`column_entries` (the stored columns, then the derived ones), typed as the
    models hand them back (aware datetimes, parsed JSON). The ids of
    :data:`PSEUDONYMISED_COLUMNS` are pseudonymised with ``secret_key``;
    ``secret_key=None`` leaves them raw. ``leave_out``: participants whose rows stay out."""
    columns = export_columns(table)
    derived = derived_step_columns() if _derived(table) else []
    query = scoped_rows(_table(table), study_id, [*columns, *derived], leave_out)
    query = query.execution_options(yield_per=batch_rows, stream_results=True)
    names = [c.name for c in columns]
    hide = [names.index(n) for n in PSEUDONYMISED_COLUMNS.get(table, ())]
    result = conn.execute(query)
    try:
        if secret_key is None or not hide:
            for row in result:
                yield tuple(row)
            return
        for row in result:
            values = list(row)
            for i in hide:
                if values[i] is not None:
                    values[i] = pseudonymise(secret_key, study_id, values[i])
            yield tuple(values)
    finally:
        result.close()


# --- encodings ---------------------------------------------------------------------


def compact_json(value: Any) -> str:
    """JSON without spaces (how JSON columns are written as text)."""
    return json.dumps(value, ensure_ascii=False, separators=(",", ":"))


def _csv_converters(kinds: Sequence[str]) -> list[Callable[[Any], Any] | None]:
    by_kind: dict[str, Callable[[Any], Any]] = {
        "time": lambda v: v.isoformat(),
        "JSON": compact_json,
        "boolean": lambda v: "true" if v else "false",
    }
    return [by_kind.get(k) for k in kinds]


def _json_converters(kinds: Sequence[str]) -> list[Callable[[Any], Any] | None]:
    return [(lambda v: v.isoformat()) if k == "time" else None for k in kinds]


def _converted(
    rows: Iterable[tuple[Any, ...]], converters: list[Callable[[Any], Any] | None]
) -> Iterator[list[Any]]:
    active = [(i, f) for i, f in enumerate(converters) if f is not None]
    for row in rows:
        values = list(row)
        for i, f in active:
            if values[i] is not None:
                values[i] = f(values[i])
        yield values


def _csv_chunks(
    names: list[str], kinds: list[str], rows: Iterable[tuple[Any, ...]], chunk_bytes: int
) -> Iterator[bytes]:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(names)
    for values in _converted(rows, _csv_converters(kinds)):
        writer.writerow(values)
        if buffer.tell() >= chunk_bytes:
            yield buffer.getvalue().encode("utf-8")
            buffer.seek(0)
            buffer.truncate()
    yield buffer.getvalue().encode("utf-8")


def _jsonl_chunks(
    names: list[str], kinds: list[str], rows: Iterable[tuple[Any, ...]], chunk_bytes: int
) -> Iterator[bytes]:
    lines: list[str] = []
    size = 0
    for values in _converted(rows, _json_converters(kinds)):
        line = compact_json(dict(zip(names, values, strict=True))) + "\n"
        lines.append(line)
        size += len(line)
        if size >= chunk_bytes:
            yield "".join(lines).encode("utf-8")
            lines, size = [], 0
    if lines:
        yield "".join(lines).encode("utf-8")


def encode(
    fmt: str, table: str, rows: Iterable[tuple[Any, ...]], *, chunk_bytes: int = CHUNK_BYTES
) -> Iterator[bytes]:
    """``rows`` of ``table`` (from :func:`iter_rows`) as UTF-8 CSV or JSONL, in chunks of
    about ``chunk_bytes``."""
    entries = column_entries(table)
    names = [c["name"] for c in entries]
    kinds = [c["type"] for c in entries]
    if fmt == "csv":
        return _csv_chunks(names, kinds, rows, chunk_bytes)
    if fmt == "jsonl":
        return _jsonl_chunks(names, kinds, rows, chunk_bytes)
    raise UnknownExport(f"no text format {fmt!r}; valid: {', '.join(TEXT_FORMATS)}")


def stream_export(
    database_url: str, study_id: str, table: str, fmt: str, *, secret_key: str | None
) -> Iterator[bytes]:
    """One table of the study as CSV or JSONL chunks, read lazily on a read-only engine
    of its own that lives as long as the iteration (closed when it ends or is closed)."""
    _table(table)
    engine = make_engine(database_url, readonly=True, poolclass=sa.pool.NullPool)
    try:
        with snapshot(engine) as conn:
            yield from encode(fmt, table, iter_rows(conn, table, study_id, secret_key=secret_key))
    finally:
        engine.dispose()
