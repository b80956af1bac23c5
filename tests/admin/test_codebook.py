"""The codebook is built from the models' own column metadata, and docs/data.md's column
tables are exactly the codebook's."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from server.admin.codebook import (
    TYPES,
    build_codebook,
    codebook_markdown,
    column_type,
    main,
    render_docs,
)
from server.study.models.base import Base

DATA_MD = Path(__file__).resolve().parents[2] / "docs" / "data.md"


def _columns(codebook: dict) -> dict[str, dict[str, dict]]:
    return {t["name"]: {c["name"]: c for c in t["columns"]} for t in codebook["tables"]}


def test_every_column_of_every_table_has_a_type_and_a_meaning() -> None:
    book = _columns(build_codebook())
    assert list(book) == list(Base.metadata.tables)
    for table in Base.metadata.tables.values():
        assert list(book[table.name]) == [c.name for c in table.columns]
        for column in table.columns:
            entry = book[table.name][column.name]
            assert entry["type"] in TYPES
            assert entry["meaning"] == column.doc
            assert len(entry["meaning"]) > 3
            assert entry["nullable"] is bool(column.nullable)


@pytest.mark.parametrize(
    ("table", "column", "kind", "nullable", "unit"),
    [
        ("step", "id", "integer", False, None),  # BigInteger with an SQLite variant
        ("step", "belief", "JSON", False, "probability"),
        ("step", "q_keep", "float", True, "cost units"),
        ("step", "decision_us", "float", False, "microseconds"),
        ("step", "received_at", "time", False, "UTC"),
        ("episode", "practice", "boolean", False, None),
        ("episode", "total_time", "float", False, "time units"),
        ("model_version", "lambda_reg", "float", False, None),  # the SQL name, not lambda_
        ("model_version", "note", "text", True, None),  # Text
        ("participant", "hit_id", "text", True, None),
        ("trainer_run", "fit_seconds", "float", True, "seconds"),
    ],
)
def test_types_units_and_nullability_come_from_the_models(
    table: str, column: str, kind: str, nullable: bool, unit: str | None
) -> None:
    entry = _columns(build_codebook())[table][column]
    assert (entry["type"], entry["nullable"], entry["unit"]) == (kind, nullable, unit)
    assert column_type(Base.metadata.tables[table].c[column]) == kind


def test_tables_can_be_chosen_and_columns_left_out() -> None:
    book = build_codebook(["episode", "participant"], omit={"participant": {"token_hash"}})
    assert [t["name"] for t in book["tables"]] == ["episode", "participant"]
    names = [c["name"] for c in book["tables"][1]["columns"]]
    assert "token_hash" not in names
    assert "live_socket" in names
    assert book["tables"][0]["primary_key"] == ["id"]
    assert book["tables"][0]["meaning"].startswith("One trial (or practice round)")
    json.dumps(book)  # JSON as it is


def test_docs_data_md_column_tables_are_the_codebook() -> None:
    text = DATA_MD.read_text(encoding="utf-8")
    regions = re.findall(r"<!-- codebook: (\w+) -->", text)
    assert regions == list(Base.metadata.tables), "one generated table per table, in order"
    assert render_docs(text) == text, (
        "docs/data.md's column tables differ from the models' doc=/info: run "
        "`python -m server.admin.codebook docs/data.md`"
    )


def test_a_changed_meaning_in_the_docs_is_put_back(tmp_path: Path) -> None:
    text = DATA_MD.read_text(encoding="utf-8")
    edited = text.replace("| the key's cost, including an automatic switch's |", "| cost |")
    assert edited != text
    path = tmp_path / "data.md"
    path.write_text(edited, encoding="utf-8")
    assert main([str(path)]) == 0
    assert path.read_text(encoding="utf-8") == text
    with pytest.raises(KeyError, match="nosuchtable"):
        render_docs("<!-- codebook: nosuchtable -->\n<!-- /codebook -->\n")


def test_the_markdown_codebook_has_a_section_and_a_row_per_column() -> None:
    book = build_codebook(["step"])
    md = codebook_markdown(book)
    assert "## `step`" in md
    for column in Base.metadata.tables["step"].columns:
        assert f"| `{column.name}` |" in md
    assert "| `q_keep` | float, NULL | cost units |" in md


def test_the_export_codebook_lists_every_exported_column_and_what_is_left_out() -> None:
    from server.admin.export import (
        EXPORTED_TABLES,
        NEVER_EXPORTED_COLUMNS,
        NEVER_EXPORTED_TABLES,
        PSEUDONYMISED_COLUMNS,
        export_codebook,
    )

    # every table is either exported or never exported, with a reason
    assert set(EXPORTED_TABLES) | set(NEVER_EXPORTED_TABLES) == set(Base.metadata.tables)
    assert not set(EXPORTED_TABLES) & set(NEVER_EXPORTED_TABLES)
    book = export_codebook(pseudonymised=True)
    assert [t["name"] for t in book["tables"]] == list(EXPORTED_TABLES)
    derived = {"step": ["typed_ahead", "since_shown_ms", "shown_ms", "rtt_ms"]}
    for table in book["tables"]:
        omitted = NEVER_EXPORTED_COLUMNS.get(table["name"], {})
        expected = [c.name for c in Base.metadata.tables[table["name"]].columns]
        stored = [n for n in expected if n not in omitted]
        # the stored columns, then the derived ones: described, nullable, marked
        extra = derived.get(table["name"], [])
        assert [c["name"] for c in table["columns"]] == stored + extra
        for c in table["columns"]:
            assert c["derived"] is (c["name"] in extra)
            assert c["meaning"]
            if c["derived"]:
                assert c["nullable"]
                assert c["meaning"].startswith("derived:")
        for c in table["columns"]:
            hidden = c["name"] in PSEUDONYMISED_COLUMNS.get(table["name"], ())
            assert c["pseudonymised"] is hidden
    assert set(book["never_exported"]["tables"]) == set(NEVER_EXPORTED_TABLES)
    assert set(book["never_exported"]["columns"]) == {
        "participant.token_hash",
        "participant.live_socket",
        "participant.resume_hash",
        "episode.press_base",
        "episode.press_page",
    }
    assert all(why for why in book["never_exported"]["tables"].values())
    raw = export_codebook(pseudonymised=False)
    assert raw["pseudonymised"] is False
    assert not any(c["pseudonymised"] for t in raw["tables"] for c in t["columns"])
