"""The game's websocket through TestClient (docs/protocol.md): nothing lost, nothing doubled."""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.app import create_app
from server.config import Settings
from server.db import upgrade
from server.engine import INPUT_NAMES, make_user
from server.engine.users import Observation
from server.study import identity
from server.study.models.study import Episode, Event, Participant, Step
from server.study.service import advance, allocate
from tests.study.wsclient import Sock

STUDY = """
id = "ws-test"
name = "websocket test"
maps = ["open"]
conditions = ["timeopt"]
trials_per_participant = 2
practice_trials = 1
"""


def _make_app(
    tmp_path: Path,
    min_key_interval_ms: int = 0,
    url: str | None = None,
    extra: str = "",
    **settings_kw: Any,
) -> Any:
    url = url or f"sqlite:///{tmp_path / 'ws.db'}"
    upgrade(url)
    (tmp_path / "study.toml").write_text(STUDY + extra)
    settings = Settings(
        env="test",
        database_url=url,
        study_file=tmp_path / "study.toml",
        min_key_interval_ms=min_key_interval_ms,
        secret_key="x" * 40,
        # the tests press keys flat out: above the frame budget a page needs
        **{"max_frames_per_second": 1000.0, **settings_kw},
    )
    return create_app(settings)


@pytest.fixture
def app(tmp_path: Path, db_url: str) -> Any:
    """The app on each backend (SQLite file, PostgreSQL; see conftest.py)."""
    return _make_app(tmp_path, url=db_url)


@pytest.fixture
def sqlite_app(tmp_path: Path) -> Any:
    return _make_app(tmp_path)


@pytest.fixture
def client(app: Any) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


def _participant(app: Any, worker: str = "W1") -> str:
    with app.state.runtime.db.sessions() as s:
        alloc = allocate(
            s,
            app.state.runtime.study,
            platform="mturk",
            worker_id=worker,
            assignment_id=f"A-{worker}",
            hit_id="H",
            external_session_id=None,
            secret=app.state.runtime.settings.secret_key,
        )
        advance(s, alloc.participant, "consented")
        s.commit()
        return alloc.token


def _recv(ws: Any) -> dict[str, Any]:
    return json.loads(ws.receive_text())


def _until(ws: Any, kind: str) -> dict[str, Any]:
    while True:
        frame = _recv(ws)
        if frame["type"] == kind:
            return frame


class Player:
    """A boltzmann user playing from the frames it receives, as the bots will."""

    def __init__(self, app: Any, seed: int) -> None:
        self.app = app
        self.rng = np.random.default_rng(seed)
        self.user = make_user("boltzmann", beta=5.0)
        self.state: dict[str, Any] | None = None

    def begin(self, state: dict[str, Any]) -> None:
        self.state = state
        self.world = self.app.state.runtime.engines.world(state["map"]["name"])
        self.user.begin_trial(self.world, state["goal"])
        self.x, self.y, self.mode = state["x"], state["y"], "HV".index(state["mode"])
        self.switched = False

    def key(self) -> str:
        s = self.world.state(self.x, self.y, self.mode)
        obs = Observation(s, self.x, self.y, self.mode, self.switched, -1, 0)
        return INPUT_NAMES[self.user.act(obs, self.rng)]

    def saw(self, step: dict[str, Any]) -> None:
        self.x, self.y, self.mode = step["x"], step["y"], "HV".index(step["mode"])
        self.switched = step["action"] == "switch"


def _stored(app: Any) -> list[tuple[str, int, int]]:
    with app.state.runtime.db.sessions() as s:
        rows = s.query(Step.episode_id, Step.seq, Step.key).order_by(Step.id).all()
    return [(e, q, k) for e, q, k in rows]


