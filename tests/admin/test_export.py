"""The export: every exported row comes back equal (values and types) from CSV, JSONL
and Parquet, through the API and the command; only the served study's rows; worker ids
pseudonymised unless a write-scope credential asks for them; the manifest is right;
and an export streams in constant memory without blocking the game's writers."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import subprocess
import sys
import tracemalloc
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server import __version__
from server.admin.export import (
    CHUNK_BYTES,
    EXPORTED_TABLES,
    NEVER_EXPORTED_COLUMNS,
    PSEUDONYMISED_COLUMNS,
    export_codebook,
    stream_export,
)
from server.admin.pseudonym import pseudonymise
from server.admin.tokens import create_token, revoke_token
from server.app import create_app
from server.cli import main
from server.config import Settings
from server.db import make_engine, session_factory, upgrade
from server.study.config import demo_study, parse_study
from server.study.models.base import Base, utcnow
from server.study.models.study import Episode, Event, Keydown, Participant, Step, SurveyAnswer
from server.study.models.training import ModelVersion, TrainerRun
from server.study.service import ensure_study
from server.training.runs import request_fit
from server.version import ROOT

STUDY_ID = "export-test"
STUDY = f"""
id = "{STUDY_ID}"
name = "export test"
maps = ["open"]
conditions = ["direct", "learned"]
trials_per_participant = 2
practice_trials = 1
max_steps = 20
completion_code = "DONE-1"

[[survey]]
id = "control"
kind = "likert"
scale = 7
prompt = "I felt in control."

