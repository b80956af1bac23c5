"""The move to the next trial: its episode is stored with the key that ends the last one.

The writer inserts the next trial's episode (made in memory by the game) in the same
transaction as the trial's last key, and the ack of that key is followed at once by the
new trial's state: no unit of work of its own. The unit of work (``Game.next_trial``) is
the way round for the last trial, for a model version the process has not read, and
for a trial whose episode another socket stored first.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.study.models.study import Episode, Participant
from server.study.play import new_episode
from tests.study.test_ws import _make_app, _participant
from tests.study.wsclient import Sock


@pytest.fixture
def app(tmp_path: Path, db_url: str) -> Any:
    # every trial ends at its second key (the step limit), whatever is pressed
    return _make_app(tmp_path, url=db_url, extra="max_steps = 2\n")


@pytest.fixture
def units(app: Any, monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The episode ids whose end took the unit-of-work path (Game.next_trial)."""
    from server.study.game import Game

    calls: list[str] = []
    real = Game.next_trial

    def counted(self: Game, conn: Any) -> Any:
        calls.append(conn.episode.id if conn.episode is not None else "")
        return real(self, conn)

    monkeypatch.setattr(Game, "next_trial", counted)
    return calls


def _end_trial(ws: Sock) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Press the two keys of a trial; the last key's step, its ack and what follows."""
    episode = ws.episode
    ws.press(0, "rotate")
    ws.key(1, "rotate")
    step = ws.until("step", seq=1, episode=episode)
    ack = ws.until("ack", episode=episode)
    return step, ack, ws.recv()


def test_a_trials_last_key_brings_the_next_trial_without_a_unit_of_work(
    app: Any, units: list[str]
) -> None:
    with TestClient(app) as client, client.websocket_connect("/ws") as raw:
        token = _participant(app)
        ws = Sock(raw, token)
        first = ws.hello()
        step, ack, state = _end_trial(ws)
        assert step["done"]
        assert ack["seq"] == 1
        assert state["type"] == "state", state
        assert (state["trial"], state["t"], state["acked"]) == (first["trial"] + 1, 0, -1)
        assert state["episode"] != first["episode"]
        assert units == []  # stored with the key: no unit of work
        ws.press(0, "up")  # the new trial plays, and its keys are stored under it
        with app.state.runtime.db.sessions() as s:
            ended = s.get(Episode, first["episode"])
            opened = s.get(Episode, state["episode"])
            participant = s.query(Participant).one()
            assert ended is not None
            assert opened is not None
            assert ended.outcome == "step_limit"
            assert ended.n_steps == 2
            # the same episode the unit of work would have made
            spec = app.state.runtime.engines.plan(participant)[1]
            made = new_episode(
                app.state.runtime.study,
                participant.id,
                spec,
                app.state.runtime.engines,
                opened.model_version,
            )
            columns = (
                "participant_id",
                "study_id",
                "trial_index",
                "attempt",
                "practice",
                "condition",
                "map_name",
                "map_digest",
                "goal",
                "outcome",
            )
            assert [getattr(opened, c) for c in columns] == [getattr(made, c) for c in columns]
            assert opened.n_steps == 0
            assert opened.model_version == ended.model_version
            assert (state["goal"], state["practice"]) == (opened.goal, opened.practice)


def test_the_last_trial_ends_the_part_by_a_unit_of_work(app: Any, units: list[str]) -> None:
    with TestClient(app) as client, client.websocket_connect("/ws") as raw:
        ws = Sock(raw, _participant(app))
        state = ws.hello()
        trials = state["trials"]
        for _ in range(trials - 1):
            state = _end_trial(ws)[2]
            assert state["type"] == "state"
            assert not state["finished"]
        last = state["episode"]
        final = _end_trial(ws)[2]
        assert (final["type"], final["finished"]) == ("state", True), final
        assert units == [last]  # only the last trial's end took the unit of work
        with app.state.runtime.db.sessions() as s:
            assert s.query(Participant).one().status == "completed"
            assert s.query(Episode).filter(Episode.outcome == "running").count() == 0
            assert s.query(Episode).count() == trials


def test_a_trial_stored_first_by_another_way_is_the_one_played(app: Any, units: list[str]) -> None:
    with TestClient(app) as client, client.websocket_connect("/ws") as raw:
        ws = Sock(raw, _participant(app))
        first = ws.hello()
        with app.state.runtime.db.sessions() as s:  # as if another socket had opened trial 1 first
            participant = s.query(Participant).one()
            spec = app.state.runtime.engines.plan(participant)[1]
            other = new_episode(
                app.state.runtime.study, participant.id, spec, app.state.runtime.engines, 0
            )
            s.add(other)
            s.commit()
            other_id = other.id
        step, ack, state = _end_trial(ws)
        assert (state["type"], state["episode"]) == ("state", other_id), state
        assert units == [first["episode"]]  # the writer skipped its copy: the unit of work
        with app.state.runtime.db.sessions() as s:
            assert s.query(Episode).filter(Episode.trial_index == 1).count() == 1


def test_a_model_version_not_read_yet_takes_the_unit_of_work(app: Any, units: list[str]) -> None:
    with TestClient(app) as client, client.websocket_connect("/ws") as raw:
        ws = Sock(raw, _participant(app))
        first = ws.hello()
        app.state.runtime.engines.versions_read.clear()  # e.g. a version swapped in just now
        state = _end_trial(ws)[2]
        assert state["type"] == "state"
        assert state["trial"] == first["trial"] + 1
        assert units == [first["episode"]]
        ws.press(0, "up")