def test_a_whole_session_with_a_dropped_connection_loses_and_doubles_nothing(
    app: Any, client: TestClient
) -> None:
    token = _participant(app)
    player = Player(app, seed=3)
    sent: dict[tuple[str, int], str] = {}  # (episode, seq) -> key
    acked: dict[str, int] = {}
    drops = n_sent = 0  # participant ids (so goals) are random: count keys globally
    finished = False
    while not finished:
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.acked = acked
            episode_id = player.state["episode"] if player.state else None
            state = ws.hello(episode=episode_id, last_ack=acked.get(episode_id or "", -1))
            while True:
                if state.get("finished"):
                    finished = True
                    break
                player.begin(state)
                ep = state["episode"]
                assert state["acked"] == state["t"] - 1  # what is stored, after a hello
                seq = state["acked"] + 1
                # re-send what was sent and not acknowledged (the client keeps it)
                while (ep, seq) in sent:
                    player.saw(ws.press(seq, sent[(ep, seq)]))
                    seq += 1
                done = False
                while not done:
                    key = player.key()
                    sent[(ep, seq)] = key
                    ws.key(seq, key, client_ms=seq * 100.0)
                    n_sent += 1
                    if drops < 3 and n_sent == 4 + 3 * drops:  # drop before the answer
                        drops += 1
                        break
                    step = ws.until("step", seq=seq)
                    while acked.get(ep, -1) < seq:
                        ws.recv()
                    player.saw(step)
                    done = step["done"]
                    seq += 1
                if not done:
                    break  # the socket closes; reconnect
                state = ws.until("state")
    assert drops == 3
    stored = _stored(app)
    assert len(stored) == len(set((e, q) for e, q, _ in stored))  # none doubled
    assert {(e, q): INPUT_NAMES[k] for e, q, k in stored} == sent  # none lost, none changed
    with app.state.runtime.db.sessions() as s:
        episodes = s.query(Episode).order_by(Episode.trial_index).all()
        kinds = [k for (k,) in s.query(Event.kind).all()]
    assert [e.outcome for e in episodes] == ["reached"] * 3
    assert episodes[0].practice
    assert sum(e.n_steps for e in episodes) == len(stored)
    assert "reconnect" in kinds
    assert "disconnect" in kinds
    # q_keep / q_switch are NULL where nothing was compared: the practice round (direct)
    # and each trial's last key (it reached the goal); set on every other timeopt key.
    with app.state.runtime.db.sessions() as s:
        rows = s.query(Episode.practice, Episode.n_steps, Step.seq, Step.q_keep, Step.q_switch)
        rows = rows.join(Step, Step.episode_id == Episode.id).all()
    for practice, n_steps, seq, q_keep, q_switch in rows:
        compared = not practice and seq < n_steps - 1
        assert (q_keep is not None, q_switch is not None) == (compared, compared)


def test_a_reconnect_resumes_at_the_same_state(app: Any, client: TestClient) -> None:
    token = _participant(app)
    with client.websocket_connect("/ws") as raw:
        ws = Sock(raw, token)
        first = ws.hello(episode=None)
        assert first["acked"] == -1  # a fresh episode: nothing stored
        for seq, key in enumerate(["up", "up", "rotate"]):
            last = ws.press(seq, key)
    with client.websocket_connect("/ws") as raw:
        ws = Sock(raw, token)
        again = ws.hello(episode=first["episode"], last_ack=2)
    assert again["episode"] == first["episode"]
    assert again["acked"] == 2  # the state says what is stored: no ping barrier needed
    assert (again["x"], again["y"], again["mode"], again["t"]) == (
        last["x"],
        last["y"],
        last["mode"],
        3,
    )


@pytest.mark.parametrize(
    ("frame", "code"),
    [
        ("not json", "bad_json"),
        ("[1, 2]", "bad_json"),
        ('{"type": "dance"}', "unknown_type"),
        ('{"type": "key", "episode": "E", "seq": "0", "key": "up"}', "bad_field"),
        ('{"type": "key", "episode": "E", "seq": 0, "key": "jump"}', "bad_field"),
        ('{"type": "key", "episode": "E", "seq": true, "key": "up"}', "bad_field"),
        ('{"type": "key", "episode": "E", "seq": 0.0, "key": "up"}', "bad_field"),
        ('{"type": "key", "seq": 0, "key": "up"}', "bad_field"),  # no episode
        ('{"type": "key", "episode": "E", "seq": 5, "key": "up"}', "seq_gap"),
        ('{"type": "key", "episode": "nope", "seq": 0, "key": "up"}', "unknown_episode"),
        ('{"type": "event", "kind": "explode"}', "bad_field"),
        ('{"type": "event", "kind": "focus", "data": [1]}', "bad_field"),
        # defects found by a client written from the docs alone (issue 8): each crashed
        # the socket (1011), the insert, or stored non-standard JSON
        ('{"type": "event", "kind": "focus", "data": ' + "[" * 1000 + "]" * 1000 + "}", "bad_json"),
        (
            '{"type": "key", "episode": "E", "seq": 0, "key": "up", "client_ms": '
            + "9" * 400
            + "}",
            "bad_json",
        ),
        ('{"type": "key", "episode": "E", "seq": 0, "key": "up", "client_ms": NaN}', "bad_json"),
        ('{"type": "key", "episode": "E", "seq": 0, "key": "up", "client_ms": 1e999}', "bad_json"),
        ('{"type": "event", "kind": "focus", "data": {"x": NaN}}', "bad_json"),
        ('{"type": "event", "kind": "focus", "data": {"x": Infinity}}', "bad_json"),
        ('{"type": "event", "kind": "focus", "data": {"x": -Infinity}}', "bad_json"),
    ],
)
def test_bad_frames_get_an_error_frame_and_change_nothing(
    app: Any, client: TestClient, frame: str, code: str
) -> None:
    token = _participant(app)
    with client.websocket_connect("/ws") as raw:
        ws = Sock(raw, token)
        ws.hello()
        ws.send(frame.replace('"E"', json.dumps(ws.episode)))
        err = ws.recv()
        assert err["type"] == "error"
        assert err["code"] == code
        assert err["message"]
        # the session goes on
        ws.press(0, "up")
    assert [q for _, q, _ in _stored(app)] == [0]
    assert "focus" not in _kinds(app)  # no refused event was stored


