"""The game socket through a real server (``assistlab serve``) and a real client.

What TestClient cannot show: the close code a browser sees for a bad token (uvicorn turns
a close before ``accept`` into an HTTP 403, which a browser reports as 1006), uvicorn's
own frame cap and per-message compression, and what lands in the access log.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx2
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from server.bots.local import local_server
from server.db import upgrade

STUDY = """
id = "ws-real"
name = "real socket"
maps = ["open"]
conditions = ["timeopt"]
trials_per_participant = 1
practice_trials = 1
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    tmp = tmp_path_factory.mktemp("ws-real")
    url = f"sqlite:///{tmp / 'real.db'}"
    upgrade(url)
    (tmp / "study.toml").write_text(STUDY)
    log = tmp / "server.log"
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_TRAINER": "off"}
    with local_server(tmp / "study.toml", url, log, settings=settings) as base:
        yield base, log


def _token(base: str, worker: str) -> str:
    r = httpx2.post(
        f"{base}/api/join",
        json={"platform": "local", "worker_id": worker, "assignment_id": f"{worker}-A"},
        timeout=10,
    )
    assert r.status_code == 201, r.text
    token: str = r.json()["token"]
    r = httpx2.post(f"{base}/api/consent", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 200, r.text
    return token


def _connect(base: str, **kw: object) -> ClientConnection:
    return connect(base.replace("http://", "ws://") + "/ws", proxy=None, **kw)  # type: ignore[arg-type]


def _close_code(ws: ClientConnection) -> tuple[list[dict[str, object]], int | None]:
    frames = []
    try:
        while True:
            frames.append(json.loads(ws.recv(timeout=10)))
    except ConnectionClosed as exc:
        return frames, exc.rcvd.code if exc.rcvd is not None else None


def test_a_bad_token_closes_with_4401_for_a_real_client(server: tuple[str, Path]) -> None:
    base, _ = server
    with _connect(base) as ws:
        ws.send(json.dumps({"type": "hello", "token": "not-a-token"}))
        frames, code = _close_code(ws)
    assert [f.get("code") for f in frames] == ["bad_token"]
    assert code == 4401  # not 1006: the page stops instead of retrying a dead token


def test_the_token_never_reaches_the_access_log(server: tuple[str, Path]) -> None:
    base, log = server
    token = _token(base, "log-worker")
    with _connect(base) as ws:
        ws.send(json.dumps({"type": "hello", "token": token}))
        state = json.loads(ws.recv(timeout=10))
        ws.send(json.dumps({"type": "key", "episode": state["episode"], "seq": 0, "key": "up"}))
        assert json.loads(ws.recv(timeout=10))["type"] == "step"
    text = log.read_text()
    assert '"WebSocket /ws"' in text or "/ws" in text
    assert token not in text
    assert token.split(".")[0] not in text


def test_frames_are_capped_by_the_server_and_not_compressed(server: tuple[str, Path]) -> None:
    base, _ = server
    token = _token(base, "big-worker")
    # The client offers per-message deflate; the server declines it (15 KB on the wire
    # must not inflate to 15 MiB in memory).
    with _connect(base, compression="deflate") as ws:
        assert ws.protocol.extensions == []
        ws.send(json.dumps({"type": "hello", "token": token}))
        json.loads(ws.recv(timeout=10))
        ws.send("x" * 5000)  # above max_frame_bytes (4096): the documented error, then 1009
        frames, code = _close_code(ws)
    assert [f.get("code") for f in frames] == ["too_large"]
    assert code == 1009
    with _connect(base) as ws:
        ws.send(json.dumps({"type": "hello", "token": token}))
        json.loads(ws.recv(timeout=10))
        ws.send("x" * 100_000)  # far above: uvicorn's own cap (4 x the limit) closes it
        frames, code = _close_code(ws)
    assert code == 1009
    assert all(f.get("type") != "step" for f in frames)
