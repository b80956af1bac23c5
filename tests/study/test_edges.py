"""NUL, lone surrogates and non-finite numbers get a clear 422 on every route, on both
backends (server/security.py ``RequestGuard``; the game socket: protocol.py).

Before issue 10 a lone surrogate or ``NaN`` in a join id or survey text gave a 500
(FastAPI could not serialise its own 422), and on PostgreSQL so did a NUL.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.routing import iter_route_contexts
from fastapi.testclient import TestClient

from server.app import create_app
from server.config import Settings
from server.db import upgrade

STUDY = """
id = "edges"
name = "edges"
maps = ["tiny"]
conditions = ["direct"]
trials_per_participant = 1
practice_trials = 0
"""
# raw JSON bodies: what a hostile client can send that Python's json would parse
BODIES = {
    "NaN": (b'{"platform": "mturk", "worker_id": "W", "assignment_id": "A", "n": NaN}', "finite"),
    "Infinity": (b'{"answers": {"control": Infinity}}', "finite"),
    "-Infinity": (b'{"idle_s": -Infinity, "reason": "idle"}', "finite"),
    "surrogate": (
        b'{"platform": "mturk", "worker_id": "\\ud800", "assignment_id": "A"}',
        "lone surrogate",
    ),
    "surrogate key": (b'{"answers": {"\\udfff": "x"}}', "lone surrogate"),
    "NUL": (b'{"platform": "mturk", "worker_id": "W\\u0000", "assignment_id": "A"}', "NUL"),
    "NUL text": (b'{"answers": {"comments": "a\\u0000b"}}', "NUL"),
}


@pytest.fixture
def client(db_url: str, tmp_path: Path) -> Iterator[TestClient]:
    upgrade(db_url)
    (tmp_path / "study.toml").write_text(STUDY)
    settings = Settings(
        env="test", database_url=db_url, study_file=tmp_path / "study.toml", join_rate_limit="off"
    )
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def _routes(client: TestClient) -> list[tuple[str, str]]:
    out = []
    for context in iter_route_contexts(client.app.routes):  # type: ignore[attr-defined]
        if context.path and context.methods:
            url = re.sub(r"\{[^}]+\}", "x1", context.path)
            out.extend((m, url) for m in sorted(context.methods) if m != "HEAD")
    return out


def _token(client: TestClient) -> str:
    body = {"platform": "mturk", "worker_id": "EDGE", "assignment_id": "A1"}
    token: str = client.post("/api/join", json=body).json()["token"]
    return token


def test_every_route_refuses_them_with_a_clear_422(client: TestClient) -> None:
    routes = _routes(client)
    posts = [(m, u) for m, u in routes if m in ("POST", "PUT", "PATCH", "DELETE")]
    assert ("POST", "/api/join") in posts
    assert ("POST", "/api/survey") in posts
    assert any(u.startswith("/admin/api/") for _, u in posts)
    auth = {"Authorization": f"Bearer {_token(client)}", "content-type": "application/json"}
    for method, url in posts:
        for name, (body, why) in BODIES.items():
            r = client.request(method, url, content=body, headers=auth)
            assert r.status_code == 422, (method, url, name, r.status_code, r.text)
            assert why in r.json()["detail"], (url, name, r.text)
    # every route, any method, in the query string and in a path parameter
    for method, url in routes:
        for query in ("x=%00", "workerId=W%00", "x=%ED%A0%80"):
            r = client.request(method, f"{url}?{query}")
            assert r.status_code == 422, (method, url, query, r.status_code)
            assert "query string" in r.json()["detail"]
    for method, url in routes:
        if "x1" in url:
            r = client.request(method, url.replace("x1", "x%001"))
            assert r.status_code == 422, (method, url, r.status_code)
            assert "NUL" in r.json()["detail"]


def test_the_console_s_form_refuses_a_nul(client: TestClient) -> None:
    r = client.post(
        "/admin/login",
        content=b"username=a%00b&password=x",
        headers={"content-type": "application/x-www-form-urlencoded"},
    )
    assert r.status_code == 422
    assert "NUL" in r.json()["detail"]


def test_values_that_reach_the_route_are_stored_or_refused_never_a_500(
    client: TestClient,
) -> None:
    """Text that is valid Unicode but odd (emoji, right-to-left marks, 2,000 characters)
    is stored as given; the database answers what it stored."""
    token = _token(client)
    auth = {"Authorization": f"Bearer {token}"}
    odd = "\u202e🙂 é " + "z" * 1990
    with client.app.state.runtime.db.sessions() as s:  # type: ignore[attr-defined]
        from sqlalchemy import update

        from server.study.models.study import Participant

        s.execute(update(Participant).values(status="completed"))
        s.commit()
    items = client.get("/api/me", headers=auth).json()["survey"]
    answers: dict[str, object] = {i["id"]: 3 for i in items if i["kind"] == "likert"}
    answers["comments"] = odd
    r = client.post("/api/survey", headers=auth, json={"answers": answers})
    assert r.status_code == 200, r.text
    with client.app.state.runtime.db.sessions() as s:  # type: ignore[attr-defined]
        from sqlalchemy import select

        from server.study.models.study import SurveyAnswer

        stored = s.scalars(select(SurveyAnswer.value).where(SurveyAnswer.item == "comments"))
        assert list(stored) == [odd]


def test_the_game_socket_refuses_them_too(client: TestClient) -> None:
    token = _token(client)
    client.post("/api/consent", headers={"Authorization": f"Bearer {token}"})
    with client.websocket_connect("/ws") as ws:
        ws.send_text(json.dumps({"type": "hello", "token": token, "last_ack": -1}))
        state = json.loads(ws.receive_text())
        assert state["type"] == "state"
        for frame in (
            '{"type": "event", "kind": "focus", "data": {"a": "x\\u0000"}}',
            '{"type": "event", "kind": "focus", "data": {"a\\u0000": 1}}',
            '{"type": "event", "kind": "focus", "data": {"a": NaN}}',
            '{"type": "event", "kind": "focus", "data": {"a": "\\ud800"}}',
        ):
            ws.send_text(frame)
            error = json.loads(ws.receive_text())
            assert error["type"] == "error", frame
            assert error["code"] == "bad_json", (frame, error)
        ws.send_text(json.dumps({"type": "ping"}))
        assert json.loads(ws.receive_text())["type"] == "pong"  # the socket lives on