[[survey]]
id = "comments"
kind = "text"
prompt = "Anything else?"
"""
OTHER_ID = "other-study"
SECRET = "export-test-" + "k" * 40
KEYS = ("left", "right", "up", "down", "rotate")
COMMENT = 'a "quoted", comma; a new\nline, naïve ✓'
WORKERS = [
    {"platform": "mturk", "worker_id": "A1B2C3D4", "assignment_id": "ASG-1", "hit_id": "HIT-9"},
    {
        "platform": "prolific",
        "worker_id": "5f00aa11",
        "assignment_id": "SES-2",
        "hit_id": "STUDY-2",
        "external_session_id": "SES-2",
    },
    {"platform": "mturk", "worker_id": "Z9Y8X7", "assignment_id": "ASG-3", "hit_id": "HIT-9"},
]


# --- a database with real rows of every exported table ------------------------------


def _until(ws: Any, kind: str) -> dict[str, Any]:
    while True:
        frame = json.loads(ws.receive_text())
        if frame["type"] == kind:
            return frame


def _play(client: TestClient, token: str, rng: np.random.Generator, drop_after: int) -> None:
    """Play every trial with random keys; drop the socket once after ``drop_after`` keys
    (all acknowledged) and resume on a new one, as a reloading page does."""
    episode: str | None = None
    acked = -1
    keys = 0
    while True:
        with client.websocket_connect("/ws") as ws:
            hello = {"type": "hello", "token": token, "episode": episode, "last_ack": acked}
            ws.send_text(json.dumps(hello))
            state = _until(ws, "state")
            ws.send_text(
                json.dumps(
                    {"type": "event", "kind": "focus", "data": {"n": keys}, "client_ms": 1.5e12}
                )
            )
            dropped = False
            while not state["finished"] and not dropped:
                episode, seq = state["episode"], state["t"]
                while True:
                    key = KEYS[int(rng.integers(len(KEYS)))]
                    frame = {"type": "key", "episode": episode, "seq": seq, "key": key}
                    ms = 1.7e12 + seq * 50.0
                    facts = _display_facts(seq, ms)
                    ws.send_text(json.dumps({**frame, "client_ms": ms, "press": seq, **facts}))
                    step = _until(ws, "step")
                    acked = _until(ws, "ack")["seq"]
                    if step["done"]:
                        state = _until(ws, "state")
                    # the page's input log: this key as a keydown (stored, then logged)
                    down = {"key": key, "client_ms": ms, "outcome": "sent"}
                    log = {"type": "inputs", "episode": episode, "first": seq, "keys": [down]}
                    if "seen" in facts:
                        down["seen"] = facts["seen"]
                    if step["done"]:  # the last step's display, which no key carries
                        log["shown"] = {"seq": seq, "client_ms": ms + 333.25, "rtt_ms": 77.5}
                    ws.send_text(json.dumps(log))
                    _until(ws, "logged")
                    keys += 1
                    seq += 1
                    if step["done"]:
                        acked = -1
                        break
                    if keys == drop_after:
                        dropped = True
                        break
            if not dropped:
                return


def _display_facts(seq: int, ms: float) -> dict[str, Any]:
    """What a page says was on its screen for key ``seq`` pressed at ``ms``: every third
    key typed ahead (pressed 60 ms before step seq - 1 was drawn), the others 40 ms after
    it; every fifth key says nothing (an older page)."""
    if seq % 5 == 4:
        return {}
    ahead = seq % 3 == 2
    facts: dict[str, Any] = {
        "seen": -1 if seq == 0 else seq - (2 if ahead else 1),
        "shown_ms": ms + (60.0 if ahead else -40.0),
        "queued": seq % 2,
    }
    if seq > 0:
        facts["rtt_ms"] = 100.0 + 2.5 * seq
    return facts


def _take_part(client: TestClient, worker: dict[str, str], seed: int, drop_after: int) -> None:
    joined = client.post("/api/join", json=worker)
    assert joined.status_code == 201, joined.text
    auth = {"Authorization": f"Bearer {joined.json()['token']}"}
    assert client.post("/api/consent", headers=auth).status_code == 200
    _play(client, joined.json()["token"], np.random.default_rng(seed), drop_after)
    answers = {"control": 5 + seed % 2, "comments": COMMENT}
    assert client.post("/api/survey", json={"answers": answers}, headers=auth).status_code == 200
    body = {"turk_submit_to": "https://workersandbox.mturk.com"}
    submitted = client.post("/api/submit", json=body, headers=auth)
    assert submitted.status_code == 200, submitted.text


def _learned_version(session: Any) -> None:
    prior = session.get(ModelVersion, (STUDY_ID, 0))
    session.add(
        ModelVersion(
            study_id=STUDY_ID,
            version=1,
            kind="learned",
            features=list(prior.features),
            memory=prior.memory,
            theta=[0.25 * (k % 3) for k in range(len(prior.features))],
            lambda_=0.001,
            prior=dict(prior.prior),
            n_steps=321,
            heldout_nll=1.0625,
            note="made by the export test",
            status="accepted",
            reason="held-out NLL 1.06 < 1.10",
            parent_version=0,
            dagger_round=1,
            n_episodes=12,
            train_nll=1.03125,
            heldout_nll_active=1.1,
            heldout_steps=99,
            fit_seconds=0.5,
            code_version="0.1.0+test",
            metrics={"nll_by_lambda": {"0.001": 1.0625, "0.01": 1.07}, "rows": 40},
            activated_at=utcnow(),
        )
    )


def _other_study(session: Any) -> None:
    """A second study in the same database, whose rows must never be exported."""
    other = demo_study().model_copy(update={"id": OTHER_ID})
    ensure_study(session, other)
    p = Participant(
        id="other-p",
        study_id=OTHER_ID,
        platform="local",
        worker_id=WORKERS[0]["worker_id"],
        assignment_id="OTHER-A",
        status="started",
    )
    session.add(p)
    session.flush()
    ep = Episode(
        id="other-e",
        participant_id=p.id,
        study_id=OTHER_ID,
        trial_index=0,
        condition="direct",
        map_name="open",
        map_digest="0" * 64,
        goal=0,
    )
    session.add(ep)
    session.flush()
    session.add_all(
        [
            Step(
                episode_id=ep.id,
                seq=0,
                t=0,
                state_before=0,
                key=0,
                effect=0,
                state_input=0,
                action=0,
                state_after=0,
                belief=[1.0],
                cost=1.0,
                time=1.0,
                decision_us=1.0,
            ),
            Keydown(episode_id=ep.id, n=0, key=0, repeat=False, outcome="sent"),
            Event(participant_id=p.id, episode_id=ep.id, kind="blur", payload={}),
            SurveyAnswer(participant_id=p.id, item="control", value="1"),
            TrainerRun(study_id=OTHER_ID, trigger="minutes", status="skipped"),
        ]
    )


@dataclass
class Filled:
    app: Any
    client: TestClient
    url: str
    study_file: Path
    read: str
    write: str


def _settings(url: str, study_file: Path) -> Settings:
    return Settings(
        env="test",
        database_url=url,
        study_file=study_file,
        min_key_interval_ms=0,
        max_frames_per_second=1000.0,  # keys flat out, faster than the budget a page needs
        secret_key=SECRET,
    )


def _fill(url: str, tmp_path: Path) -> Iterator[Filled]:
    upgrade(url)
    study_file = tmp_path / "study.toml"
    study_file.write_text(STUDY)
    app = create_app(_settings(url, study_file))
    with TestClient(app) as client:
        with app.state.runtime.db.sessions.begin() as s:
            _learned_version(s)
            _other_study(s)
            read = create_token(s, "reader", "read")[1]
            write = create_token(s, "writer", "write")[1]
            run = request_fit(s, STUDY_ID, requested_by="token:writer")
            run.status, run.holder, run.model_version = "accepted", "host:42", 1
            run.started_at = utcnow()
            run.ended_at = run.started_at + timedelta(seconds=2)
            run.n_steps, run.n_episodes, run.fit_seconds = 321, 12, 0.5
            run.reason, run.log = "accepted: better", "fit started\nfit done, 0.5 s"
        for i, worker in enumerate(WORKERS):
            _take_part(client, worker, seed=i, drop_after=4 + 5 * i)
        yield Filled(app, client, url, study_file, read, write)


@pytest.fixture
def filled(db_url: str, tmp_path: Path) -> Iterator[Filled]:
    """Three workers who played every trial over the websocket (with a dropped
    connection, page events, survey answers), a learned version, a trainer run, API
    tokens, and another study's rows beside them; on each backend."""
    yield from _fill(db_url, tmp_path)


