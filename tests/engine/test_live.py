"""LiveEpisode: the per-keypress state machine the server and the simulator share."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine import (
    Assistant,
    EpisodeOver,
    LiveEpisode,
    UserModel,
    World,
    load_map,
    make_user,
    run_episode,
    soft_values,
)
from server.engine.features import DEFAULT_FEATURES
from server.engine.world import ROTATE, SWITCH


@pytest.fixture(scope="module")
def setup() -> tuple[World, UserModel, Assistant]:
    world = World(load_map("corridors"))
    model = UserModel(
        world, soft_values(world, beta=3.0), theta=np.linspace(-1, 1, len(DEFAULT_FEATURES))
    )
    return world, model, Assistant(world, "learned", model=model, horizon=2)


def test_replaying_the_keys_rebuilds_the_same_state(
    setup: tuple[World, UserModel, Assistant],
) -> None:
    world, model, assistant = setup
    log = run_episode(world, make_user("stubborn"), 0, assistant, model, np.random.default_rng(5))
    assert log.reached
    assert (log.actions == SWITCH).any()
    half = log.n_steps // 2
    # another process: a fresh model and assistant with the same weights
    model2 = model.with_theta(model.theta, version=model.version)
    live = LiveEpisode(world, 0, Assistant(world, "learned", model=model2, horizon=2), model2)
    for t in range(half):
        rec = live.step(int(log.inputs[t]))
        assert rec.action == log.actions[t]
        assert np.allclose(rec.belief, log.beliefs[t + 1])
        assert rec.cost == log.cost[t]
    assert live.state == log.states[half]
    assert live.t == half
    assert not live.done
    for t in range(half, log.n_steps):
        rec = live.step(int(log.inputs[t]))
    assert rec.reached
    assert rec.done
    assert live.done


def test_keys_after_the_end_and_bad_keys_are_refused(
    setup: tuple[World, UserModel, Assistant],
) -> None:
    world, model, assistant = setup
    live = LiveEpisode(world, 0, assistant, model, max_steps=2)
    with pytest.raises(ValueError, match="valid are 0..4"):
        live.step(7)
    assert live.t == 0  # a refused key changes nothing
    live.step(ROTATE)
    rec = live.step(ROTATE)
    assert rec.done
    assert not rec.reached
    with pytest.raises(EpisodeOver):
        live.step(ROTATE)
    with pytest.raises(ValueError, match="goal must be"):
        LiveEpisode(world, 9, assistant, model)


def test_observation_says_when_the_system_switched(
    setup: tuple[World, UserModel, Assistant],
) -> None:
    world, model, _ = setup
    timeopt = Assistant(world, "timeopt")
    live = LiveEpisode(world, 0, timeopt, model)
    user = make_user("boltzmann")
    user.begin_trial(world, 0)
    rng = np.random.default_rng(0)
    seen = False
    while not live.done:
        rec = live.step(user.act(live.observation(), rng))
        obs = live.observation()
        assert obs.auto_switched == (rec.action == SWITCH)
        assert obs.last_input == rec.input
        assert (obs.x, obs.y, obs.mode) == world.coords(rec.state_after)
        seen = seen or obs.auto_switched
    assert seen