def test_keys_before_hello_faster_than_a_human_and_oversized_frames(tmp_path: Path) -> None:
    app = _make_app(tmp_path, min_key_interval_ms=10_000)
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.send({"type": "key", "episode": "E", "seq": 0, "key": "up"})
            assert ws.recv()["code"] == "hello_first"
            ws.send({"type": "event", "kind": "focus"})
            assert ws.recv()["code"] == "hello_first"
            ws.hello()
            ws.press(0, "up")
            ws.key(1, "up")
            assert ws.recv()["code"] == "too_fast"
            ws.send("x" * 5000)
            error = ws.recv()  # the documented error frame, then the close
            assert (error["type"], error["code"]) == ("error", "too_large")
            assert ws.close_code() == 1009
    assert [q for _, q, _ in _stored(app)] == [0]


def test_a_bad_token_is_refused_and_one_participant_cannot_touch_another(
    app: Any, client: TestClient
) -> None:
    with client.websocket_connect("/ws") as raw:
        ws = Sock(raw, "bogus")
        ws.send({"type": "hello", "token": "bogus"})
        error = ws.recv()  # accepted first, so a browser sees the 4401 (not an HTTP 403)
        assert (error["type"], error["code"]) == ("error", "bad_token")
        assert ws.close_code() == 4401
    a, b = _participant(app, "WA"), _participant(app, "WB")
    with client.websocket_connect("/ws") as raw:
        ep_a = Sock(raw, a).hello()["episode"]
    with client.websocket_connect("/ws") as raw:
        # B names A's episode: B still gets only its own, and cannot key into A's
        ws = Sock(raw, b)
        assert ws.hello(episode=ep_a)["episode"] != ep_a
        ws.key(0, "up", episode=ep_a)
        assert ws.recv()["code"] == "unknown_episode"
    assert _stored(app) == []


_values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-5, 10**12),
    st.floats(),
    st.text(max_size=20),
    st.lists(st.integers(), max_size=3),
)
_frames = st.one_of(
    st.text(max_size=60),
    st.dictionaries(
        st.sampled_from(
            [
                "type",
                "seq",
                "key",
                "kind",
                "data",
                "last_ack",
                "reload",
                "client_ms",
                "nonce",
                "episode",
            ]
        ),
        _values,
        max_size=5,
    ).map(json.dumps),
    st.fixed_dictionaries(
        {
            "type": st.sampled_from(["key", "event", "hello", "ping", "x"]),
            "episode": st.one_of(_values, st.just("EP")),
            "seq": _values,
            "key": st.one_of(_values, st.sampled_from(list(INPUT_NAMES))),
        }
    ).map(json.dumps),
)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(frames=st.lists(_frames, min_size=1, max_size=6))
def test_random_frames_never_break_the_session(sqlite_app: Any, frames: list[str]) -> None:
    """Whatever arrives, the server answers with documented frames and keeps the session:
    afterwards the next key is applied and acknowledged, and only real keys are stored."""
    app = sqlite_app
    with TestClient(app) as client:
        token = _participant(app, worker=f"H{next(_workers)}")
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.hello()
            for frame in frames:
                ws.send(frame.replace('"EP"', json.dumps(ws.episode)))
            ws.send({"type": "ping", "nonce": "end"})
            seen = []
            while True:
                f = ws.recv()
                seen.append(f)
                if f == {"type": "pong", "nonce": "end"}:
                    break
            assert {f["type"] for f in seen} <= {"error", "step", "ack", "state", "pong"}
            assert all(f["code"] in ERROR_CODES for f in seen if f["type"] == "error")
            time.sleep(0.05)  # let the writer store the keys it acknowledges after the pong
            stored = [q for (q,) in _seqs(app, token)]
            nxt = len(stored)
            ws.press(nxt, "rotate")
        assert [q for (q,) in _seqs(app, token)] == list(range(nxt + 1))


