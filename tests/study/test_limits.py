"""The limits in front of every route (server/security.py, docs/settings.md "Limits").

The ASGI-level tests run on both backends; the socket-level ones start a real
``assistlab serve`` (uvicorn with the guarded protocol) on loopback.
"""

from __future__ import annotations

import asyncio
import json
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.bots.local import local_server
from server.config import Settings
from server.db import upgrade

STUDY = """
id = "limits"
name = "limits"
maps = ["tiny"]
conditions = ["direct"]
trials_per_participant = 1
practice_trials = 0
"""
MiB = 1 << 20


def _settings(db_url: str, tmp_path: Path, **kw: Any) -> Settings:
    upgrade(db_url)
    (tmp_path / "study.toml").write_text(STUDY)
    return Settings(env="test", database_url=db_url, study_file=tmp_path / "study.toml", **kw)


@pytest.fixture
def app_client(db_url: str, tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(_settings(db_url, tmp_path, join_rate_limit="off"))) as c:
        yield c


def _join(client: TestClient, n: int) -> int:
    body = {"platform": "mturk", "worker_id": f"W{n}", "assignment_id": f"A{n}"}
    return client.post("/api/join", json=body).status_code


def test_300_joins_from_one_address_are_limited(db_url: str, tmp_path: Path) -> None:
    settings = _settings(db_url, tmp_path, join_rate_limit="30/minute")
    with TestClient(create_app(settings)) as client:
        codes = [_join(client, n) for n in range(300)]
        assert codes[:30] == [201] * 30
        assert set(codes[30:]) == {429}
        r = client.post(
            "/api/join", json={"platform": "mturk", "worker_id": "X", "assignment_id": "Y"}
        )
        assert r.status_code == 429
        assert 1 <= int(r.headers["retry-after"]) <= 60
        assert "too many joins" in r.json()["detail"]
        # another address is not held up by this one's joins
        other = TestClient(client.app, client=("203.0.113.9", 5000))
        assert _join(other, 1000) == 201


def test_a_preview_is_not_counted_as_a_join(db_url: str, tmp_path: Path) -> None:
    """A preview (refused with 409, nothing allocated) does not use up the address's
    joins, and is answered 409 even once they are spent; every real join still counts."""
    settings = _settings(db_url, tmp_path, join_rate_limit="5/minute")
    preview = {
        "platform": "mturk",
        "worker_id": "P",
        "assignment_id": "ASSIGNMENT_ID_NOT_AVAILABLE",
    }
    with TestClient(create_app(settings)) as client:
        assert [client.post("/api/join", json=preview).status_code for _ in range(50)] == [409] * 50
        assert [_join(client, n) for n in range(7)] == [201] * 5 + [429] * 2
        assert client.post("/api/join", json=preview).status_code == 409


def test_a_200_mib_body_is_refused_unread(app_client: TestClient) -> None:
    """The body cap answers from the declared length: the app never asks for the body."""
    app = app_client.app
    asked = 0
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        nonlocal asked
        asked += 1
        return {"type": "http.request", "body": b"x" * 65536, "more_body": True}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/api/join",
        "raw_path": b"/api/join",
        "query_string": b"",
        "root_path": "",
        "headers": [
            (b"host", b"testserver"),
            (b"content-type", b"application/json"),
            (b"content-length", str(200 * MiB).encode()),
        ],
        "client": ("127.0.0.1", 1234),
        "server": ("testserver", 80),
        "state": {},
    }
    asyncio.run(app(scope, receive, send))  # type: ignore[arg-type]
    assert asked == 0
    assert sent[0]["status"] == 413
    body = json.loads(sent[1]["body"])
    assert "larger than the 65536 bytes" in body["detail"]
    # a chunked body is cut off as it passes the cap, not read to its end
    scope["headers"] = [(b"host", b"testserver"), (b"content-type", b"application/json")]
    sent.clear()
    asyncio.run(app(scope, receive, send))  # type: ignore[arg-type]
    assert sent[0]["status"] == 413
    assert asked == 2  # 2 x 64 KiB: just past the cap


def _raw(port: int, data: bytes, *, wait: float = 5.0) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=wait) as s:
        s.sendall(data)
        chunks = []
        try:
            while chunk := s.recv(65536):
                chunks.append(chunk)
        except TimeoutError:
            pass
        return b"".join(chunks)


@pytest.fixture(scope="module")
def real_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    tmp = tmp_path_factory.mktemp("limits-real")
    url = f"sqlite:///{tmp / 'real.db'}"
    upgrade(url)
    (tmp / "study.toml").write_text(STUDY)
    env = {
        "ASSISTLAB_TRAINER": "off",
        "ASSISTLAB_HEADER_TIMEOUT_SECONDS": "1",
        "ASSISTLAB_BODY_TIMEOUT_SECONDS": "1",
        "ASSISTLAB_MAX_HEADER_BYTES": "4096",
    }
    with local_server(tmp / "study.toml", url, tmp / "server.log", settings=env) as base:
        yield int(base.rsplit(":", 1)[1])


def test_a_real_server_refuses_a_huge_body_at_once(real_server: int) -> None:
    head = (
        b"POST /api/join HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: %d\r\n\r\n" % (200 * MiB)
    )
    start = time.monotonic()
    answer = _raw(real_server, head + b"{" + b" " * 1000)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert time.monotonic() - start < 3
    assert b" " * 100 not in answer  # nothing of the body comes back


def test_a_half_sent_request_head_is_closed(real_server: int) -> None:
    start = time.monotonic()
    answer = _raw(real_server, b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ", wait=10)
    took = time.monotonic() - start
    assert answer.startswith(b"HTTP/1.1 408"), answer
    assert 0.8 < took < 5, took
    # a connection that never sends anything is closed too
    start = time.monotonic()
    assert _raw(real_server, b"", wait=10).startswith(b"HTTP/1.1 408")
    assert time.monotonic() - start < 5


def test_a_slow_body_gets_408(real_server: int) -> None:
    head = (
        b"POST /api/join HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 100\r\n\r\n{"
    )
    answer = _raw(real_server, head, wait=10)
    assert answer.startswith(b"HTTP/1.1 408"), answer
    assert b"did not arrive within 1 s" in answer


def test_a_huge_request_head_gets_431(real_server: int) -> None:
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 8192 + b"\r\n\r\n"
    assert _raw(real_server, head).startswith(b"HTTP/1.1 431")
    ok = _raw(real_server, b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
    assert ok.startswith(b"HTTP/1.1 200"), ok[:200]
    assert b"\r\nserver:" not in ok.lower()  # uvicorn's server header is off


def test_a_validation_error_never_echoes_the_input(app_client: TestClient) -> None:
    big = "z" * 20_000
    r = app_client.post("/api/join", json={"platform": big, "worker_id": big, "assignment_id": "A"})
    assert r.status_code == 422
    assert "zzzz" not in r.text
    assert len(r.content) < 2000
    fields = [tuple(e["loc"]) for e in r.json()["detail"]]
    assert ("body", "platform") in fields
    assert ("body", "worker_id") in fields