@pytest.fixture
def sqlite_filled(tmp_path: Path) -> Iterator[Filled]:
    """The same on SQLite only."""
    yield from _fill(f"sqlite:///{tmp_path / 'filled.db'}", tmp_path)


# --- the database's rows and the parsers ---------------------------------------------


def _db_rows(url: str, table: str, *, raw: bool) -> list[dict[str, Any]]:
    """What an export of ``table`` must hold, worked out here without the export's code:
    the served study's rows in key order, minus the never-exported columns."""
    t = Base.metadata.tables[table]
    participant, episode = Base.metadata.tables["participant"], Base.metadata.tables["episode"]
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            parts = set(
                conn.scalars(sa.select(participant.c.id).where(participant.c.study_id == STUDY_ID))
            )
            eps = set(conn.scalars(sa.select(episode.c.id).where(episode.c.study_id == STUDY_ID)))
            names = [c.name for c in t.columns]
            rows = [
                dict(zip(names, r, strict=True))
                for r in conn.execute(sa.select(*t.columns).order_by(*t.primary_key.columns))
            ]
    finally:
        engine.dispose()

    def ours(row: dict[str, Any]) -> bool:
        if table == "study":
            return row["id"] == STUDY_ID
        if "study_id" in row:
            return row["study_id"] == STUDY_ID
        if table in ("step", "keydown"):
            return row["episode_id"] in eps
        return row["participant_id"] in parts

    out = []
    if table == "step":
        rows = _with_derived(url, rows)
    for row in filter(ours, rows):
        for name in NEVER_EXPORTED_COLUMNS.get(table, {}):
            del row[name]
        if not raw:
            for name in PSEUDONYMISED_COLUMNS.get(table, ()):
                if row[name] is not None:
                    row[name] = pseudonymise(SECRET, STUDY_ID, row[name])
        out.append(row)
    return out


