"""The page's input log over the socket (docs/protocol.md, "The input log"): keydowns
stored once, acknowledged by ``logged`` only when durable, linked to steps by ``press``,
and the end-of-trial figures in the ``state`` that follows a trial."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.app import create_app
from server.config import Settings
from server.db import upgrade
from server.study.models.study import Episode, Keydown, Step
from server.study.protocol import PRESS_RESERVE
from tests.study.test_ws import _make_app, _participant, _until

TINY = """
id = "log-test"
name = "input log test"
maps = ["tiny"]
conditions = ["direct"]
trials_per_participant = 1
practice_trials = 1

[training]
enabled = false
"""


def _tiny_app(tmp_path: Path, url: str) -> Any:
    """The tiny map (start at the top left, goals at the right end of the top and bottom
    rows), direct control: a trial is over in a few known keys."""
    upgrade(url)
    (tmp_path / "study.toml").write_text(TINY)
    settings = Settings(
        env="test",
        database_url=url,
        study_file=tmp_path / "study.toml",
        min_key_interval_ms=0,
        secret_key="x" * 40,
        max_frames_per_second=1000.0,
    )
    return create_app(settings)


def _keydown(key: str, outcome: str, reason: str | None = None, ms: float = 1.0) -> dict:
    return {"key": key, "client_ms": ms, "repeat": False, "outcome": outcome, "reason": reason}


def _log(app: Any) -> list[tuple[str, int, int, str, str | None]]:
    with app.state.runtime.db.sessions() as s:
        rows = s.execute(
            sa.select(
                Keydown.episode_id, Keydown.n, Keydown.key, Keydown.outcome, Keydown.reason
            ).order_by(Keydown.episode_id, Keydown.n)
        ).all()
    return [tuple(r) for r in rows]  # type: ignore[misc]


def test_keydowns_are_stored_once_acknowledged_and_linked_to_their_steps(
    tmp_path: Path, db_url: str
) -> None:
    app = _make_app(tmp_path, url=db_url)
    with TestClient(app) as client, client.websocket_connect("/ws") as ws:
        token = _participant(app)
        ws.send_text(json.dumps({"type": "hello", "token": token}))
        state = _until(ws, "state")
        assert state["presses"] == 0
        assert state["scored_cost"] == 0.0
        ep = state["episode"]
        # keydown 0 is sent as key 0; keydowns 1 and 2 waited (queued); 3 was ignored
        for seq, (press, key) in enumerate([(0, "right"), (1, "right"), (2, "left")]):
            frame = {"type": "key", "episode": ep, "seq": seq, "key": key, "press": press}
            ws.send_text(json.dumps(frame))
            _until(ws, "step")
        log = [
            _keydown("right", "sent"),
            _keydown("right", "queued", "moving"),
            _keydown("left", "queued", "offline"),
            _keydown("up", "ignored", "queue_full"),
        ]
        ws.send_text(json.dumps({"type": "inputs", "episode": ep, "first": 0, "keys": log}))
        assert _until(ws, "logged") == {"type": "logged", "episode": ep, "first": 0, "last": 3}
        # the same keydowns again (a reconnect, a reload): acknowledged, stored once
        ws.send_text(json.dumps({"type": "inputs", "episode": ep, "first": 2, "keys": log[2:]}))
        assert _until(ws, "logged")["last"] == 3
    assert _log(app) == [
        (ep, 0, 1, "sent", None),
        (ep, 1, 1, "queued", "moving"),
        (ep, 2, 0, "queued", "offline"),
        (ep, 3, 2, "ignored", "queue_full"),
    ]
    with app.state.runtime.db.sessions() as s:
        presses = s.execute(sa.select(Step.seq, Step.press).order_by(Step.seq)).all()
    assert [tuple(p) for p in presses] == [(0, 0), (1, 1), (2, 2)]
    # a new socket learns where the count stands: past it, for another page (this hello
    # names none), which must not meet what the page before may still log
    with TestClient(app) as client, client.websocket_connect("/ws") as ws:
        ws.send_text(json.dumps({"type": "hello", "token": token, "episode": ep}))
        assert _until(ws, "state")["presses"] == 4 + PRESS_RESERVE


def test_bad_or_foreign_input_logs_are_refused_with_a_reason(tmp_path: Path, db_url: str) -> None:
    app = _make_app(tmp_path, url=db_url)
    with TestClient(app) as client:
        token, other = _participant(app), _participant(app, "W2")
        with client.websocket_connect("/ws") as ws:
            ws.send_text(json.dumps({"type": "hello", "token": other}))
            foreign = _until(ws, "state")["episode"]
        with client.websocket_connect("/ws") as ws:
            early = {"type": "inputs", "episode": "x", "first": 0, "keys": [_keydown("up", "sent")]}
            ws.send_text(json.dumps(early))
            assert _until(ws, "error")["code"] == "hello_first"
            ws.send_text(json.dumps({"type": "hello", "token": token}))
            ep = _until(ws, "state")["episode"]
            bad = [
                ({"first": 0, "keys": [_keydown("up", "sent", "moving")]}, "does not fit"),
                ({"first": 0, "keys": [_keydown("up", "ignored")]}, "valid: queue_full"),
                ({"first": 0, "keys": [_keydown("jump", "sent")]}, "valid: left"),
                ({"first": 0, "keys": []}, "at least 1"),
                ({"first": -1, "keys": [_keydown("up", "sent")]}, "first"),
                ({"first": 0, "keys": [_keydown("up", "sent")] * 33}, "at most 32"),
            ]
            for fields, says in bad:
                ws.send_text(json.dumps({"type": "inputs", "episode": ep, **fields}))
                error = _until(ws, "error")
                assert error["code"] == "bad_field", error
                assert says in error["message"], error
            frame = {
                "type": "inputs",
                "episode": foreign,
                "first": 0,
                "keys": [_keydown("up", "sent")],
            }
            ws.send_text(json.dumps(frame))
            assert _until(ws, "error")["code"] == "unknown_episode"
            # the socket still works
            ws.send_text(json.dumps({"type": "key", "episode": ep, "seq": 0, "key": "right"}))
            assert _until(ws, "step")["seq"] == 0
        assert _log(app) == []


def _play_to_the_end(ws: Any, state: dict[str, Any]) -> tuple[int, dict[str, Any]]:
    """Play the tiny map's trial to its goal: the keys applied and the state after."""
    keys = ["right"] * 3 + (["rotate", "down", "down"] if state["goal"] == 1 else [])
    for seq, key in enumerate(keys):
        ws.send_text(
            json.dumps({"type": "key", "episode": state["episode"], "seq": seq, "key": key})
        )
        assert _until(ws, "step")["seq"] == seq
    return len(keys), _until(ws, "state")


