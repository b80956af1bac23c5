"""Our populations whose fights depend on the mode, the trial and the map, and the
rule-aware oracle of every population with a rule."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.assist import Assistant
from server.engine.episode import run_episode
from server.engine.geometry import path_distance
from server.engine.maps import load_map
from server.engine.oracle import ResponseOracle
from server.engine.populations import (
    HomingUser,
    ModalUser,
    WearyUser,
    has_rule,
    switch_response,
)
from server.engine.predictor import UserModel, uniform_belief
from server.engine.simulate import SimulationConfig, run_simulation
from server.engine.users import (
    POPULATIONS,
    AdaptiveUser,
    BoltzmannUser,
    ConfusedUser,
    ContextualUser,
    Observation,
    OwnerUser,
    StubbornUser,
)
from server.engine.values import soft_values
from server.engine.world import MODE_H, MODE_V, RIGHT, ROTATE, SWITCH, World


def seen(world: World, s: int, *, switched: bool) -> Observation:
    x, y, m = world.coords(s)
    return Observation(s, x, y, m, switched, RIGHT, 1)


def rotates(user: object, obs: Observation, seed: int = 0) -> bool:
    return user.act(obs, np.random.default_rng(seed)) == ROTATE  # type: ignore[attr-defined]


def test_the_new_populations_are_registered() -> None:
    for cls in (ModalUser, WearyUser, HomingUser):
        assert POPULATIONS[cls.name] is cls


def rate(user: object, obs: Observation, n: int = 300) -> float:
    """How often ``user`` presses ROTATE seeing ``obs`` (fresh dice each time)."""
    return float(np.mean([rotates(user, obs, k) for k in range(n)]))


def by_hand(user: ModalUser | WearyUser | HomingUser, obs: Observation) -> float:
    """p_me's own probability of ROTATE there: what the user does without a fight."""
    return float(user.policy(obs)[ROTATE])


def test_modal_undoes_a_switch_into_its_disliked_mode_only() -> None:
    world = World(load_map("maze"))
    user = ModalUser(mode="v", rho_mode=1.0, rho_ok=0.0)
    user.begin_trial(world, 0)
    # a cell where p_me, in mode H, rarely rotates by itself
    cell = next(
        s
        for s in np.flatnonzero(world.valid[::2]).tolist()
        if by_hand(user, seen(world, 2 * s + MODE_H, switched=True)) < 0.1
    )
    in_v = seen(world, 2 * cell + MODE_V, switched=True)
    in_h = seen(world, 2 * cell + MODE_H, switched=True)
    assert rate(user, in_v) == 1.0
    assert abs(rate(user, in_h) - by_hand(user, in_h)) < 0.08
    assert abs(rate(user, in_h) - rate(user, in_v)) > 0.5
    with pytest.raises(ValueError, match="mode must be 'h' or 'v'"):
        ModalUser(mode="x")


def test_weary_takes_the_first_switches_of_a_trial_then_fights() -> None:
    world = World(load_map("maze"))
    user = WearyUser(patience=2, rho_tired=1.0, rho_ok=0.0)
    obs = seen(world, world.start_state, switched=True)
    counts = np.zeros(5)
    for k in range(200):  # patience comes back with every new trial
        user.begin_trial(world, 0)
        counts += [rotates(user, obs, 10 * k + j) for j in range(5)]
        user.end_trial(reached=True)
    counts /= 200
    assert np.all(counts[2:] == 1.0)
    assert np.all(np.abs(counts[:2] - by_hand(user, obs)) < 0.08)
    with pytest.raises(ValueError, match="patience must be an integer"):
        WearyUser(patience=-1)


def test_homing_fights_near_its_goal_by_path_distance() -> None:
    world = World(load_map("maze"))
    dist = path_distance(world)
    goal = 0
    user = HomingUser(near=5, rho_near=1.0, rho_ok=0.0)
    user.begin_trial(world, goal)
    near = np.flatnonzero(world.valid & (dist[goal] <= 5) & ~world.goal_mask[goal])
    far = np.flatnonzero(world.valid & (dist[goal] > 5) & np.isfinite(dist[goal]))
    assert near.size
    assert far.size
    for s in near[:5].tolist():
        assert rate(user, seen(world, s, switched=True), 50) == 1.0
    for s in far[:5].tolist():
        obs = seen(world, s, switched=True)
        assert abs(rate(user, obs) - by_hand(user, obs)) < 0.08


def test_path_distance_counts_cells_and_ignores_the_mode() -> None:
    world = World(load_map("tiny"))
    dist = path_distance(world)
    for g, (gx, gy) in enumerate(world.map.goals):
        for m in (MODE_H, MODE_V):
            assert dist[g, world.state(gx, gy, m)] == 0
    assert np.array_equal(dist[:, ::2], dist[:, 1::2])
    # one move apart, one cell apart
    s = world.start_state
    for u in range(4):
        s1 = int(world.next_state[s, u])
        s1v = int(world.next_state[int(world.switched[s]), u])
        for t in {s1, s1v} - {s, int(world.switched[s])}:
            assert np.all(np.abs(dist[:, t] - dist[:, s]) == 1)