def _with_derived(url: str, steps: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The step rows with their derived columns, worked out here from the stored ones
    (docs/data.md, "What the worker saw"): the next step's display facts, or the
    episode's final ones for the step that ended it."""
    episode = Base.metadata.tables["episode"]
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            ends = {
                e.id: e
                for e in conn.execute(
                    sa.select(
                        episode.c.id,
                        episode.c.n_steps,
                        episode.c.final_shown_ms,
                        episode.c.final_rtt_ms,
                    )
                )
            }
    finally:
        engine.dispose()
    by_key = {(r["episode_id"], r["seq"]): r for r in steps}
    out = []
    for r in steps:
        after = by_key.get((r["episode_id"], r["seq"] + 1))
        end = ends[r["episode_id"]]
        last = after is None and end.n_steps == r["seq"] + 1
        seen, shown = r["seen"], r["prev_shown_ms"]
        out.append(
            r
            | {
                "typed_ahead": None if seen is None else seen < r["seq"] - 1,
                "since_shown_ms": (
                    None
                    if shown is None or r["client_time_ms"] is None
                    else r["client_time_ms"] - shown
                ),
                "shown_ms": end.final_shown_ms if last else after and after["prev_shown_ms"],
                "rtt_ms": end.final_rtt_ms if last else after and after["prev_rtt_ms"],
            }
        )
    return out


def _columns(book: dict[str, Any], table: str) -> list[dict[str, Any]]:
    return next(t for t in book["tables"] if t["name"] == table)["columns"]


def _from_csv(cell: str, column: dict[str, Any]) -> Any:
    if cell == "" and column["nullable"]:
        return None
    parse = {
        "text": str,
        "integer": int,
        "float": float,
        "boolean": {"true": True, "false": False}.__getitem__,
        "time": datetime.fromisoformat,
        "JSON": json.loads,
    }[column["type"]]
    if column["type"] == "time":
        assert cell.endswith("+00:00"), cell  # ISO 8601 in UTC
    return parse(cell)


def parse_csv(text: str, columns: list[dict[str, Any]]) -> list[dict[str, Any]]:
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader)
    assert header == [c["name"] for c in columns]
    return [
        {c["name"]: _from_csv(cell, c) for c, cell in zip(columns, row, strict=True)}
        for row in reader
    ]


