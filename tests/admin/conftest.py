"""Fixtures of the admin tests: the app on a migrated database (``db_url``: SQLite and
PostgreSQL), API tokens of each scope, and a :class:`Game` that plays real keys through
the websocket, so the admin API is tested on rows the game wrote; the study tests'
``engine`` and ``session`` (on ``db_url``) for the export tests."""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from server.admin.tokens import create_token
from server.app import create_app
from server.config import Settings
from server.engine.maps import WALL, GridMap
from tests.helpers.databases import migrate
from tests.study.conftest import db_url, engine, session  # noqa: F401  (fixtures)

STUDY_ID = "admin-test"
SECRET = "admin-test-secret-" + "x" * 30
# tiny: S..1 / .#.. / ...2. A practice round (direct), then two timeopt trials.
STUDY = f"""
id = "{STUDY_ID}"
name = "admin test"
maps = ["tiny"]
conditions = ["timeopt"]
trials_per_participant = 2
practice_trials = 1
"""


def make_app(tmp_path: Path, url: str) -> FastAPI:
    migrate(url)
    (tmp_path / "study.toml").write_text(STUDY)
    settings = Settings(
        env="test",
        database_url=url,
        study_file=tmp_path / "study.toml",
        min_key_interval_ms=0,
        max_frames_per_second=1000.0,  # keys flat out, faster than the budget a page needs
        secret_key=SECRET,
        trainer="off",  # nothing may pick up the runs these tests request
    )
    return create_app(settings)


@pytest.fixture
def app(tmp_path: Path, db_url: str) -> FastAPI:  # noqa: F811  (the fixture above)
    return make_app(tmp_path, db_url)


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


def token(app: FastAPI, scope: str, name: str | None = None) -> str:
    """A new API token of ``scope`` (committed)."""
    with app.state.runtime.db.sessions.begin() as s:
        _, secret = create_token(s, name or f"test-{scope}", scope)
    return secret


def bearer(secret: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {secret}"}


@pytest.fixture
def read_headers(app: FastAPI, client: TestClient) -> dict[str, str]:
    return bearer(token(app, "read", "reader"))


@pytest.fixture
def write_headers(app: FastAPI, client: TestClient) -> dict[str, str]:
    return bearer(token(app, "write", "writer"))


def join(client: TestClient, worker: str, platform: str = "mturk") -> tuple[str, str]:
    """Join and consent as ``worker`` through the participant API: the participant id
    and its session token."""
    r = client.post(
        "/api/join",
        json={"platform": platform, "worker_id": worker, "assignment_id": f"A-{worker}"},
    )
    assert r.status_code == 201, r.text
    secret = str(r.json()["token"])
    assert client.post("/api/consent", headers=bearer(secret)).status_code == 200
    return str(r.json()["participant"]), secret


class Game:
    """One participant's game socket: ``key`` presses one key, ``finish_trial`` walks
    to the goal (shortest path, rotating where the axis changes). ``steps`` keeps every
    step frame the server sent, by episode."""

    def __init__(self, client: TestClient, app: FastAPI, session_token: str) -> None:
        self.client, self.app, self.session_token = client, app, session_token
        self.steps: dict[str, list[dict[str, Any]]] = {}
        self.sent: dict[str, list[str]] = {}

    def __enter__(self) -> Game:
        self._cm = self.client.websocket_connect("/ws")
        self.ws = self._cm.__enter__()
        hello = {"type": "hello", "token": self.session_token, "episode": None, "last_ack": -1}
        self.ws.send_text(json.dumps(hello))
        self.state = self._until("state")
        return self

    def __exit__(self, *exc: object) -> None:
        self._cm.__exit__(*exc)

    def _until(self, kind: str) -> dict[str, Any]:
        while True:
            frame: dict[str, Any] = json.loads(self.ws.receive_text())
            if frame["type"] == kind:
                return frame

    @property
    def episode(self) -> str:
        return str(self.state["episode"])

    def event(self, kind: str, data: dict[str, Any], client_ms: float) -> None:
        frame = {"type": "event", "kind": kind, "data": data, "client_ms": client_ms}
        self.ws.send_text(json.dumps(frame))

    def key(self, name: str, **facts: Any) -> dict[str, Any]:
        """Press ``name``; ``facts``: more fields of the key frame (what was on the screen:
        ``seen``, ``shown_ms``, ...)."""
        episode = self.episode
        sent = self.sent.setdefault(episode, [])
        seq = len(sent)
        frame = {"type": "key", "episode": episode, "seq": seq, "key": name, **facts}
        self.ws.send_text(json.dumps(frame))
        sent.append(name)
        step = self._until("step")
        acked = -1
        while acked < seq:  # one ack may cover several keys; the step comes first
            acked = self._until("ack")["seq"]
        self.steps.setdefault(episode, []).append(step)
        self.state.update(x=step["x"], y=step["y"], mode=step["mode"])
        if step["done"]:
            self.state = self._until("state")
        return step

    def finish_trial(self) -> str:
        """Play the current trial to its goal; the episode id it was."""
        episode = self.episode
        grid: GridMap = self.app.state.runtime.engines.grids[self.state["map"]["name"]]
        dist = _distances(grid, grid.goals[self.state["goal"]])
        while self.state.get("episode") == episode:
            x, y, mode = self.state["x"], self.state["y"], self.state["mode"]
            nx, ny = min(
                _neighbours(grid, x, y), key=lambda c: (dist[c], (c[1] != y) == (mode == "H"))
            )
            axis = "H" if ny == y else "V"
            if axis != mode:
                self.key("rotate")
            elif nx != x:
                self.key("right" if nx > x else "left")
            else:
                self.key("down" if ny > y else "up")
            assert len(self.sent[episode]) < 40, "did not reach the goal"
        return episode


def _neighbours(grid: GridMap, x: int, y: int) -> list[tuple[int, int]]:
    out = []
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        cx, cy = x + dx, y + dy
        if 0 <= cx < grid.width and 0 <= cy < grid.height and grid.cells[cy, cx] != WALL:
            out.append((cx, cy))
    return out


def _distances(grid: GridMap, goal: tuple[int, int]) -> dict[tuple[int, int], int]:
    dist = {goal: 0}
    queue = deque([goal])
    while queue:
        cell = queue.popleft()
        for n in _neighbours(grid, *cell):
            if n not in dist:
                dist[n] = dist[cell] + 1
                queue.append(n)
    return dist