@pytest.mark.parametrize(
    ("user", "undo", "waste"),
    [
        (StubbornUser(rho=0.7), 0.7, 0.0),
        (ConfusedUser(q=0.4), 0.0, 0.4),
        (WearyUser(patience=0, rho_tired=0.6), 0.6, 0.0),
    ],
)
def test_switch_response_is_the_rule_the_user_acts_on(
    user: object, undo: float, waste: float
) -> None:
    world = World(load_map("maze"))
    user.begin_trial(world, 0)  # type: ignore[attr-defined]
    u, w = switch_response(user, world.start_state)
    assert np.allclose(u, undo)
    assert np.allclose(w, waste)
    # the frequency the user undoes with matches (the switch is seen at the next input)
    after = int(world.switched[world.start_state])
    if undo:
        hits = []
        for k in range(300):
            if isinstance(user, WearyUser):
                user.switches_seen = 0
            hits.append(rotates(user, seen(world, after, switched=True), k))
        assert abs(np.mean(hits) - undo) < 0.1


def test_adaptive_response_falls_with_its_trust() -> None:
    world = World(load_map("maze"))
    user = AdaptiveUser(rho=0.8, decay=0.5)
    user.begin_trial(world, 0)
    assert np.allclose(switch_response(user, world.start_state)[0], 0.8)
    user.good_switches = 2
    assert np.allclose(switch_response(user, world.start_state)[0], 0.8 * 0.25)


def test_switch_response_of_contextual_and_owner_read_the_context() -> None:
    world = World(load_map("swamps"))
    user = ContextualUser(rho_slow=0.9, rho_early=0.8, rho_ok=0.05)
    user.begin_trial(world, 0)
    slow = int(np.flatnonzero(world.valid & (world.cell_type == 1))[0])
    assert np.allclose(switch_response(user, slow)[0], 0.9)
    owner = OwnerUser(rho_own=0.9, rho_ok=0.05)
    owner.begin_trial(world, 0)
    assert np.allclose(switch_response(owner, world.start_state)[0], 0.05)
    owner._inputs = [ROTATE, RIGHT]
    assert np.allclose(switch_response(owner, world.start_state)[0], 0.9)


def test_every_bundled_population_but_boltzmann_has_a_rule() -> None:
    assert not has_rule(BoltzmannUser)
    assert {n for n, cls in POPULATIONS.items() if has_rule(cls)} >= {
        "stubborn",
        "adaptive",
        "confused",
        "contextual",
        "owner",
        "modal",
        "weary",
        "homing",
    }
    with pytest.raises(ValueError, match="no switch rule"):
        switch_response(BoltzmannUser(), 0)


def test_the_oracle_is_timeopt_for_a_user_who_never_fights() -> None:
    world = World(load_map("maze"))
    oracle, timeopt = ResponseOracle(world), Assistant(world, "timeopt")
    user = StubbornUser(rho=0.0)
    user.begin_trial(world, 0)
    oracle.bind_user(user)
    b = uniform_belief(world.n_goals)
    switched = 0
    for s in np.flatnonzero(world.valid)[:400].tolist():
        a = oracle.decide(s, 0, RIGHT, 0, b).action
        assert a == timeopt.decide(s, 0, RIGHT, 0, b).action
        switched += a == SWITCH
    assert switched > 0


def test_the_oracle_never_switches_for_a_user_who_always_fights() -> None:
    world = World(load_map("maze"))
    oracle = ResponseOracle(world)
    user = StubbornUser(rho=1.0)
    oracle.bind_user(user)
    model = UserModel(world, soft_values(world, beta=3.0))
    log = run_episode(world, user, 1, oracle, model, np.random.default_rng(0))
    assert log.reached
    assert not np.any(log.actions == SWITCH)
    with pytest.raises(RuntimeError, match="bind_user"):
        ResponseOracle(world).decide(world.start_state, 0, RIGHT, 0, uniform_belief(5))


@pytest.mark.parametrize("population", ["modal", "weary", "homing", "contextual"])
def test_simulate_plays_the_oracle_for_every_population_with_a_rule(population: str) -> None:
    cfg = SimulationConfig(
        population=population, map="tiny", rounds=1, episodes=4, practice_episodes=4, oracle=True
    )
    out = run_simulation(cfg)
    assert len(out["oracle"]) == 1
    # the oracle knows the rule: never worse than both baselines by more than noise here
    last = {c: out[c][-1]["user_cost_mean"] for c in ("direct", "timeopt", "oracle")}
    assert last["oracle"] <= max(last["direct"], last["timeopt"]) + 1e-9