_workers = itertools.count()
ERROR_CODES = {
    "bad_json",
    "unknown_type",
    "bad_field",
    "seq_gap",
    "seq_repeat",
    "too_fast",
    "episode_over",
    "unknown_episode",
    "hello_first",
    "not_playing",
    "bad_token",
}


def _seqs(app: Any, token: str) -> list[tuple[int]]:
    from server.study.tokens import verify

    pid = verify(token, app.state.runtime.settings.secret_key)
    with app.state.runtime.db.sessions() as s:
        return [
            (q,)
            for (q,) in s.query(Step.seq)
            .join(Episode, Episode.id == Step.episode_id)
            .filter(Episode.participant_id == pid)
            .order_by(Step.seq)
            .all()
        ]


# --- one live socket per participant (close 4409) ----------------------------------------


def _kinds(app: Any) -> list[str]:
    with app.state.runtime.db.sessions() as s:
        return [k for (k,) in s.query(Event.kind).order_by(Event.id).all()]


def test_a_newer_socket_closes_the_older_one_with_4409(app: Any, client: TestClient) -> None:
    token = _participant(app)
    with client.websocket_connect("/ws") as raw_old:
        old = Sock(raw_old, token)
        first = old.hello()
        old.press(0, "up")
        with client.websocket_connect("/ws") as raw_new:
            new = Sock(raw_new, token)
            again = new.hello(last_ack=0)
            assert again["episode"] == first["episode"]
            assert again["t"] == 1
            assert old.close_code() == 4409  # closed at once, in this process
            new.press(1, "up")
    assert [q for _, q, _ in _stored(app)] == [0, 1]
    assert "superseded" in _kinds(app)


def _two_apps(tmp_path: Path, db_url: str, **kw: Any) -> tuple[Any, Any]:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    return _make_app(tmp_path / "a", url=db_url, **kw), _make_app(tmp_path / "b", url=db_url, **kw)


def test_a_socket_superseded_from_another_process_stores_nothing_more(
    tmp_path: Path, db_url: str
) -> None:
    # Two app processes on one database: the older socket's next key is applied in
    # memory (its step may come back) but the batch that would store it finds the claim
    # gone: not stored, never acknowledged, and the socket closes with 4409.
    app_a, app_b = _two_apps(tmp_path, db_url, claim_poll_seconds=60.0)
    with TestClient(app_a) as client_a, TestClient(app_b) as client_b:
        token = _participant(app_a)
        with client_a.websocket_connect("/ws") as raw_old:
            old = Sock(raw_old, token)
            first = old.hello()
            old.press(0, "up")
            with client_b.websocket_connect("/ws") as raw_new:
                new = Sock(raw_new, token)
                again = new.hello(last_ack=0)
                assert (again["episode"], again["t"]) == (first["episode"], 1)
                old.key(1, "down")
                assert old.close_code() == 4409
                assert old.acked[first["episode"]] == 0  # key 1 was never acknowledged
                step = new.press(1, "up")
                assert step["seq"] == 1
        assert [(q, INPUT_NAMES[k]) for _, q, k in _stored(app_a)] == [(0, "up"), (1, "up")]


