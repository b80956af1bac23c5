"""A participant's UnseenRate on the live server (docs/users.md, "Timing"): each trial's
LiveEpisode goes on from the rate of the participant's earlier trials, as the simulator's
participants do, whether the episode is opened in memory at the end of the trial before
or rebuilt from the database (a reconnect, another process); and the rate read back from
the stored keys is exactly the one an unbounded replay of every earlier key gives."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from server.engine.screen import PAGE, UnseenRate, observe_key
from server.engine.world import KEEP, SWITCH
from server.study import play
from server.study.config import StudyConfig, demo_study
from server.study.models.study import Episode, Participant, Step
from server.study.play import participant_rate, rebuild, stored_timing
from server.study.repository import Repository
from tests.study.test_ws import Player, _make_app, _participant
from tests.study.wsclient import Sock

T0 = 1_734_393_600_000.0  # a Date.now() of the page
REACTION = 250.0  # the study's reaction_ms (the default)


def _rate_state(rate: UnseenRate) -> tuple[list[bool], list[float]]:
    """What a rate holds: its recent decision keys and their intervals."""
    return list(rate._recent), list(rate._intervals)


@dataclass
class Sent:
    """The keys the test sent in one trial, with the display facts it gave them, and
    what each step did (whether it switched)."""

    keys: list[str] = field(default_factory=list)
    press: list[float] = field(default_factory=list)
    shown: list[float] = field(default_factory=list)
    switched: list[bool] = field(default_factory=list)


def _expected(trials: list[Sent]) -> UnseenRate:
    """The rate of these trials' keys, by the rule of docs/users.md ("Timing") written
    out here, not through the code under test: a key different from the one before it
    in its trial is a decision; unseen if pressed less than the reaction time after the
    step before came into view (a switch's turn: 550 ms before its drawing ended); the
    interval since the key before's press."""
    rate = UnseenRate()
    for t in trials:
        for i, key in enumerate(t.keys):
            if i and key == t.keys[i - 1]:
                continue
            view = t.shown[i] - (PAGE.switch_ms if i and t.switched[i - 1] else 0.0)
            gap = t.press[i] - t.press[i - 1] if i else None
            rate.observe(t.press[i] < view + REACTION, gap)
    return rate


def _facts(trial: int, seq: int) -> tuple[float, float]:
    """(press, shown_ms) of key ``seq``: presses 150 to 450 ms apart; every other key
    pressed 100 ms after the step before was drawn (too soon to have taken it in), the
    others 400 ms after."""
    press = T0 + 1e6 * trial + sum(150.0 + 100.0 * (q % 4) for q in range(seq))
    return press, press - (100.0 if seq % 2 else 400.0)


def _conn(app: Any) -> Any:
    """The server's one connection of the test's participant."""
    (conn,) = app.state.runtime.game.sockets._live.values()
    return conn


def _play(ws: Sock, player: Player, sent: Sent, trial: int, state: dict[str, Any], n: int) -> bool:
    """Press up to ``n`` more keys of the trial ``state`` shows (from its ``t``), with
    display facts; True once the trial is over."""
    for _ in range(n):
        seq = len(sent.keys)
        press, shown = _facts(trial, seq)
        key = player.key()
        facts = {"client_ms": press, "shown_ms": shown, "queued": 0}
        if seq:
            facts["rtt_ms"] = 120.0
        ws.key(seq, key, episode=state["episode"], **facts)
        step = ws.until("step", seq=seq)
        player.saw(step)
        sent.keys.append(key)
        sent.press.append(press)
        sent.shown.append(shown)
        sent.switched.append(step["action"] == "switch")
        if step["done"]:
            return True
    return False


def test_each_trial_goes_on_from_the_rate_of_the_trials_before_and_a_rebuild_reads_it_back(
    tmp_path: Path, db_url: str
) -> None:
    # a practice trial (direct) and two timeopt trials, typed_ahead = "price" (default)
    app = _make_app(tmp_path, url=db_url)
    trials: list[Sent] = []
    with TestClient(app) as client:
        token = _participant(app)
        player = Player(app, seed=5)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            state = ws.hello()
            assert state["trial"] == 0
            player.begin(state)
            # a fresh participant starts from the prior
            assert _rate_state(_conn(app).live.unseen_rate) == ([], [])
            trials.append(Sent())
            while not _play(ws, player, trials[0], 0, state, 200):
                pass
            state = ws.until("state")
            assert state["trial"] == 1
            player.begin(state)
            # the next trial's LiveEpisode holds every decision key of the first
            live = _conn(app).live
            first = _expected(trials)
            assert _rate_state(live.unseen_rate) == _rate_state(first)
            assert 0 < len(first._recent)
            assert sum(first._recent) > 0
            assert first._intervals
            assert live.unseen_rate.p == first.p != UnseenRate().p
            trials.append(Sent())
            assert not _play(ws, player, trials[1], 1, state, 3)
            while ws.acked.get(state["episode"], -1) < 2:
                ws.recv()  # stored: the reconnect replays all three
            in_memory = _rate_state(_conn(app).live.unseen_rate)
            actions = dict(_conn(app).records)
        # a reconnect rebuilds the episode from the database: the same rate, the same
        # decisions for every stored key
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            state = ws.hello(episode=state["episode"], last_ack=2)
            assert (state["trial"], state["t"]) == (1, 3)
            live = _conn(app).live
            assert _rate_state(live.unseen_rate) == in_memory
            assert {q: r.action for q, r in _conn(app).records.items()} == {
                q: r.action for q, r in actions.items()
            }
            while not _play(ws, player, trials[1], 1, state, 200):
                pass
            state = ws.until("state")
            assert state["trial"] == 2
            # trial 2 opened in memory: the rate of trials 0 and 1, as the database says
            third = _rate_state(_conn(app).live.unseen_rate)
            assert third == _rate_state(_expected(trials))
        with app.state.runtime.db.sessions() as s:
            episodes = {e.trial_index: e for e in s.scalars(sa.select(Episode))}
            assert _rate_state(participant_rate(s, episodes[0])) == ([], [])
            assert _rate_state(participant_rate(s, episodes[1])) == _rate_state(first)
            assert _rate_state(participant_rate(s, episodes[2])) == third
            # rebuilt twice (two processes): the same rate and the same decisions
            cache = app.state.runtime.engines
            one, rec_one = rebuild(s, episodes[1], cache)
            two, rec_two = rebuild(s, episodes[1], cache)
            assert _rate_state(one.unseen_rate) == _rate_state(two.unseen_rate)
            assert {q: (r.action, r.q) for q, r in rec_one.items()} == {
                q: (r.action, r.q) for q, r in rec_two.items()
            }


# --- the bounded read, against an unbounded replay -------------------------------------


def _replay_all(session: Session, episode: Episode) -> UnseenRate:
    """Every earlier key of the participant told to a rate, one by one, in trial order
    (no bound on what is read)."""
    rate = UnseenRate()
    earlier = [
        e
        for e in Repository(session).list_episodes(episode.participant_id)
        if (e.trial_index, e.attempt) < (episode.trial_index, episode.attempt)
    ]
    for e in earlier:
        before = None
        for step in Repository(session).list_steps(e.id):
            reaction = e.reaction_ms if e.reaction_ms is not None else 250.0
            observe_key(rate, step.key, stored_timing(step), before, reaction)
            before = (step.key, step.action == SWITCH, step.client_time_ms)
    return rate


@pytest.fixture
def study() -> StudyConfig:
    return demo_study().model_copy(update={"id": "rate-test"})


def _fill(session: Session, rng: np.random.Generator) -> list[Episode]:
    """A participant with six episodes of random keys (long runs of one key, some
    presses unknown or out of order, some switches); trial 3 played twice (a restart)."""
    session.add(
        Participant(
            id="p-rate",
            study_id="rate-test",
            platform="mturk",
            worker_id="W",
            assignment_id="A",
            status="started",
        )
    )
    session.flush()
    episodes = []
    for i, (trial, attempt) in enumerate([(0, 0), (1, 0), (2, 0), (3, 0), (3, 1), (4, 0)]):
        ep = Episode(
            id=f"e{i}",
            participant_id="p-rate",
            study_id="rate-test",
            trial_index=trial,
            attempt=attempt,
            practice=trial == 0,
            condition="timeopt",
            map_name="open",
            map_digest="d" * 64,
            goal=0,
            reaction_ms=None if i == 1 else 200.0 + 10 * i,
            outcome={3: "restarted", 5: "running"}.get(i, "reached"),
        )
        session.add(ep)
        episodes.append(ep)
        session.flush()
        press = T0
        key = 0
        for seq in range(int(rng.integers(0, 45))):
            if rng.random() < 0.4:
                key = int(rng.integers(5))
            press += float(rng.integers(-50, 600))
            timed = rng.random() < 0.85
            session.add(
                Step(
                    episode_id=ep.id,
                    seq=seq,
                    t=seq,
                    state_before=0,
                    key=key,
                    effect=0,
                    state_input=0,
                    action=SWITCH if rng.random() < 0.2 else KEEP,
                    state_after=0,
                    belief=[1.0],
                    cost=1.0,
                    time=1.0,
                    decision_us=1.0,
                    client_time_ms=press if timed else None,
                    prev_shown_ms=press - float(rng.integers(-300, 900)) if timed else None,
                    queued=0,
                )
            )
    session.flush()
    return episodes


@pytest.mark.parametrize("first_look", [1, 4])
@pytest.mark.parametrize("seed", range(4))
def test_the_rate_read_back_is_an_unbounded_replays_from_a_bounded_read(
    session: Session, seed: int, first_look: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(play, "FIRST_LOOK", first_look)
    episodes = _fill(session, np.random.default_rng(seed))
    reads: list[int] = []
    rows_of = Repository.decision_keys_before

    def counted(self: Repository, episode: Episode, window: int, *, latest: int) -> Any:
        rows = rows_of(self, episode, window, latest=latest)
        reads.append(len(rows))
        return rows

    monkeypatch.setattr(Repository, "decision_keys_before", counted)
    for episode in episodes:
        got = participant_rate(session, episode)
        assert _rate_state(got) == _rate_state(_replay_all(session, episode))
    assert max(reads) <= 60  # twice the window, however far back it read
    # the latest episode sees the window full: the bound was needed
    assert len(_rate_state(participant_rate(session, episodes[-1]))[0]) == 30