def test_the_state_after_a_trial_says_how_it_went_and_an_old_episode_can_still_be_logged(
    tmp_path: Path, db_url: str
) -> None:
    app = _tiny_app(tmp_path, db_url)
    with TestClient(app) as client, client.websocket_connect("/ws") as ws:
        token = _participant(app)
        ws.send_text(json.dumps({"type": "hello", "token": token}))
        first = _until(ws, "state")
        assert "ended" not in first  # not after a hello
        n, after = _play_to_the_end(ws, first)
        practice = first["episode"]
        assert after["episode"] != practice
        assert after["presses"] == 0
        info = after["ended"]
        assert info["trial"] == 0
        assert info["practice"] is True
        assert info["reached"] is True
        assert info["keys"] == n
        with app.state.runtime.db.sessions() as s:
            row = s.get(Episode, practice)
            assert row is not None
            assert row.outcome == "reached"
            assert (info["cost"], info["time"]) == (row.user_cost, row.total_time)
        assert after["scored_cost"] == 0.0  # practice does not count
        # a keydown pressed on the practice's end screen, logged after the next trial began
        late = {
            "type": "inputs",
            "episode": practice,
            "first": 0,
            "keys": [_keydown("left", "ignored", "trial_over")],
        }
        ws.send_text(json.dumps(late))
        assert _until(ws, "logged")["episode"] == practice
        m, finished = _play_to_the_end(ws, after)
        assert finished["finished"] is True
        assert finished["ended"]["practice"] is False
        with app.state.runtime.db.sessions() as s:
            scored = s.scalars(sa.select(Episode).where(Episode.practice.is_(False))).one()
        assert finished["scored_cost"] == finished["ended"]["cost"] == scored.user_cost
        assert _log(app) == [(practice, 0, 0, "ignored", "trial_over")]
    # a later socket knows the scored cost from the database
    with TestClient(app) as client, client.websocket_connect("/ws") as ws:
        ws.send_text(json.dumps({"type": "hello", "token": token}))
        again = _until(ws, "state")
        assert again["finished"] is True
        assert again["scored_cost"] == scored.user_cost