def test_a_supersession_in_another_process_is_pushed_without_a_key(
    tmp_path: Path, db_url: str
) -> None:
    # The older socket sends nothing: it is told by the claim watch (the poll, and on
    # PostgreSQL a NOTIFY) instead of at its next key.
    app_a, app_b = _two_apps(tmp_path, db_url, claim_poll_seconds=0.2)
    with TestClient(app_a) as client_a, TestClient(app_b) as client_b:
        token = _participant(app_a)
        with client_a.websocket_connect("/ws") as raw_old:
            old = Sock(raw_old, token)
            old.hello()
            old.press(0, "up")
            with client_b.websocket_connect("/ws") as raw_new:
                Sock(raw_new, token).hello(last_ack=0)
                started = time.monotonic()
                assert old.close_code() == 4409
                assert time.monotonic() - started < 5.0
        # stored with the writer's next batch, while the app (and its engine) runs
        deadline = time.monotonic() + 5
        while "superseded" not in _kinds(app_a) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert "superseded" in _kinds(app_a)


# --- refresh policies -------------------------------------------------------------------


def _episodes(app: Any) -> list[Episode]:
    with app.state.runtime.db.sessions() as s:
        rows = s.query(Episode).order_by(Episode.trial_index, Episode.attempt).all()
        s.expunge_all()
        return rows


def test_restart_trial_keeps_the_attempt_and_starts_the_trial_again(
    tmp_path: Path, db_url: str
) -> None:
    app = _make_app(tmp_path, url=db_url, extra='refresh_policy = "restart_trial"\n')
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            first = ws.hello(reload=True)  # a fresh page with nothing played: no restart
            for seq in range(3):
                ws.press(seq, ["up", "up", "rotate"][seq])
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            dropped = ws.hello(last_ack=2)  # a dropped connection resumes
            assert (dropped["episode"], dropped["t"]) == (first["episode"], 3)
            ws.press(3, "up")
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            again = ws.hello(last_ack=3, reload=True)  # a page reload restarts
            assert again["episode"] != first["episode"]
            assert (again["trial"], again["t"], again["acked"]) == (first["trial"], 0, -1)
            assert (again["x"], again["y"], again["mode"]) == (
                first["x"],
                first["y"],
                first["mode"],
            )
            assert again["goal"] == first["goal"]
            ws.press(0, "up")  # the new attempt numbers its keys from 0
        old, new, *_ = _episodes(app)
        assert (old.trial_index, old.attempt, old.outcome, old.n_steps) == (0, 0, "restarted", 4)
        assert old.ended_at is not None
        assert (new.trial_index, new.attempt, new.outcome) == (0, 1, "running")
        assert (new.goal, new.map_name, new.condition) == (old.goal, old.map_name, old.condition)
        by_episode: dict[str, list[int]] = {}
        for e, q, _ in _stored(app):
            by_episode.setdefault(e, []).append(q)
        assert by_episode == {old.id: [0, 1, 2, 3], new.id: [0]}
        assert "restart" in _kinds(app)


def test_exclude_restarts_practice_and_ends_the_part_on_a_scored_trial(
    tmp_path: Path, db_url: str
) -> None:
    app = _make_app(tmp_path, url=db_url, extra='refresh_policy = "exclude"\n')
    with TestClient(app) as client:
        token = _participant(app)
        player = Player(app, seed=5)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            practice = ws.hello()
            ws.press(0, "up")
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            state = ws.hello(last_ack=0, reload=True)  # practice: restarted, not excluded
            assert state["practice"]
            assert state["t"] == 0
            assert state["episode"] != practice["episode"]
            seq = 0
            while state["practice"]:  # play the practice round to the end
                player.begin(state)
                done = False
                while not done:
                    step = ws.press(seq, player.key())
                    player.saw(step)
                    done, seq = step["done"], seq + 1
                state = ws.until("state")
            scored = state
            ws.press(0, "up")
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            ws.send({"type": "hello", "token": token, "last_ack": 0, "reload": True})
            error = ws.recv()
            assert error["type"] == "error"
            assert error["code"] == "excluded"
            assert "reloaded" in error["message"]
            assert ws.close_code() == 4403
        with client.websocket_connect("/ws") as raw:  # nothing left to play
            ws = Sock(raw, token)
            ws.send({"type": "hello", "token": token})
            assert ws.recv()["code"] == "not_playing"
        outcomes = [(e.trial_index, e.attempt, e.outcome) for e in _episodes(app)]
        assert outcomes == [(0, 0, "restarted"), (0, 1, "reached"), (1, 0, "excluded")]
        with app.state.runtime.db.sessions() as s:
            participant = s.query(Participant).one()
            assert participant.status == "abandoned"
            assert participant.live_socket is None
        assert scored["trial"] == 1
        assert "exclude" in _kinds(app)
        join = {"platform": "mturk", "worker_id": "W1", "assignment_id": "A-W1", "hit_id": "H"}
        # the same browser (its key, set here as a recovery code would): refused for good
        with app.state.runtime.db.sessions() as s:
            p = s.query(Participant).one()
            p.resume_hash = identity.key_hash("k" * 43)
            s.commit()
        response = client.post("/api/join", json={**join, "resume_keys": ["k" * 43]})
        assert response.status_code == 403
        assert "abandoned" in response.json()["detail"]
        assert client.post("/api/join", json=join).status_code == 409  # no proof: nothing


