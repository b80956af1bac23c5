"""The codebook: every table and column of the study database, with its type, unit and
meaning, built from the models' own metadata (``server/study/models/``).

A column's meaning is its ``doc`` and its unit ``info["unit"]`` (times are UTC). The
export writes the codebook beside the data (``codebook.json``, ``codebook.md``) and
``docs/data.md``'s column tables are generated from it: ``python -m
server.admin.codebook docs/data.md`` rewrites them, and a test fails when they differ.

Shapes::

    {"tables": [{"name", "meaning", "primary_key": [column, ...],
                 "columns": [{"name", "type", "nullable", "unit", "meaning"}, ...]}]}

``type`` is one of :data:`TYPES`; ``unit`` is None where a column has none.
"""

from __future__ import annotations

import inspect
import json
import re
import sys
from collections.abc import Collection, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from server.study.models.base import Base, UTCDateTime

__all__ = [
    "TYPES",
    "build_codebook",
    "codebook_markdown",
    "column_table_markdown",
    "column_type",
    "render_docs",
]

TYPES = ("text", "integer", "float", "boolean", "time", "JSON")
# A generated region of a Markdown file: the column table of one table.
_REGION = re.compile(
    r"(<!-- codebook: (?P<table>\w+) -->\n)(?P<body>.*?)(<!-- /codebook -->)", re.DOTALL
)


def column_type(column: sa.Column[Any]) -> str:
    """The column's type as the codebook names it (one of :data:`TYPES`)."""
    kind = column.type
    if isinstance(kind, UTCDateTime | sa.DateTime):
        return "time"
    if isinstance(kind, sa.JSON):
        return "JSON"
    if isinstance(kind, sa.Boolean):
        return "boolean"
    if isinstance(kind, sa.Integer):  # BigInteger too
        return "integer"
    if isinstance(kind, sa.Float):
        return "float"
    if isinstance(kind, sa.String):  # Text too
        return "text"
    raise TypeError(f"{column.table}.{column.name}: no codebook type for {kind!r}")


def _column_entry(column: sa.Column[Any]) -> dict[str, Any]:
    kind = column_type(column)
    if not column.doc:
        raise ValueError(f"{column.table}.{column.name} has no doc= (its meaning)")
    return {
        "name": column.name,
        "type": kind,
        "nullable": bool(column.nullable),
        "unit": column.info.get("unit") or ("UTC" if kind == "time" else None),
        "meaning": column.doc,
    }


def _table_meanings() -> dict[str, str]:
    """Each table's mapped class's docstring, first paragraph, on one line."""
    out: dict[str, str] = {}
    for mapper in Base.registry.mappers:
        doc = inspect.cleandoc(mapper.class_.__doc__ or "")
        first = doc.split("\n\n", 1)[0]
        name = getattr(mapper.local_table, "name", "")
        out[name] = " ".join(first.split()).replace("``", "`")
    return out


def build_codebook(
    tables: Iterable[str] | None = None, *, omit: Mapping[str, Collection[str]] | None = None
) -> dict[str, Any]:
    """The codebook of ``tables`` (default: every table, in the models' order), leaving
    out the columns ``omit[table]`` names."""
    metadata = Base.metadata
    names = list(metadata.tables) if tables is None else list(tables)
    omit = omit or {}
    meanings = _table_meanings()
    out = []
    for name in names:
        table = metadata.tables[name]
        out.append(
            {
                "name": name,
                "meaning": meanings.get(name, ""),
                "primary_key": [c.name for c in table.primary_key.columns],
                "columns": [
                    _column_entry(c) for c in table.columns if c.name not in omit.get(name, ())
                ],
            }
        )
    return {"tables": out}


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def column_table_markdown(table: Mapping[str, Any]) -> str:
    """One table's columns as a Markdown table: column, type (", NULL" when nullable),
    unit, meaning."""
    lines = ["| column | type | unit | meaning |", "|---|---|---|---|"]
    for c in table["columns"]:
        kind = c["type"] + (", NULL" if c["nullable"] else "")
        lines.append(
            f"| `{c['name']}` | {kind} | {_cell(c['unit'] or '')} | {_cell(c['meaning'])} |"
        )
    return "\n".join(lines) + "\n"


def codebook_markdown(codebook: Mapping[str, Any], *, title: str = "Codebook") -> str:
    """The whole codebook as Markdown: a section per table with its column table."""
    parts = [f"# {title}\n"]
    for note in codebook.get("notes", ()):
        parts.append(f"{note}\n")
    for table in codebook["tables"]:
        key = ", ".join(f"`{c}`" for c in table["primary_key"])
        parts.append(f"## `{table['name']}`\n\n{table['meaning']} Key: {key}.\n")
        parts.append(column_table_markdown(table))
    return "\n".join(parts)


def render_docs(text: str, codebook: Mapping[str, Any] | None = None) -> str:
    """``text`` with every ``<!-- codebook: TABLE -->`` ... ``<!-- /codebook -->`` region
    replaced by that table's column table (the rest is kept as written)."""
    tables = {t["name"]: t for t in (codebook or build_codebook())["tables"]}

    def replace(match: re.Match[str]) -> str:
        name = match["table"]
        if name not in tables:
            raise KeyError(f"a codebook region names table {name!r}, which does not exist")
        return match.group(1) + column_table_markdown(tables[name]) + match.group(4)

    return _REGION.sub(replace, text)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m server.admin.codebook [FILE.md ...]``: rewrite the codebook regions of
    each file; with no file, print the codebook as JSON."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args:
        sys.stdout.write(json.dumps(build_codebook(), indent=2) + "\n")
        return 0
    for arg in args:
        path = Path(arg)
        text = path.read_text(encoding="utf-8")
        new = render_docs(text)
        if new != text:
            path.write_text(new, encoding="utf-8")
            sys.stdout.write(f"rewrote {path}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