def parse_jsonl(text: str, columns: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for line in text.splitlines():
        obj = json.loads(line)
        assert list(obj) == [c["name"] for c in columns]
        for c in columns:
            if c["type"] == "time" and obj[c["name"]] is not None:
                obj[c["name"]] = datetime.fromisoformat(obj[c["name"]])
        out.append(obj)
    return out


def assert_same_rows(got: list[dict[str, Any]], want: list[dict[str, Any]], table: str) -> None:
    assert len(got) == len(want), table
    for g, w in zip(got, want, strict=True):
        assert g == w, table
        for name, value in w.items():  # equal and of the same type (1 == 1.0 == True)
            if value is not None:
                assert type(g[name]) is type(value), (table, name, g[name], value)


# --- through the API --------------------------------------------------------------------


def test_the_api_exports_every_table_back_to_the_database_rows(filled: Filled) -> None:
    client = filled.client
    read = {"Authorization": f"Bearer {filled.read}"}
    write = {"Authorization": f"Bearer {filled.write}"}
    book = client.get("/admin/api/codebook", headers=read).json()
    assert [t["name"] for t in book["tables"]] == list(EXPORTED_TABLES)
    for table in EXPORTED_TABLES:
        columns = _columns(book, table)
        want = _db_rows(filled.url, table, raw=False)
        assert want, f"the fixture made no {table} rows"
        for fmt, parse in (("csv", parse_csv), ("jsonl", parse_jsonl)):
            r = client.get(f"/admin/api/export/{table}.{fmt}", headers=read)
            assert r.status_code == 200, r.text
            assert r.headers["content-disposition"] == (
                f'attachment; filename="{STUDY_ID}-{table}.{fmt}"'
            )
            assert_same_rows(parse(r.text, columns), want, f"{table}.{fmt}")
    assert (
        client.get("/admin/api/export/step.csv", headers=read)
        .headers["content-type"]
        .startswith("text/csv")
    )
    # the other study's rows are in the database, never in the export
    assert len(_db_rows(filled.url, "step", raw=False)) < _count(filled.url, "step")
    # the derived columns compared above hold every kind of value
    steps = _db_rows(filled.url, "step", raw=False)
    assert {s["typed_ahead"] for s in steps} == {True, False, None}
    assert any(s["since_shown_ms"] is not None and s["since_shown_ms"] < 0 for s in steps)
    assert any(s["rtt_ms"] == 77.5 for s in steps), "an episode's last step, from final_rtt_ms"
    assert any(s["shown_ms"] is None for s in steps)
    assert any(s["shown_ms"] for s in steps)

    # pseudonyms: stable, not the raw id; raw ids only for a write-scope token
    columns = _columns(book, "participant")
    pseudo = parse_csv(client.get("/admin/api/export/participant.csv", headers=read).text, columns)
    again = parse_jsonl(
        client.get("/admin/api/export/participant.jsonl", headers=read).text, columns
    )
    assert [p["worker_id"] for p in pseudo] == [p["worker_id"] for p in again]
    raw_ids = {w["worker_id"] for w in WORKERS}
    for p in pseudo:
        assert p["worker_id"] not in raw_ids
        assert len(p["worker_id"]) == 16
        assert p["assignment_id"] not in {w["assignment_id"] for w in WORKERS}
    refused = client.get("/admin/api/export/participant.csv?raw_worker_ids=true", headers=read)
    assert refused.status_code == 403
    assert "scope write" in refused.json()["detail"]
    raw = client.get("/admin/api/export/participant.csv?raw_worker_ids=true", headers=write)
    assert raw.status_code == 200
    assert_same_rows(
        parse_csv(raw.text, columns), _db_rows(filled.url, "participant", raw=True), "raw"
    )
    assert {p["worker_id"] for p in parse_csv(raw.text, columns)} == raw_ids


def _count(url: str, table: str) -> int:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return int(
                conn.scalar(sa.select(sa.func.count()).select_from(Base.metadata.tables[table]))
                or 0
            )
    finally:
        engine.dispose()


@pytest.mark.parametrize(
    ("path", "needle"),
    [
        ("/admin/api/export/api_token.csv", "valid: study, participant"),
        ("/admin/api/export/steps.csv", "no exported table 'steps'"),
        ("/admin/api/export/step.xlsx", "FORMAT one of csv, jsonl"),
        ("/admin/api/export/step", "TABLE.FORMAT"),
        ("/admin/api/export/step.parquet", "csv, jsonl"),
    ],
)
def test_an_unknown_table_or_format_is_a_404_that_lists_the_valid_ones(
    tmp_path: Path, path: str, needle: str
) -> None:
    url = f"sqlite:///{tmp_path / 'e.db'}"
    upgrade(url)
    (tmp_path / "study.toml").write_text(STUDY)
    app = create_app(_settings(url, tmp_path / "study.toml"))
    with TestClient(app) as client:
        with app.state.runtime.db.sessions.begin() as s:
            token = create_token(s, "reader", "read")[1]
        assert client.get(path).status_code == 401  # anonymous
        r = client.get(path, headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 404
        assert needle in r.json()["detail"]
        for other in ("/admin/api/codebook", "/admin/api/results"):
            assert client.get(other).status_code == 401
        results = client.get("/admin/api/results", headers={"Authorization": f"Bearer {token}"})
        assert results.json()["rows"] == []


# --- through the command --------------------------------------------------------------


def _export(filled: Filled, out: Path, *extra: str) -> int:
    argv = ["export", "--out", str(out), "--database-url", filled.url]
    return main([*argv, "--study", str(filled.study_file), "--no-progress", *extra])


def _read_export(out: Path, fmt: str, book: dict[str, Any], table: str) -> list[dict[str, Any]]:
    columns = _columns(book, table)
    if fmt == "parquet":
        import pyarrow.parquet as pq

        rows = pq.read_table(out / f"{table}.parquet").to_pylist()
        for row in rows:
            for c in columns:
                if c["type"] == "JSON" and row[c["name"]] is not None:
                    row[c["name"]] = json.loads(row[c["name"]])
        return rows
    text = (out / f"{table}.{fmt}").read_text(encoding="utf-8")
    return parse_csv(text, columns) if fmt == "csv" else parse_jsonl(text, columns)


def _check_directory(out: Path, fmt: str, filled: Filled, *, raw: bool) -> dict[str, Any]:
    manifest = json.loads((out / "manifest.json").read_text())
    book = json.loads((out / "codebook.json").read_text())
    assert book == json.loads(json.dumps(export_codebook(pseudonymised=not raw)))
    assert "## `step`" in (out / "codebook.md").read_text()
    assert (manifest["study"], manifest["format"], manifest["pseudonymised"]) == (
        STUDY_ID,
        fmt,
        not raw,
    )
    assert parse_study(manifest["study_file"], source="manifest") == filled.app.state.runtime.study
    assert manifest["code_version"]["version"] == __version__
    if (ROOT / ".git").exists():
        head = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        assert manifest["code_version"]["git_commit"] == head
    files = {f["file"]: f for f in manifest["files"]}
    assert set(files) == {f"{t}.{fmt}" for t in EXPORTED_TABLES} | {"codebook.json", "codebook.md"}
    for entry in manifest["files"]:
        data = (out / entry["file"]).read_bytes()
        assert entry["sha256"] == hashlib.sha256(data).hexdigest()
        assert entry["bytes"] == len(data)
    for table in EXPORTED_TABLES:
        want = _db_rows(filled.url, table, raw=raw)
        assert files[f"{table}.{fmt}"]["rows"] == len(want)
        assert_same_rows(_read_export(out, fmt, book, table), want, f"{table}.{fmt}")
    return manifest


def test_the_command_writes_every_table_the_codebook_and_a_true_manifest(
    filled: Filled,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("ASSISTLAB_SECRET_KEY", SECRET)
    for fmt in ("csv", "jsonl"):
        out = tmp_path / f"out-{fmt}"
        assert _export(filled, out, "--format", fmt) == 0
        _check_directory(out, fmt, filled, raw=False)
    assert "exported 9 tables" in capsys.readouterr().out

    # raw ids: a write-scope token by --token or ASSISTLAB_ADMIN_TOKEN
    monkeypatch.setenv("ASSISTLAB_ADMIN_TOKEN", filled.write)
    assert _export(filled, tmp_path / "raw", "--raw-worker-ids") == 0
    _check_directory(tmp_path / "raw", "csv", filled, raw=True)
    assert "authorised by token:writer" in capsys.readouterr().err


def test_max_rtt_ms_leaves_out_far_participants_with_every_row_and_says_so(
    filled: Filled,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("ASSISTLAB_SECRET_KEY", SECRET)
    engine = make_engine(filled.url)
    try:
        with engine.begin() as conn:
            people = list(
                conn.scalars(
                    sa.text("SELECT id FROM participant WHERE study_id = :s ORDER BY id"),
                    {"s": STUDY_ID},
                )
            )
            far, unmeasured = people[0], people[1]
            conn.execute(
                sa.text(
                    "UPDATE step SET prev_rtt_ms = prev_rtt_ms + 800 WHERE episode_id IN "
                    "(SELECT id FROM episode WHERE participant_id = :p)"
                ),
                {"p": far},
            )
            conn.execute(
                sa.text(
                    "UPDATE step SET prev_rtt_ms = NULL WHERE episode_id IN "
                    "(SELECT id FROM episode WHERE participant_id = :p)"
                ),
                {"p": unmeasured},
            )
            conn.execute(
                sa.text("UPDATE episode SET final_rtt_ms = NULL WHERE participant_id = :p"),
                {"p": unmeasured},
            )
    finally:
        engine.dispose()
    out = tmp_path / "near"
    assert _export(filled, out, "--max-rtt-ms", "500") == 0
    said = capsys.readouterr().out
    assert (
        "left out 1 participant (--max-rtt-ms 500): median round trip above 500 ms; "
        "1 with no round trip measured were kept"
    ) in said
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["left_out"] == {
        "max_rtt_ms": 500.0,
        "participants": 1,
        "reason": "median round trip above 500 ms",
        "unmeasured_kept": 1,
    }
    book = json.loads((out / "codebook.json").read_text())
    kept = _read_export(out, "csv", book, "participant")
    assert sorted(p["id"] for p in kept) == sorted(people[1:])
    episodes = _read_export(out, "csv", book, "episode")
    assert far not in {e["participant_id"] for e in episodes}
    theirs = {e["id"] for e in _db_rows(filled.url, "episode", raw=False)} - {
        e["id"] for e in episodes
    }
    assert theirs, "the far participant's episodes exist"
    for table in ("step", "keydown"):
        rows = _read_export(out, "csv", book, table)
        assert rows, table
        assert not {r["episode_id"] for r in rows} & theirs, table
        want = [r for r in _db_rows(filled.url, table, raw=False) if r["episode_id"] not in theirs]
        assert_same_rows(rows, want, table)
    for table in ("event", "survey_answer"):
        assert far not in {r["participant_id"] for r in _read_export(out, "csv", book, table)}
    files = {f["table"]: f["rows"] for f in manifest["files"] if f["table"]}
    assert files["participant"] == 2
    # without the option nothing is left out, and the manifest says so
    assert _export(filled, tmp_path / "all") == 0
    assert json.loads((tmp_path / "all" / "manifest.json").read_text())["left_out"] is None
    assert "left out" not in capsys.readouterr().out
    for bad in ("0", "-5", "inf", "fast"):
        with pytest.raises(SystemExit):
            _export(filled, tmp_path / f"bad{bad}", "--max-rtt-ms", bad)
        assert "--max-rtt-ms" in capsys.readouterr().err


def _one_line_error(capsys: pytest.CaptureFixture[str], run: Any) -> str:
    with pytest.raises(SystemExit) as exc:
        run()
    assert exc.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_the_command_refuses_raw_ids_without_a_write_token_and_a_full_directory(
    sqlite_filled: Filled,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    f = sqlite_filled
    monkeypatch.setenv("ASSISTLAB_SECRET_KEY", SECRET)
    monkeypatch.delenv("ASSISTLAB_ADMIN_TOKEN", raising=False)
    out = tmp_path / "x"
    line = _one_line_error(capsys, lambda: _export(f, out, "--raw-worker-ids"))
    assert "--token TOKEN or ASSISTLAB_ADMIN_TOKEN" in line
    line = _one_line_error(capsys, lambda: _export(f, out, "--raw-worker-ids", "--token", f.read))
    assert "has scope read" in line
    line = _one_line_error(
        capsys, lambda: _export(f, out, "--raw-worker-ids", "--token", "al_nope")
    )
    assert "unknown API token" in line
    engine = make_engine(f.url)
    with session_factory(engine).begin() as s:
        row, revoked = create_token(s, "old", "write")
        revoke_token(s, row.id)
    engine.dispose()
    line = _one_line_error(capsys, lambda: _export(f, out, "--raw-worker-ids", "--token", revoked))
    assert "was revoked" in line
    assert not out.exists()  # nothing written before the checks passed

    # a non-empty directory only with --force; a file never
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    line = _one_line_error(capsys, lambda: _export(f, out))
    assert "is not empty" in line
    assert "--force" in line
    assert _export(f, out, "--force") == 0
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "manifest.json").is_file()
    line = _one_line_error(capsys, lambda: _export(f, out / "notes.txt"))
    assert "is a file" in line

    line = _one_line_error(capsys, lambda: _export(f, out, "--format", "xlsx"))
    assert "csv" in line
    assert "parquet" in line


def test_parquet_round_trip_and_a_clear_error_without_pyarrow(
    sqlite_filled: Filled,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("ASSISTLAB_SECRET_KEY", SECRET)
    out = tmp_path / "pq"
    assert _export(sqlite_filled, out, "--format", "parquet") == 0
    _check_directory(out, "parquet", sqlite_filled, raw=False)
    import pyarrow.parquet as pq

    field = pq.read_schema(out / "step.parquet").field("decision_us")
    assert field.metadata[b"unit"] == b"microseconds"
    schema = pq.read_schema(out / "step.parquet")
    assert schema.field("received_at").metadata[b"unit"] == b"UTC"
    assert str(schema.field("received_at").type) == "timestamp[us, tz=UTC]"
    assert schema.field("q_keep").nullable
    assert not schema.field("cost").nullable

    monkeypatch.setitem(sys.modules, "pyarrow", None)  # as if it were not installed
    line = _one_line_error(
        capsys, lambda: _export(sqlite_filled, tmp_path / "none", "--format", "parquet")
    )
    assert "pip install 'assistlab[parquet]'" in line


def test_the_progress_bar_goes_to_stderr(
    sqlite_filled: Filled,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("ASSISTLAB_SECRET_KEY", SECRET)
    argv = ["export", "--out", str(tmp_path / "p"), "--database-url", sqlite_filled.url]
    assert main([*argv, "--study", str(sqlite_filled.study_file)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err[-1].startswith("[" + "#" * 30 + "]")
    assert "trainer_run" in err[-1]


# --- streaming ------------------------------------------------------------------------


def _bulk_steps(url: str, n: int) -> None:
    """A study whose one episode has ``n`` steps, inserted in bulk."""
    upgrade(url)
    engine = make_engine(url)
    try:
        with session_factory(engine).begin() as s:
            study = parse_study(STUDY, source="test")
            ensure_study(s, study)
            s.add(
                Participant(
                    id="p", study_id=STUDY_ID, platform="local", worker_id="w", assignment_id="a"
                )
            )
            s.flush()
            s.add(
                Episode(
                    id="e",
                    participant_id="p",
                    study_id=STUDY_ID,
                    trial_index=0,
                    condition="direct",
                    map_name="open",
                    map_digest="0" * 64,
                    goal=0,
                )
            )
        step = Base.metadata.tables["step"]
        with engine.begin() as conn:
            for start in range(0, n, 5000):
                conn.execute(
                    step.insert(),
                    [
                        {
                            "episode_id": "e",
                            "seq": i,
                            "t": i,
                            "state_before": i % 97,
                            "key": i % 5,
                            "effect": i % 4,
                            "state_input": i % 89,
                            "action": i % 2,
                            "state_after": i % 83,
                            "belief": [0.25, 0.25, 0.5],
                            "q_keep": 3.25,
                            "q_switch": None,
                            "cost": 1.0,
                            "time": 1.0,
                            "decision_us": 12.5,
                            "client_time_ms": 1.7e12 + i,
                            "received_at": utcnow(),
                        }
                        for i in range(start, min(n, start + 5000))
                    ],
                )
    finally:
        engine.dispose()


def test_the_api_streams_in_bounded_chunks(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'big.db'}"
    _bulk_steps(url, 3000)
    (tmp_path / "study.toml").write_text(STUDY)
    app = create_app(_settings(url, tmp_path / "study.toml"))
    with TestClient(app) as client:
        with app.state.runtime.db.sessions.begin() as s:
            token = create_token(s, "reader", "read")[1]
        headers = {"Authorization": f"Bearer {token}"}
        with client.stream("GET", "/admin/api/export/step.jsonl", headers=headers) as r:
            assert r.status_code == 200
            chunks = list(r.iter_raw())
    assert len(chunks) > 3  # not one body built in memory
    assert max(len(c) for c in chunks) < CHUNK_BYTES + 1000  # a chunk and one more row
    lines = b"".join(chunks).decode().splitlines()
    assert len(lines) == 3000
    assert [json.loads(ln)["seq"] for ln in lines] == list(range(3000))  # key order


def _peak_bytes(url: str, fmt: str) -> tuple[int, int]:
    """Peak traced allocation while streaming the step table, and the bytes produced."""
    tracemalloc.start()
    try:
        total = sum(len(c) for c in stream_export(url, STUDY_ID, "step", fmt, secret_key=SECRET))
        return tracemalloc.get_traced_memory()[1], total
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("fmt", ["csv", "jsonl"])
def test_an_export_runs_in_constant_memory(tmp_path: Path, fmt: str) -> None:
    small, big = f"sqlite:///{tmp_path / 'small.db'}", f"sqlite:///{tmp_path / 'big.db'}"
    _bulk_steps(small, 4000)
    _bulk_steps(big, 40000)
    peak_small, bytes_small = _peak_bytes(small, fmt)
    peak_big, bytes_big = _peak_bytes(big, fmt)
    assert bytes_big > 9 * bytes_small
    # ten times the rows, about the same memory (a whole table held would be ~10x)
    assert peak_big < 2 * peak_small, (peak_small, peak_big)


def test_an_export_reads_one_snapshot_and_never_blocks_a_writer(db_url: str) -> None:
    _bulk_steps(db_url, 6000)
    chunks = stream_export(db_url, STUDY_ID, "step", "csv", secret_key=SECRET)
    first = next(chunks)  # the export's transaction is open now
    writer = make_engine(db_url)
    step = Base.metadata.tables["step"]
    try:
        with writer.begin() as conn:  # SQLite: BEGIN IMMEDIATE; would wait 30 s if blocked
            start = utcnow()
            conn.execute(step.update().where(step.c.seq == 5999).values(cost=99.0))
            conn.execute(step.delete().where(step.c.seq == 0))
        assert (utcnow() - start).total_seconds() < 5
    finally:
        writer.dispose()
    text = (first + b"".join(chunks)).decode()
    rows = list(csv.reader(io.StringIO(text, newline="")))
    assert len(rows) == 6001  # the deleted first step is still in the snapshot
    cost = rows[0].index("cost")
    assert rows[-1][cost] == "1.0"  # the change came after the snapshot


@pytest.mark.postgres
def test_the_read_only_engine_refuses_writes_on_postgres(postgres_url: str) -> None:
    """psycopg 3 honours ``postgresql_readonly`` (server/db.py): an export cannot write."""
    upgrade(postgres_url)
    engine = make_engine(postgres_url, readonly=True)
    study = Base.metadata.tables["study"]
    try:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("SHOW transaction_read_only").scalar() == "on"
            with pytest.raises(sa.exc.InternalError, match="read-only transaction"):
                conn.execute(
                    study.insert().values(id="x", name="x", config={}, created_at=utcnow())
                )
    finally:
        engine.dispose()