def test_a_reload_flag_that_is_not_a_boolean_is_refused(app: Any, client: TestClient) -> None:
    token = _participant(app)
    with client.websocket_connect("/ws") as raw:
        ws = Sock(raw, token)
        ws.send({"type": "hello", "token": token, "last_ack": -1, "reload": "yes"})
        error = ws.recv()
        assert (error["code"], "reload" in error["message"]) == ("bad_field", True)
        ws.hello()


def _slow_batches(app: Any, seconds: float, when: dict[str, bool]) -> None:
    """Make the app's writer hold each batch's transaction open for ``seconds`` while
    ``when["on"]`` (after the fencing check, which locked the participants)."""

    def hold(_session: Any) -> None:
        if when["on"]:
            when["on"] = False
            time.sleep(seconds)

    app.state.runtime.game.writer.before_commit = hold


def test_a_trial_ending_while_a_newer_tab_claims_does_not_take_the_claim_back(
    tmp_path: Path, db_url: str
) -> None:
    # Socket A's last key of a trial is being stored (slowly) when tab B says hello: B
    # waits for the row lock, claims after A's commit and closes A. A's move to the next
    # trial must then find the claim gone, not write it back (which had left both tabs
    # closed with 4409).
    app = _make_app(tmp_path, url=db_url, extra="max_steps = 1\n")
    with TestClient(app) as client:
        token = _participant(app)
        slow = {"on": False}
        _slow_batches(app, 0.5, slow)
        with client.websocket_connect("/ws") as raw_a:
            a = Sock(raw_a, token)
            a.hello()
            slow["on"] = True
            a.key(0, "up")
            time.sleep(0.2)  # A's batch holds the participant's row
            with client.websocket_connect("/ws") as raw_b:
                b = Sock(raw_b, token)
                state = b.hello()
                assert a.close_code() == 4409
                assert state["trial"] == 1  # A's last key was stored; B goes on from there
                step = b.press(0, "up")  # B holds the claim: its key is stored
                assert step["seq"] == 0
        with app.state.runtime.db.sessions() as s:
            participant = s.query(Participant).one()
            assert participant.socket_claims == 2
        assert _kinds(app).count("superseded") == 1


def test_a_key_waiting_while_a_newer_socket_claims_logs_one_supersession(
    app: Any, client: TestClient
) -> None:
    token = _participant(app)
    with client.websocket_connect("/ws") as raw_a:
        a = Sock(raw_a, token)
        a.hello()
        a.press(0, "up")
        with client.websocket_connect("/ws") as raw_b:
            b = Sock(raw_b, token)
            b.hello(last_ack=0)
            a.key(1, "up")  # too late: the claim is B's
            assert a.close_code() == 4409
            b.press(1, "down")
    assert [(q, INPUT_NAMES[k]) for _, q, k in _stored(app)] == [(0, "up"), (1, "down")]
    assert _kinds(app).count("superseded") == 1


def test_an_excluded_participants_other_tab_is_told_so(tmp_path: Path) -> None:
    app = _make_app(tmp_path, extra='refresh_policy = "exclude"\nmax_steps = 2\n')
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as raw_old:
            old = Sock(raw_old, token)
            assert old.hello()["practice"]
            old.press(0, "rotate")
            old.press(1, "rotate")  # the practice round ends at the step limit
            assert not old.until("state")["practice"]
            old.press(0, "rotate")  # a key into the scored trial
            with client.websocket_connect("/ws") as raw_new:
                new = Sock(raw_new, token)
                new.send({"type": "hello", "token": token, "last_ack": 0, "reload": True})
                assert new.recv()["code"] == "excluded"
                assert new.close_code() == 4403
                error = old.recv()
                assert (error["type"], error["code"]) == ("error", "excluded")
                assert old.close_code() == 4403
