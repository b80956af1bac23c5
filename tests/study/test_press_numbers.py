"""Keydown numbers across pages (docs/protocol.md, "The input log"): the server is the
authority on ``presses``. A page numbers its keydowns from its state's ``presses``; the
same page reconnecting goes on where it was, another page taking the episode over (a
second tab, a reload) starts ``PRESS_RESERVE`` past everything handed out or stored, so
the late keydowns of the page it took over from (sent over HTTP once its game stopped)
never share a number with its own. And ``POST /api/inputs``, the stopped page's channel."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.study.models.study import Episode, Keydown
from server.study.protocol import PRESS_RESERVE
from tests.study.test_input_log import _keydown, _play_to_the_end, _tiny_app
from tests.study.test_ws import _make_app, _participant, _until


def _hello(ws: Any, token: str, page: str | None, episode: str | None = None) -> dict[str, Any]:
    frame: dict[str, Any] = {"type": "hello", "token": token, "episode": episode}
    if page is not None:
        frame["page"] = page
    ws.send_text(json.dumps(frame))
    return _until(ws, "state")


def _log_keys(ws: Any, episode: str, first: int, n: int, reason: str = "queue_full") -> None:
    keys = [_keydown("up", "ignored", reason, ms=float(first + i)) for i in range(n)]
    ws.send_text(json.dumps({"type": "inputs", "episode": episode, "first": first, "keys": keys}))
    assert _until(ws, "logged") == {
        "type": "logged",
        "episode": episode,
        "first": first,
        "last": first + n - 1,
    }


def _numbers(app: Any, episode: str) -> list[tuple[int, str | None, float | None]]:
    with app.state.runtime.db.sessions() as s:
        rows = s.execute(
            sa.select(Keydown.n, Keydown.reason, Keydown.client_time_ms)
            .where(Keydown.episode_id == episode)
            .order_by(Keydown.n)
        ).all()
    return [tuple(r) for r in rows]  # type: ignore[misc]


def test_a_page_that_takes_over_numbers_past_what_the_page_before_may_still_log(
    tmp_path: Path, db_url: str
) -> None:
    app = _make_app(tmp_path, url=db_url)
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as a:
            state = _hello(a, token, "page-A")
            episode = state["episode"]
            assert state["presses"] == 0
            _log_keys(a, episode, 0, 3)
            a.send_text(
                json.dumps(
                    {"type": "key", "episode": episode, "seq": 0, "key": "right", "press": 3}
                )
            )
            _until(a, "ack")
        with client.websocket_connect("/ws") as a2:
            # the same page reconnecting goes on where the server knows it was: no gap
            assert _hello(a2, token, "page-A", episode)["presses"] == 4
            with client.websocket_connect("/ws") as b:
                # a second tab takes the game over: past everything page A may still log
                state_b = _hello(b, token, "page-B", episode)
                assert state_b["presses"] == 4 + PRESS_RESERVE
                with pytest.raises(WebSocketDisconnect) as closed:
                    _until(a2, "never")
                assert closed.value.code == 4409
                # page A, stopped, logs the keydowns it had not sent and one pressed since
                # over HTTP, numbered on from its own count (below its reserve)
                late = {
                    "episode": episode,
                    "first": 4,
                    "keys": [
                        _keydown("left", "queued", "moving", ms=4.0),
                        _keydown("left", "ignored", "stopped", ms=5.0),
                    ],
                }
                answer = client.post(
                    "/api/inputs", json=late, headers={"Authorization": f"Bearer {token}"}
                )
                assert answer.status_code == 200, answer.text
                assert answer.json() == {
                    "type": "logged",
                    "episode": episode,
                    "first": 4,
                    "last": 5,
                }
                _log_keys(b, episode, state_b["presses"], 2, reason="repeat")
        numbers = _numbers(app, episode)
        assert [n for n, *_ in numbers] == [0, 1, 2, 4, 5, 1004, 1005]  # 3 is the step's
        assert [r for n, r, _ in numbers if n in (4, 5)] == ["moving", "stopped"]
        # the page that took over, reconnecting, goes on; a reload of it (a new page id)
        # and a client that sends no page id start past it again
        with client.websocket_connect("/ws") as b2:
            assert _hello(b2, token, "page-B", episode)["presses"] == 1006
        with client.websocket_connect("/ws") as c:
            assert _hello(c, token, "page-C", episode)["presses"] == 1006 + PRESS_RESERVE
        with client.websocket_connect("/ws") as d:
            assert _hello(d, token, None, episode)["presses"] == 1006 + 2 * PRESS_RESERVE
        with client.websocket_connect("/ws") as d2:  # no id: never the same page again
            assert _hello(d2, token, None, episode)["presses"] == 1006 + 3 * PRESS_RESERVE
    with app.state.runtime.db.sessions() as s:
        row = s.get(Episode, episode)
        assert row is not None
        assert row.press_base == 1006 + 3 * PRESS_RESERVE


def test_the_next_trial_belongs_to_the_page_that_played_the_last_one(
    tmp_path: Path, db_url: str
) -> None:
    app = _tiny_app(tmp_path, db_url)
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as ws:
            _, after = _play_to_the_end(ws, _hello(ws, token, "page-A"))
            assert after["presses"] == 0
            _log_keys(ws, after["episode"], 0, 2)
        with client.websocket_connect("/ws") as ws:  # the same page: no gap
            assert _hello(ws, token, "page-A", after["episode"])["presses"] == 2
        with client.websocket_connect("/ws") as ws:  # another page
            assert _hello(ws, token, "page-B", after["episode"])["presses"] == 2 + PRESS_RESERVE


def test_the_input_log_over_http_is_the_participant_s_own_and_stored_once(
    tmp_path: Path, db_url: str
) -> None:
    app = _make_app(tmp_path, url=db_url)
    with TestClient(app) as client:
        token, other = _participant(app), _participant(app, "W2")
        with client.websocket_connect("/ws") as ws:
            episode = _hello(ws, token, "page-A")["episode"]
        with client.websocket_connect("/ws") as ws:
            foreign = _hello(ws, other, "page-X")["episode"]
        auth = {"Authorization": f"Bearer {token}"}
        body = {"episode": episode, "first": 0, "keys": [_keydown("up", "ignored", "stopped")]}
        assert client.post("/api/inputs", json=body).status_code == 401
        bad_token = {"Authorization": "Bearer nope"}
        assert client.post("/api/inputs", json=body, headers=bad_token).status_code == 401
        mine = {**body, "episode": foreign}
        refused = client.post("/api/inputs", json=mine, headers=auth)
        assert refused.status_code == 404
        assert "not one of this participant's" in refused.json()["detail"]
        for wrong in (
            {**body, "keys": [_keydown("up", "ignored", "moving")]},  # reason does not fit
            {**body, "first": -1},
            {**body, "keys": []},
            {**body, "first": 99_999, "keys": body["keys"] * 2},  # past the log's end
            {**body, "type": "key"},
        ):
            assert client.post("/api/inputs", json=wrong, headers=auth).status_code == 422, wrong
        for _ in range(2):  # sent again (no answer came): stored once
            answer = client.post("/api/inputs", json={**body, "type": "inputs"}, headers=auth)
            assert answer.status_code == 200, answer.text
            assert answer.json() == {"type": "logged", "episode": episode, "first": 0, "last": 0}
        again = {**body, "keys": [_keydown("down", "ignored", "stopped", ms=9.0)]}
        assert client.post("/api/inputs", json=again, headers=auth).status_code == 200
        assert _numbers(app, episode) == [(0, "stopped", 1.0)]  # the first one kept
        assert _numbers(app, foreign) == []
