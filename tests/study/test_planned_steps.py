"""Planned steps over the real protocol (docs/protocol.md, "Planned steps"): with
``planned_steps = true`` every step and state carries the plan for the next key, the
server applies that key with the plan's action, a rebuilt episode plans the same, and a
study without the option sends no plan."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from server.engine import INPUT_NAMES
from server.engine.world import BLOCKED, WRONG_AXIS
from server.study.config import StudyConfig
from server.study.models.study import Episode
from tests.study.test_ws import STUDY, Player, _make_app, _participant
from tests.study.wsclient import Sock


def _moving_keys(player: Player, x: int, y: int, mode: str) -> list[str]:
    """The keys that move or rotate the robot from (x, y, mode), in the engine's order."""
    s = player.world.state(x, y, "HV".index(mode))
    return [
        INPUT_NAMES[u]
        for u in range(len(INPUT_NAMES))
        if int(player.world.effect[s, u]) not in (WRONG_AXIS, BLOCKED)
    ]


def _play(ws: Sock, player: Player, state: dict[str, Any], stop_at: int | None = None) -> Any:
    """Play the trial of ``state`` from its ``t``, checking every plan; returns (the last
    frame with a plan, how many planned switches were taken) or stops after key
    ``stop_at``."""
    plan, frame = state.get("plan"), state
    switches = 0
    seq = state["t"]
    while True:
        assert plan is not None, "every frame of a running planned episode has a plan"
        assert list(plan) == _moving_keys(player, frame["x"], frame["y"], frame["mode"])
        key = player.key()
        ws.key(seq, key, episode=state["episode"])
        step = ws.until("step", seq=seq)
        player.saw(step)
        if key in plan:
            assert step["action"] == plan[key], (seq, key, plan, step)
            switches += plan[key] == "switch"
        if step["done"]:
            assert "plan" not in step
            return frame, switches
        if stop_at is not None and seq == stop_at:
            return step, switches
        plan, frame = step.get("plan"), step
        seq += 1


def test_the_server_applies_each_key_as_planned(tmp_path: Path, db_url: str) -> None:
    app = _make_app(tmp_path, url=db_url, extra="planned_steps = true\n")
    player = Player(app, seed=3)
    taken = 0
    with TestClient(app) as client, client.websocket_connect("/ws") as raw:
        ws = Sock(raw, _participant(app))
        state = ws.hello()
        assert "plan" in state
        for _ in range(state["trials"]):  # the practice trial (direct), then timeopt
            player.begin(state)
            _, switches = _play(ws, player, state)
            taken += switches
            state = ws.until("state")
    assert state["finished"]
    assert "plan" not in state
    assert taken > 0, "the timeopt trial should have taken planned switches"
    with app.state.runtime.db.sessions() as s:
        assert {e.planned_steps for e in s.query(Episode).all()} == {True}


def test_a_rebuilt_episode_plans_what_it_planned(tmp_path: Path, db_url: str) -> None:
    app = _make_app(tmp_path, url=db_url, extra="planned_steps = true\n")
    player = Player(app, seed=5)
    with TestClient(app) as client:
        token = _participant(app)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            state = ws.hello()
            player.begin(state)
            last, _ = _play(ws, player, state, stop_at=4)
            ws.until("ack", seq=4)
        with client.websocket_connect("/ws") as raw:
            ws = Sock(raw, token)
            again = ws.hello(episode=state["episode"], last_ack=4)
    assert (again["t"], again["x"], again["y"], again["mode"]) == (
        5,
        last["x"],
        last["y"],
        last["mode"],
    )
    assert again["plan"] == last["plan"]


def test_without_the_option_no_frame_has_a_plan(tmp_path: Path, db_url: str) -> None:
    app = _make_app(tmp_path, url=db_url)
    player = Player(app, seed=1)
    with TestClient(app) as client, client.websocket_connect("/ws") as raw:
        ws = Sock(raw, _participant(app))
        state = ws.hello()
        assert "plan" not in state
        player.begin(state)
        for seq in range(5):
            ws.key(seq, player.key(), episode=state["episode"])
            step = ws.until("step", seq=seq)
            player.saw(step)
            assert "plan" not in step


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ('planned_steps = true\ntyped_ahead = "hold"\n', "typed_ahead = 'hold' is refused"),
        (
            "planned_steps = true\n[training]\nexplore_budget = 2.0\n",
            "explore_budget > 0 is refused",
        ),
    ],
)
def test_planned_steps_refuse_what_they_cannot_plan(extra: str, message: str) -> None:
    import tomllib

    with pytest.raises(ValidationError, match=message):
        StudyConfig.model_validate(tomllib.loads(STUDY + extra))


@pytest.mark.parametrize(
    ("extra", "typed_ahead", "unseen"),
    [
        ("", "price", "perceived"),  # no planned steps: the defaults of today's page
        ("planned_steps = true\n", "apply", "response"),
        ("planned_steps = true\n[training]\nevery_episodes = 5\n", "apply", "response"),
        ('planned_steps = true\ntyped_ahead = "price"\n', "price", "response"),
        ('planned_steps = true\n[training]\nunseen = "perceived"\n', "apply", "perceived"),
    ],
)
def test_planned_steps_default_to_keys_read_as_they_come(
    extra: str, typed_ahead: str, unseen: str
) -> None:
    """``planned_steps = true`` alone reads keys as they come (apply, response), the reading
    that keeps the benefit on that page; each default apart, and what the file sets stays
    (apply with perceived is refused as ever)."""
    import tomllib

    data = tomllib.loads(STUDY + extra)
    if (typed_ahead, unseen) == ("apply", "perceived"):
        with pytest.raises(ValidationError, match="unseen = 'perceived' is refused"):
            StudyConfig.model_validate(data)
        return
    cfg = StudyConfig.model_validate(data)
    assert (cfg.typed_ahead, cfg.training.unseen) == (typed_ahead, unseen)
