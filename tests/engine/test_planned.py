"""Planned steps: the assistant's choice after each next key, made ahead so that a page
can draw a step the moment its key is pressed (``LiveEpisode(predict=True)``), and the
simulator's page that does (``PageTiming(predict=True, catch_up=True)``)."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.assist import Assistant
from server.engine.explore import Exploration
from server.engine.live import LiveEpisode
from server.engine.maps import load_map
from server.engine.predictor import UserModel
from server.engine.screen import PageTiming
from server.engine.timing import TimingModel, run_timed_episode
from server.engine.users import BoltzmannUser
from server.engine.values import soft_values
from server.engine.world import BLOCKED, MOVED, ROTATED, SWITCH, WRONG_AXIS, World


@pytest.fixture(scope="module")
def world() -> World:
    return World(load_map("maze"))


@pytest.fixture(scope="module")
def model(world: World) -> UserModel:
    return UserModel(world, soft_values(world))


def _keys(world: World, model: UserModel, seed: int) -> list[int]:
    """A boltzmann user's keys for goal 1, played against timeopt."""
    user = BoltzmannUser()
    user.begin_trial(world, 1)
    live = LiveEpisode(world, 1, Assistant(world, "timeopt", model=model), model)
    rng = np.random.default_rng(seed)
    keys = []
    while not live.done:
        u = user.act(live.observation(), rng)
        keys.append(u)
        live.step(u)
    return keys


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_planned_step_is_the_step_the_server_takes(
    world: World, model: UserModel, seed: int
) -> None:
    """With ``apply``, planning changes nothing: every record is the unplanned one, the
    plan's entry for the key pressed is the step's action and q, and the plan covers
    exactly the keys that move or rotate the robot."""
    keys = _keys(world, model, seed)
    plain = LiveEpisode(world, 1, Assistant(world, "timeopt", model=model), model)
    ahead = LiveEpisode(world, 1, Assistant(world, "timeopt", model=model), model, predict=True)
    switches = 0
    for u in keys:
        s = ahead.state
        moving = {v for v in range(5) if world.effect[s, v] in (MOVED, ROTATED)}
        assert set(ahead.plan) == moving
        assert all(world.effect[s, v] in (WRONG_AXIS, BLOCKED) for v in set(range(5)) - moving)
        planned = ahead.plan.get(u)
        a, b = plain.step(u), ahead.step(u)
        assert (a.action, a.q, a.state_after, a.cost) == (b.action, b.q, b.state_after, b.cost)
        np.testing.assert_array_equal(a.belief, b.belief)
        if planned is not None:
            assert planned == (b.action, b.q)
        switches += b.action == SWITCH
    assert switches > 0, "the trial should hold automatic switches to compare"
    assert ahead.done
    assert ahead.plan == {}


def test_planned_steps_rebuild_from_the_keys(world: World, model: UserModel) -> None:
    """A planned episode is deterministic: replaying its keys gives the same plans."""
    keys = _keys(world, model, 3)
    runs = []
    for _ in range(2):
        live = LiveEpisode(
            world,
            1,
            Assistant(world, "timeopt", model=model),
            model,
            predict=True,
            typed_ahead="price",
        )
        plans = [dict(live.plan)]
        for u in keys:
            live.step(u)
            plans.append(dict(live.plan))
        runs.append(plans)
    assert runs[0] == runs[1]


def test_planning_refuses_what_it_cannot_plan(world: World, model: UserModel) -> None:
    with pytest.raises(ValueError, match="hold.*price"):
        LiveEpisode(
            world,
            1,
            Assistant(world, "timeopt", model=model),
            model,
            predict=True,
            typed_ahead="hold",
        )
    explorer = Exploration(2, 0.2).for_episode(world, 7)
    with pytest.raises(ValueError, match="exploration"):
        LiveEpisode(
            world,
            1,
            Assistant(world, "learned", model=model),
            model,
            predict=True,
            explorer=explorer,
        )


def test_catch_up_drawing(world: World) -> None:
    """Catch-up draws the user's own move faster while keys wait, and a switch's turn,
    drawn in full, no longer holds the page."""
    s = world.start_state
    plain, quick = PageTiming(), PageTiming(catch_up=True)
    full = plain.draw_ms(world, s, MOVED, 0)
    assert plain.drawing(world, s, MOVED, 0, 2) == (full, full)
    assert quick.drawing(world, s, MOVED, 0, 0) == (full, full)
    assert quick.drawing(world, s, MOVED, 0, 1) == (full / 2, full / 2)
    assert quick.drawing(world, s, MOVED, 0, 9) == (full / 4, full / 4)  # at most `queue`
    busy, drawn = quick.drawing(world, s, MOVED, SWITCH, 0)
    assert busy == full
    assert drawn == quick.switch_ms
    busy, drawn = quick.drawing(world, s, ROTATED, SWITCH, 1)
    assert busy == quick.rotate_ms / 2
    assert drawn == quick.rotate_ms / 2 + quick.switch_ms


def test_a_predicting_page_draws_a_key_when_it_is_pressed(world: World, model: UserModel) -> None:
    """Over a 300 ms round trip, a slow user's planned move is drawn 140 ms after its
    press on the predicting page, and a round trip later on the page that waits."""
    slow = {"key_ms": 1500.0, "decide_ms": 0.0, "spread": 0.0, "rtt_ms": 300.0, "rtt_spread": 0.0}
    drawn_after = {}
    for predict in (False, True):
        timing = TimingModel(**slow, page=PageTiming(predict=predict))  # type: ignore[arg-type]
        log = run_timed_episode(
            world,
            BoltzmannUser(),
            1,
            Assistant(world, "direct", model=model),
            model,
            np.random.default_rng(4),
            timing,
        )
        assert log.shown_prev_ms is not None
        assert log.press_ms is not None
        moved = np.flatnonzero(log.effects[:-1] == MOVED)
        assert moved.size > 3
        drawn_after[predict] = log.shown_prev_ms[moved + 1] - log.press_ms[moved]
    fast = PageTiming().fast_ms
    assert set(np.round(drawn_after[True], 6)) <= {fast, PageTiming().slow_ms}
    assert np.all(drawn_after[False] >= 300.0 + fast - 1e-9)


def test_simulate_plays_the_predicting_page(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`simulate --predict --catch-up` alone puts the users on a clock with that page."""
    import json

    from server.cli import main

    out = tmp_path / "run.json"
    args = ["simulate", "--map", "maze", "--rounds", "1", "--episodes", "2", "--seed", "3"]
    assert main([*args, "--no-progress", "--predict", "--catch-up", "--json", str(out)]) == 0
    page = json.loads(out.read_text())["meta"]["config"]["timing"]["page"]
    assert page["predict"] is True
    assert page["catch_up"] is True
    assert page["in_flight"] == 4


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["simulate", "--predict", "--typed-ahead", "hold"], "does not run with --predict"),
        # bots play the predicting page (tests/bots/test_predicting.py), but not with drops
        (
            ["bots", "--url", "http://127.0.0.1:9", "--predict", "--drop-every", "3"],
            "--drop-every needs untimed bots",
        ),
    ],
)
def test_what_cannot_predict_is_refused_with_a_message(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
