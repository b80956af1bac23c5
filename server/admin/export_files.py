"""A whole export written to a directory: one file per exported table, the codebook, and
``manifest.json`` (docs/export.md). No web code; ``assistlab export`` drives it.

Every table is read in one snapshot (server/admin/export.py: :func:`snapshot`), so the
files agree with each other (no step whose episode is missing) while the game goes on
writing. ``manifest.json`` is written last: a directory without it is an incomplete
export.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from server import __version__
from server.admin.codebook import codebook_markdown
from server.admin.export import (
    BATCH_ROWS,
    EXPORTED_TABLES,
    FORMATS,
    column_entries,
    compact_json,
    export_codebook,
    iter_rows,
    snapshot,
    table_count,
)
from server.admin.export import encode as encode_rows
from server.admin.timing import far_participants, participant_timing
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.version import git_commit

__all__ = ["MANIFEST", "code_version", "file_digest", "write_export", "write_parquet"]

MANIFEST = "manifest.json"
Progress = Callable[[int, int, str], None]


def code_version() -> dict[str, str | None]:
    """``{"version": server.__version__, "git_commit": HEAD or None}`` for the manifest."""
    return {"version": __version__, "git_commit": git_commit()}


def file_digest(path: Path) -> tuple[str, int]:
    """SHA-256 hex and size in bytes of the file at ``path``, read in blocks."""
    digest = hashlib.sha256()
    size = 0
    with path.open("rb") as fh:
        while block := fh.read(1 << 20):
            digest.update(block)
            size += len(block)
    return digest.hexdigest(), size


def _arrow_type(kind: str) -> Any:
    import pyarrow as pa

    return {
        "text": pa.string(),
        "integer": pa.int64(),
        "float": pa.float64(),
        "boolean": pa.bool_(),
        "time": pa.timestamp("us", tz="UTC"),
        "JSON": pa.string(),
    }[kind]


def write_parquet(
    path: Path, table: str, rows: Iterable[tuple[Any, ...]], *, batch_rows: int = BATCH_ROWS
) -> int:
    """Write ``rows`` of ``table`` as a Parquet file, one row group per ``batch_rows``
    rows; returns the number of rows. Each field carries its codebook unit and meaning
    as metadata. Needs pyarrow (``pip install 'assistlab[parquet]'``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns = column_entries(table)
    schema = pa.schema(
        [
            pa.field(
                c["name"],
                _arrow_type(c["type"]),
                nullable=c["nullable"],
                metadata={"type": c["type"], "unit": c["unit"] or "", "meaning": c["meaning"]},
            )
            for c in columns
        ]
    )
    json_at = [i for i, c in enumerate(columns) if c["type"] == "JSON"]
    n = 0
    with pq.ParquetWriter(str(path), schema) as writer:
        batch: list[tuple[Any, ...]] = []

        def flush() -> None:
            cols = [list(col) for col in zip(*batch, strict=True)] or [[] for _ in columns]
            for i in json_at:
                cols[i] = [None if v is None else compact_json(v) for v in cols[i]]
            arrays = [pa.array(col, type=f.type) for col, f in zip(cols, schema, strict=True)]
            writer.write_batch(pa.RecordBatch.from_arrays(arrays, schema=schema))

        for row in rows:
            batch.append(row)
            if len(batch) >= batch_rows:
                flush()
                n += len(batch)
                batch = []
        if batch or n == 0:
            flush()
            n += len(batch)
    return n


class _Ticker:
    """Counts rows as they pass and calls ``progress(done, total, label)`` about every 2%
    of them and at each table's end, so a log gets tens of lines, not one per row."""

    def __init__(self, progress: Progress | None, total: int) -> None:
        self.progress = progress
        self.total = total
        self.done = 0
        self.step = max(total // 50, 1)
        self.next = self.step

    def over(self, rows: Iterable[tuple[Any, ...]], label: str) -> Iterator[tuple[Any, ...]]:
        for row in rows:
            self.done += 1
            if self.done >= self.next:
                self.next = self.done + self.step
                if self.progress is not None and self.done < self.total:
                    self.progress(self.done, self.total, label)
            yield row

    def table_done(self, label: str) -> None:
        if self.progress is not None:
            self.progress(self.done, self.total, label)


def write_export(
    engine: sa.Engine,
    out: Path,
    study: StudyConfig,
    *,
    fmt: str,
    secret_key: str | None,
    progress: Progress | None = None,
    max_rtt_ms: float | None = None,
) -> dict[str, Any]:
    """Write every exported table of ``study`` to ``out`` (an existing directory) as
    ``TABLE.FMT``, then ``codebook.json``, ``codebook.md`` and ``manifest.json``; returns
    the manifest. ``secret_key`` pseudonymises the worker ids (None: raw ids).
    ``max_rtt_ms``: leave out the participants whose median round trip is above it, with
    all their rows (the manifest's ``left_out`` says how many and why)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    files: list[dict[str, Any]] = []
    with snapshot(engine) as conn:
        far: set[str] = set()
        left_out = None
        if max_rtt_ms is not None:
            far, left_out = far_participants(participant_timing(conn, study.id), max_rtt_ms)
        counts = {t: table_count(conn, t, study.id, leave_out=far) for t in EXPORTED_TABLES}
        ticker = _Ticker(progress, sum(counts.values()))
        for table in EXPORTED_TABLES:
            path = out / f"{table}.{fmt}"
            before = ticker.done
            rows = ticker.over(
                iter_rows(conn, table, study.id, secret_key=secret_key, leave_out=far), table
            )
            if fmt == "parquet":
                write_parquet(path, table, rows)
            else:
                with path.open("wb") as fh:
                    for chunk in encode_rows(fmt, table, rows):
                        fh.write(chunk)
            digest, size = file_digest(path)
            files.append(
                {
                    "file": path.name,
                    "table": table,
                    "rows": ticker.done - before,
                    "bytes": size,
                    "sha256": digest,
                }
            )
            ticker.table_done(table)
    book = export_codebook(pseudonymised=secret_key is not None)
    (out / "codebook.json").write_text(json.dumps(book, indent=2) + "\n", encoding="utf-8")
    (out / "codebook.md").write_text(
        codebook_markdown(book, title=f"Codebook of the export of study {study.id}"),
        encoding="utf-8",
    )
    for name in ("codebook.json", "codebook.md"):
        digest, size = file_digest(out / name)
        files.append({"file": name, "table": None, "rows": None, "bytes": size, "sha256": digest})
    manifest = {
        "study": study.id,
        "exported_at": utcnow().isoformat(),
        "format": fmt,
        "pseudonymised": secret_key is not None,
        "code_version": code_version(),
        "database": engine.dialect.name,
        "left_out": left_out,
        "files": files,
        "study_file": study.to_toml(),
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return manifest
