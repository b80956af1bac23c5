"""Exploration with a price: the learned condition keeps asking about switches."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.assist import Assistant
from server.engine.dagger import Dagger
from server.engine.episode import EpisodeLog, run_episode
from server.engine.explore import Exploration
from server.engine.features import default_features
from server.engine.featureset import FeatureSet
from server.engine.maps import load_map
from server.engine.predictor import UserModel, uniform_belief
from server.engine.simulate import SimulationConfig, run_simulation
from server.engine.users import BoltzmannUser, StubbornUser
from server.engine.values import soft_values, takeover_values
from server.engine.world import KEEP, SWITCH, World

MAZE = World(load_map("maze"))


def test_the_price_is_a_switch_and_an_undo_and_the_budget_caps_them() -> None:
    spec = Exploration(7.0, 1.0)
    assert Exploration.price(MAZE) == 3.0  # t_auto 1 + (t_rot 1 + one input)
    assert spec.switches_per_episode(MAZE) == 2
    with pytest.raises(ValueError, match="budget"):
        Exploration(-1.0)
    with pytest.raises(ValueError, match="rate"):
        Exploration(3.0, 0.0)
    assert not Exploration(0.0).on


def test_an_explorer_switches_only_where_timeopt_would_and_within_budget() -> None:
    leaf = np.where(MAZE.goal_mask, 0.0, takeover_values(MAZE).W)
    b = uniform_belief(MAZE.n_goals)
    good = [
        s
        for s in np.flatnonzero(MAZE.valid).tolist()
        if 1.0 + b @ leaf[:, MAZE.switched[s]] < b @ leaf[:, s] - 1e-9
    ]
    bad = [s for s in np.flatnonzero(MAZE.valid).tolist() if s not in set(good)]
    explorer = Exploration(9.0, 1.0).for_episode(MAZE, seed=3)
    assert all(explorer.choose(s, t, KEEP, b) == KEEP for t, s in enumerate(bad[:50]))
    got = [explorer.choose(s, t, KEEP, b) for t, s in enumerate(good[:10])]
    assert got == [SWITCH] * 3 + [KEEP] * 7  # 9 / 3: three switches, then the budget is out
    assert explorer.explored == 3
    assert explorer.left == pytest.approx(0.0)
    # a SWITCH the policy chose is left alone and charges nothing
    fresh = Exploration(9.0, 1.0).for_episode(MAZE, seed=3)
    assert fresh.choose(good[0], 0, SWITCH, b) == SWITCH
    assert fresh.left == 9.0
    # at rate 0.5 the dice decide, the same for the same seed
    a = [
        Exploration(300.0, 0.5).for_episode(MAZE, 7).choose(s, t, KEEP, b)
        for t, s in enumerate(good)
    ]
    c = [
        Exploration(300.0, 0.5).for_episode(MAZE, 7).choose(s, t, KEEP, b)
        for t, s in enumerate(good)
    ]
    assert a == c
    assert 0.3 < np.mean(np.array(a) == SWITCH) < 0.7


def play(
    model: UserModel, user: object, n: int, rnd: int, explore: Exploration | None
) -> list[EpisodeLog]:
    assistant = Assistant(MAZE, "learned", model=model)
    logs = []
    for i in range(n):
        rng = np.random.default_rng([rnd, i])
        goal = int(rng.integers(MAZE.n_goals))
        log = run_episode(
            MAZE, user, goal, assistant, model, rng, explore=explore, explore_seed=rnd * 1000 + i
        )
        log.participant, log.episode_id = rnd * 100 + i, rnd * 100 + i
        logs.append(log)
    return logs


def test_the_learner_recovers_when_the_user_stops_fighting_only_if_it_explores() -> None:
    """Users who fought every switch (round 0) come to take them all (later rounds). A
    learner that has stopped switching never sees the change; with exploration it asks
    a few times an episode, learns, and switches again."""
    prior = soft_values(MAZE, beta=3.0)
    # issue 12's defaults: nothing in them tells these users' later switches from the
    # early ones, so the old fights weigh on every later switch
    features = FeatureSet(names=default_features(3)[:14])
    last: dict[bool, tuple[float, float]] = {}
    for on in (False, True):
        explore = Exploration(6.0, 0.5) if on else None
        dagger = Dagger(UserModel(MAZE, prior, features=features))
        dagger.add(play(dagger.model, StubbornUser(rho=1.0), 3, 0, explore))  # fights all
        dagger.refit()
        for rnd in range(1, 4):
            logs = play(dagger.model, BoltzmannUser(), 8, rnd, explore)
            dagger.add(logs)
            dagger.refit()
        stats = [e.stats() for e in logs]
        last[on] = (
            float(np.mean([s.switches for s in stats])),
            float(np.mean([s.user_cost for s in stats])),
        )
    assert last[False][0] == 0.0  # stuck: no switch, no evidence, no correction
    assert last[True][0] > 5.0  # switching again, as for users who take every switch
    assert last[True][1] < last[False][1]


def test_unpredictable_fights_cost_no_more_than_direct_plus_the_budget() -> None:
    """Users who undo half of all switches, whatever the context: the learner stops
    switching; with exploration on it keeps asking, and pays at most the budget."""
    budget = 6.0
    cfg = SimulationConfig(
        population="stubborn",
        user_params={"rho": 0.5},
        map="maze",
        rounds=3,
        episodes=16,
        trials_per_participant=4,
        practice_episodes=16,
        conditions=("direct", "learned"),
        explore=budget,
    )
    out = run_simulation(cfg)
    for row in out["learned"][1:]:
        assert row["explored_mean"] > 0.5
        diff = row["paired_vs_direct"]
        assert diff["mean"] <= budget
        assert diff["ci95"][0] <= budget
    assert out["meta"]["config"]["explore"] == budget


def test_exploration_off_leaves_the_json_as_it_was() -> None:
    cfg = SimulationConfig(map="tiny", rounds=1, episodes=4, practice_episodes=4)
    out = run_simulation(cfg)
    assert "explore" not in out["meta"]["config"]
    assert "explored_mean" not in out["learned"][0]
    with pytest.raises(ValueError, match="exploration budget"):
        SimulationConfig(explore=-2.0)
