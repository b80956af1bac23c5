"""The protocol's defects found by a client written from docs/protocol.md alone (issue 8),
and the group commit's failure paths. Each test failed against the server before it.

Through Starlette's TestClient on both backends; tests/study/test_ws_real.py covers what
only a real server and client show (uvicorn's frame cap, the 4401 a browser sees, logs).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.engine import INPUT_NAMES
from server.study.models.study import Episode, Event, Participant, Step
from tests.study.test_ws import _make_app, _participant, _stored
from tests.study.wsclient import Sock

TINY = 'extra_maps = { tiny = "S..1\\n.#..\\n...2" }\nmaps = ["tiny"]\n'


@pytest.fixture
def app(tmp_path: Path, db_url: str) -> Any:
    return _make_app(tmp_path, url=db_url)


@pytest.fixture
def client(app: Any) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


def _events(app: Any, kind: str) -> list[Event]:
    with app.state.runtime.db.sessions() as s:
        rows = s.query(Event).filter(Event.kind == kind).order_by(Event.id).all()
        s.expunge_all()
        return rows


# --- a batch that fails ----------------------------------------------------------------


def test_a_failed_batch_acknowledges_nothing_resyncs_and_loses_nothing(
    app: Any, client: TestClient
) -> None:
    token = _participant(app)
    writer = app.state.runtime.game.writer
    fail = {"n": 1}

    def broken_disk(_session: Any) -> None:
        if fail["n"]:
            fail["n"] -= 1
            raise sa.exc.OperationalError("INSERT", {}, Exception("disk I/O error"))

    with client.websocket_connect("/ws") as raw:
        ws = Sock(raw, token)
        ws.hello()
        ws.press(0, "up")
        writer.before_commit = broken_disk
        ws.key(1, "up")
        assert ws.until("step", seq=1)["seq"] == 1  # applied at once, before it is stored
        error = ws.recv()
        assert (error["type"], error["code"]) == ("error", "write_failed")
        state = ws.recv()  # what is stored, rebuilt from the database
        assert (state["type"], state["acked"], state["t"]) == ("state", 0, 1)
        assert ws.acked[ws.episode] == 0  # key 1 was never acknowledged
        ws.press(1, "up")  # the client re-sends what is not acknowledged
        ws.press(2, "rotate")
    assert [(q, INPUT_NAMES[k]) for _, q, k in _stored(app)] == [
        (0, "up"),
        (1, "up"),
        (2, "rotate"),
    ]
    assert writer.failures == 1


@pytest.mark.postgres
def test_the_writer_recovers_when_the_server_drops_its_connection(
    tmp_path: Path, postgres_url: str
) -> None:
    # The writer keeps one connection of its own. When PostgreSQL drops it (a restart,
    # here pg_terminate_backend of every session of the database), the next batch fails
    # (nothing acknowledged, a resync), and the batch after it runs on a fresh one.
    app = _make_app(tmp_path, url=postgres_url)
    with TestClient(app) as client:
        token = _participant(app)
        writer = app.state.runtime.game.writer
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.hello()
            ws.press(0, "up")  # stored and acked: the writer's connection is open
            admin = sa.create_engine(postgres_url, poolclass=sa.pool.NullPool)
            with admin.connect() as c:
                killed = c.execute(
                    sa.text(
                        "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                        "WHERE datname = current_database() AND pid <> pg_backend_pid()"
                    )
                ).scalar_one()
            admin.dispose()
            assert killed >= 1
            ws.key(1, "up")
            assert ws.until("step", seq=1)["seq"] == 1
            error = ws.recv()
            assert (error["type"], error["code"]) == ("error", "write_failed")
            state = ws.recv()
            assert (state["type"], state["acked"]) == ("state", 0)
            ws.press(1, "up")  # re-sent: stored on the writer's fresh connection
            ws.press(2, "rotate")
        assert [(q, INPUT_NAMES[k]) for _, q, k in _stored(app)] == [
            (0, "up"),
            (1, "up"),
            (2, "rotate"),
        ]
        assert writer.failures == 1


def test_a_failed_batch_of_a_trials_last_key_moves_on_once_stored(tmp_path: Path) -> None:
    app = _make_app(tmp_path, extra="max_steps = 2\n")
    with TestClient(app) as client:
        token = _participant(app)
        writer = app.state.runtime.game.writer
        fail = {"n": 1}

        def broken(_session: Any) -> None:
            if fail["n"]:
                fail["n"] -= 1
                raise sa.exc.OperationalError("COMMIT", {}, Exception("database is locked"))

        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            first = ws.hello()
            ws.press(0, "rotate")
            writer.before_commit = broken
            ws.key(1, "rotate")  # the step limit: this key ends the trial
            assert ws.until("step", seq=1)["done"]
            assert ws.recv()["code"] == "write_failed"
            state = ws.recv()
            assert (state["episode"], state["acked"]) == (first["episode"], 0)
            ws.press(1, "rotate")
            nxt = ws.until("state")
            assert nxt["trial"] == first["trial"] + 1
        with app.state.runtime.db.sessions() as s:
            ended = s.get(Episode, first["episode"])
            assert ended is not None
            assert (ended.outcome, ended.n_steps) == ("step_limit", 2)


# --- tokens and claims -----------------------------------------------------------------


def test_a_socket_whose_token_a_rejoin_retired_stores_nothing_more(
    tmp_path: Path, db_url: str
) -> None:
    app = _make_app(tmp_path, url=db_url, claim_poll_seconds=0.2)
    join = {"platform": "mturk", "worker_id": "W9", "assignment_id": "A9", "hit_id": "H"}
    with TestClient(app) as client:
        joined = client.post("/api/join", json=join).json()
        token = joined["token"]
        client.post("/api/consent", headers={"Authorization": f"Bearer {token}"})
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.hello()
            ws.press(0, "up")
            # a resume elsewhere (a recovery code, or the same browser's key): a new token
            again = client.post("/api/join", json={**join, "resume_keys": [joined["resume_key"]]})
            assert again.json()["resumed"] is True
            ws.key(1, "up")
            codes = []
            while True:
                try:
                    codes.append(ws.recv().get("code"))
                except Exception:
                    break
            assert "bad_token" in codes
        assert [q for _, q, _ in _stored(app)] == [0]
        # the old socket's close: the next hello with the old token is refused too
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.send({"type": "hello", "token": token})
            assert ws.recv()["code"] == "bad_token"
            assert ws.close_code() == 4401


def test_a_second_hello_on_a_socket_never_takes_the_claim_back(
    app: Any, client: TestClient
) -> None:
    # Two hellos on one socket racing a new tab had left both sockets closed with 4409.
    token = _participant(app)
    with client.websocket_connect("/ws") as raw_a:
        a = Sock(raw_a, token)
        a.hello()
        a.press(0, "up")
        with client.websocket_connect("/ws") as raw_b:
            b = Sock(raw_b, token)
            b.hello(last_ack=0)
            a.send({"type": "hello", "token": token, "last_ack": 0})
            assert a.close_code() == 4409
            assert b.press(1, "down")["seq"] == 1  # the new tab keeps the claim
    with app.state.runtime.db.sessions() as s:
        assert s.query(Participant).one().socket_claims == 2


# --- keys name their episode -----------------------------------------------------------


def _until_stored(app: Any, n: int, timeout: float = 5.0) -> None:
    """Wait until ``n`` steps are stored (the writer's window, a few milliseconds)."""
    deadline = time.monotonic() + timeout
    while len(_stored(app)) < n:
        assert time.monotonic() < deadline, f"fewer than {n} steps stored in {timeout} s"
        time.sleep(0.005)


def test_a_previous_trials_key_resent_into_a_new_trial_is_answered_not_stored(
    tmp_path: Path, db_url: str
) -> None:
    # The last key of trial 0 was stored but its ack lost; the reconnect's hello returns
    # trial 1, which expects seq 0 too. The re-sent key names its episode: it is answered
    # from the database (step and ack of trial 0), never stored as a step of trial 1.
    app = _make_app(tmp_path, url=db_url, extra="max_steps = 1\n")
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            first = ws.hello()
            ws.key(0, "left")
            ws.until("step", seq=0)
            _until_stored(app, 1)  # stored; the socket drops before its ack is read
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.send({"type": "hello", "token": token, "episode": first["episode"], "last_ack": -1})
            ack = ws.recv()  # the ack the drop lost, before the state of the next trial
            assert ack == {"type": "ack", "episode": first["episode"], "seq": 0}
            state = ws.until("state")
            assert (state["trial"], state["acked"]) == (first["trial"] + 1, -1)
            ws.key(0, "left", episode=first["episode"])  # the old key again
            step = ws.recv()
            assert (step["type"], step["episode"], step["done"]) == ("step", first["episode"], True)
            assert ws.recv() == {"type": "ack", "episode": first["episode"], "seq": 0}
            ws.key(1, "left", episode=first["episode"])  # never pressed in that trial
            refused = ws.recv()
            assert (refused["code"], refused["episode"]) == ("episode_over", first["episode"])
        by_episode: dict[str, list[int]] = {}
        for e, q, _ in _stored(app):
            by_episode.setdefault(e, []).append(q)
        assert by_episode == {first["episode"]: [0]}


def test_a_fresh_episode_says_nothing_is_stored(app: Any, client: TestClient) -> None:
    token = _participant(app)
    with client.websocket_connect("/ws") as raw:
        state = Sock(raw, token).hello()
    assert (state["t"], state["acked"]) == (0, -1)


# --- limits ----------------------------------------------------------------------------


def test_a_binary_frame_is_refused_with_1003(app: Any, client: TestClient) -> None:
    token = _participant(app)
    with client.websocket_connect("/ws") as raw:
        ws = Sock(raw, token)
        ws.hello()
        raw.send_bytes(b'{"type": "ping"}')
        assert ws.recv()["code"] == "binary_frame"
        assert ws.close_code() == 1003


def test_a_socket_that_never_says_hello_is_closed(tmp_path: Path) -> None:
    app = _make_app(tmp_path, hello_timeout_seconds=0.3)
    with TestClient(app) as client, client.websocket_connect("/ws") as raw:
        ws = Sock(raw, "")
        started = time.monotonic()
        assert ws.recv()["code"] == "hello_timeout"
        assert ws.close_code() == 4408
        assert time.monotonic() - started < 5


def test_a_hello_answered_after_the_hello_deadline_keeps_its_socket(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The deadline is for sending a hello, not for the server's answer: under load the
    # hello's unit of work queued for seconds, the socket was closed with 4408 just as
    # it was answered, and the page reconnected (another hello) into the same queue.
    from server.study.game import Game

    app = _make_app(tmp_path, hello_timeout_seconds=0.3)
    real = Game.hello

    def slow_hello(self: Game, *args: Any) -> Any:
        time.sleep(0.8)  # the hello's unit of work waits for the database
        return real(self, *args)

    monkeypatch.setattr(Game, "hello", slow_hello)
    with TestClient(app) as client, client.websocket_connect("/ws") as raw:
        ws = Sock(raw, _participant(app))
        state = ws.hello()
        assert state["t"] == 0
        time.sleep(0.5)  # past the hello deadline again: now only the idle one counts
        ws.press(0, "up")


def test_a_silent_socket_is_closed_and_a_chatty_one_is_not(tmp_path: Path) -> None:
    app = _make_app(tmp_path, idle_timeout_seconds=0.5)
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.hello()
            for _ in range(4):  # a heartbeat keeps it open past the idle limit
                time.sleep(0.25)
                ws.send({"type": "ping", "nonce": 1})
                assert ws.recv() == {"type": "pong", "nonce": 1}
            assert ws.close_code() == 4408


def test_sockets_of_one_participant_are_capped(tmp_path: Path) -> None:
    app = _make_app(tmp_path, max_sockets_per_participant=1)
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as raw_a, client.websocket_connect("/ws") as raw_b:
            Sock(raw_a, token).hello()
            b = Sock(raw_b, token)
            b.send({"type": "hello", "token": token})
            assert b.recv()["code"] == "too_many_sockets"
            assert b.close_code() == 4429


def test_events_are_size_capped_and_rate_limited(tmp_path: Path) -> None:
    app = _make_app(tmp_path, max_events_per_minute=3, max_event_bytes=50)
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.hello()
            ws.send({"type": "event", "kind": "focus", "data": {"text": "x" * 100}})
            assert ws.recv()["code"] == "bad_field"
            for _ in range(5):
                ws.send({"type": "event", "kind": "blur", "data": {}})
            ws.send({"type": "ping", "nonce": "end"})
            codes = [ws.recv() for _ in range(3)]
            assert [c.get("code") for c in codes] == ["rate_limited", "rate_limited", None]
            ws.press(0, "up")  # the next batch stores the events that passed
        assert len(_events(app, "blur")) == 3
        assert _events(app, "focus") == []


def test_frames_past_the_sockets_budget_are_dropped(tmp_path: Path) -> None:
    app = _make_app(tmp_path, max_frames_per_second=5.0)
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.hello()
            for i in range(30):
                ws.send({"type": "ping", "nonce": i})
            answers = [ws.recv() for _ in range(30)]
            limited = [a for a in answers if a.get("code") == "rate_limited"]
            assert 10 <= len(limited) <= 25, answers
            time.sleep(1.0)
            ws.send({"type": "ping", "nonce": "later"})
            assert ws.recv() == {"type": "pong", "nonce": "later"}


# --- an episode that no longer replays -------------------------------------------------


def test_an_unreplayable_episode_is_ended_and_the_participant_moves_on(
    app: Any, client: TestClient
) -> None:
    token = _participant(app)
    with client.websocket_connect("/ws") as raw:
        ws = Sock(raw, token)
        first = ws.hello()
        ws.press(0, "up")
        ws.press(1, "rotate")
    with app.state.runtime.db.sessions() as s:  # as if the engine or the map had changed since
        s.execute(sa.update(Step).where(Step.episode_id == first["episode"]).values(state_after=0))
        s.commit()
    with client.websocket_connect("/ws") as raw:
        ws = Sock(raw, token)
        ws.send({"type": "hello", "token": token, "episode": first["episode"], "last_ack": 1})
        frames = [ws.recv(), ws.recv()]
        error = next(f for f in frames if f["type"] == "error")
        assert (error["code"], error["episode"]) == ("unreplayable", first["episode"])
        state = ws.until("state")
        assert state["trial"] == first["trial"] + 1  # the next trial, not a 1011 loop
        ws.press(0, "up")
    with app.state.runtime.db.sessions() as s:
        ended = s.get(Episode, first["episode"])
        assert ended is not None
        assert (ended.outcome, ended.n_steps) == ("unreplayable", 2)
    assert len(_events(app, "unreplayable")) == 1


def test_a_row_stored_already_fails_its_socket_only(tmp_path: Path, db_url: str) -> None:
    # The fast insert (the driver's executemany) finds a conflict by its row count; the
    # batch is rolled back and stored again through the slow path, which tells which
    # socket ran behind the database: that one is rebuilt, the others are acknowledged.
    app = _make_app(tmp_path, url=db_url, write_batch_ms=300.0)
    with TestClient(app) as client:
        ta, tb = _participant(app, "WA"), _participant(app, "WB")
        with client.websocket_connect("/ws") as raw_a, client.websocket_connect("/ws") as raw_b:
            a, b = Sock(raw_a, ta), Sock(raw_b, tb)
            a.hello()
            a.press(0, "up")
            b.hello()
            game = app.state.runtime.game
            conn = next(c for c in game.sockets._live.values() if c.episode.id == a.episode)
            mv = app.state.runtime.engines.versions_read[
                (conn.episode.study_id, conn.episode.model_version)
            ]
            # as if this socket had missed that key 0 is stored
            conn.live, conn.records, conn.expected = (
                app.state.runtime.engines.live(conn.episode, mv),
                {},
                0,
            )
            a.key(0, "up")
            b.key(0, "up")
            assert b.until("ack")["seq"] == 0  # the other socket's key: stored, acknowledged
            assert a.until("step", seq=0)["seq"] == 0
            assert a.recv()["code"] == "write_failed"
            assert a.until("state")["acked"] == 0
        by_episode: dict[str, list[int]] = {}
        for e, q, _ in _stored(app):
            by_episode.setdefault(e, []).append(q)
        assert sorted(by_episode.values()) == [[0], [0]]
