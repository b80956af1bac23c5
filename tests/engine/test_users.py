"""Simulated users (ALGORITHMS.md section 7)."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.assist import Assistant
from server.engine.episode import run_episode
from server.engine.maps import MODE_H, MODE_V, SLOW, load_map, parse_map
from server.engine.predictor import UserModel
from server.engine.users import (
    POPULATIONS,
    AdaptiveUser,
    BoltzmannUser,
    ConfusedUser,
    ContextualUser,
    Observation,
    OwnerUser,
    SimulatedUser,
    StubbornUser,
    make_user,
    resolve_population,
)
from server.engine.values import soft_values
from server.engine.world import LEFT, RIGHT, ROTATE, SWITCH, WRONG_AXIS, World
from tests.engine.engine_plugins import GreedyUser

L_CORRIDOR = "S...\n###.\n###1\n"
PLUGIN = "tests.engine.engine_plugins"


def obs_at(
    world: World, s: int, *, switched: bool, last: int = RIGHT, step: int = 1
) -> Observation:
    x, y, m = world.coords(s)
    return Observation(s, x, y, m, switched, last, step)


def rotate_rate(user: SimulatedUser, obs: Observation, n: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    return float(np.mean([user.act(obs, rng) == ROTATE for _ in range(n)]))


@pytest.mark.parametrize("name", sorted(POPULATIONS))
def test_each_population_reaches_the_goal_on_open(name: str) -> None:
    world = World(load_map("open"))
    model = UserModel(world, soft_values(world, beta=3.0))
    assistant = Assistant(world, "timeopt")
    user = make_user(name)
    assert isinstance(user, POPULATIONS[name])
    assert user.name == name
    rng = np.random.default_rng(3)
    for goal in range(world.n_goals):
        log = run_episode(world, user, goal, assistant, model, rng)
        assert log.reached
        assert world.goal_at[world.next_state[log.states[-1], log.inputs[-1]]] == goal
        assert log.n_steps < 150
    assert user.trials_played == world.n_goals


def test_stubborn_rho_one_always_undoes_a_switch() -> None:
    world = World(parse_map(L_CORRIDOR))
    user = StubbornUser(rho=1.0)
    user.begin_trial(world, 0)
    obs = obs_at(world, world.state(3, 0, MODE_V), switched=True)
    assert rotate_rate(user, obs, 200, 0) == 1.0
    # and in an episode: every input right after an automatic switch is ROTATE
    model = UserModel(world, soft_values(world, beta=3.0))
    assistant = Assistant(world, "timeopt")
    rng = np.random.default_rng(0)
    log = run_episode(world, user, 0, assistant, model, rng, max_steps=40)
    after = np.flatnonzero(log.actions[:-1] == SWITCH) + 1
    assert after.size > 0
    assert np.all(log.inputs[after] == ROTATE)


def test_stubborn_rho_zero_rotates_only_as_often_as_p_me() -> None:
    world = World(parse_map(L_CORRIDOR))
    obs = obs_at(world, world.state(3, 0, MODE_V), switched=True)  # a good switch
    user = StubbornUser(rho=0.0)
    user.begin_trial(world, 0)
    p_rot = float(user.policy(obs)[ROTATE])
    assert p_rot < 0.05
    n = 4000
    rate = rotate_rate(user, obs, n, 1)
    assert abs(rate - p_rot) < 4 * np.sqrt(p_rot * (1 - p_rot) / n) + 1e-3
    # with rho = 0.5: half of them on top
    half = StubbornUser(rho=0.5)
    half.begin_trial(world, 0)
    assert rotate_rate(half, obs, n, 2) == pytest.approx(0.5 + 0.5 * p_rot, abs=0.03)
    # no switch: rho plays no part
    assert rotate_rate(StubbornUser(rho=1.0), obs, 1, 0) == 1.0
    quiet = StubbornUser(rho=1.0)
    quiet.begin_trial(world, 0)
    assert rotate_rate(quiet, obs_at(world, obs.state, switched=False), n, 3) < 0.05


def test_confused_user_presses_the_old_axis_key_after_a_switch() -> None:
    world = World(load_map("open"))
    goal = 0  # top-left corner; the start is at the bottom middle
    s = world.state(4, 8, MODE_V)  # switched from H to V
    user = ConfusedUser(q=1.0)
    user.begin_trial(world, goal)
    rng = np.random.default_rng(0)
    keys = {user.act(obs_at(world, s, switched=True), rng) for _ in range(100)}
    # in the old mode (H) the user would have pressed LEFT; in V it is a wrong-axis key
    assert keys == {LEFT}
    assert world.effect[s, LEFT] == WRONG_AXIS
    # an H -> V switch the other way round: an up/down key
    s_h = world.state(4, 8, MODE_H)
    key = user.act(obs_at(world, s_h, switched=True), rng)
    assert world.effect[s_h, key] == WRONG_AXIS
    # q = 0: a Boltzmann user, who rarely presses a dead key
    calm = ConfusedUser(q=0.0)
    calm.begin_trial(world, goal)
    presses = [calm.act(obs_at(world, s, switched=True), rng) for _ in range(400)]
    assert np.mean(np.asarray(presses) == LEFT) < 0.1
    # q = 1 but no switch: no confusion
    assert (
        np.mean([user.act(obs_at(world, s, switched=False), rng) == LEFT for _ in range(400)]) < 0.1
    )


def test_adaptive_user_trust_rises_with_good_switches_across_trials() -> None:
    world = World(parse_map(L_CORRIDOR))
    model = UserModel(world, soft_values(world, beta=3.0))
    assistant = Assistant(world, "timeopt")
    rng = np.random.default_rng(4)
    user = AdaptiveUser(rho=0.8, decay=0.75)
    assert user.trust == 0.0
    trusts = []
    for _ in range(6):
        before = user.trust
        log = run_episode(world, user, 0, assistant, model, rng)
        assert log.reached
        # the trial starts where the last one ended: begin_trial does not reset it
        assert user.trust >= before
        trusts.append(user.trust)
    assert trusts[-1] > 0.5
    assert user.good_switches >= 3
    assert user.trust == pytest.approx(1 - 0.75**user.good_switches)
    # experienced users fight and rotate by themselves less than new ones
    corner_v = obs_at(world, world.state(3, 0, MODE_V), switched=True)
    fresh = AdaptiveUser(rho=0.8, decay=0.75)
    fresh.begin_trial(world, 0)
    veteran = AdaptiveUser(rho=0.8, decay=0.75)
    veteran.begin_trial(world, 0)
    veteran.good_switches = 20
    # (each act on a good switch adds to the trust, so ask many new participants once)
    rng = np.random.default_rng(5)
    first = []
    for _ in range(400):
        newcomer = AdaptiveUser(rho=0.8, decay=0.75)
        newcomer.begin_trial(world, 0)
        first.append(newcomer.act(corner_v, rng) == ROTATE)
    assert np.mean(first) == pytest.approx(0.8, abs=0.07)
    assert rotate_rate(veteran, corner_v, 400, 5) < 0.05
    corner_h = obs_at(world, world.state(3, 0, MODE_H), switched=False)
    assert rotate_rate(veteran, corner_h, 400, 6) < 0.05 < rotate_rate(fresh, corner_h, 400, 6)


def test_adaptive_user_counts_only_good_switches() -> None:
    world = World(parse_map(L_CORRIDOR))
    user = AdaptiveUser(rho=0.0, decay=0.5)
    user.begin_trial(world, 0)
    rng = np.random.default_rng(0)
    bad = obs_at(world, world.state(0, 0, MODE_V), switched=True)  # V at the start: bad
    for _ in range(5):
        user.act(bad, rng)
    assert user.good_switches == 0
    good = obs_at(world, world.state(3, 0, MODE_V), switched=True)
    user.act(good, rng)
    user.act(obs_at(world, world.state(3, 0, MODE_V), switched=False), rng)  # no switch
    assert user.good_switches == 1
    assert user.trust == 0.5


def test_contextual_user_fights_on_slow_cells_only() -> None:
    world = World(parse_map("S.~.\n###.\n...1\n"))
    user = ContextualUser(rho_slow=1.0, rho_early=0.0, rho_ok=0.0)
    user.begin_trial(world, 0)
    slow = world.state(2, 0, MODE_V)
    assert world.cell_type[slow] == SLOW
    assert rotate_rate(user, obs_at(world, slow, switched=True), 200, 0) == 1.0
    fast = world.state(3, 0, MODE_V)  # the corner: a timely switch on a fast cell
    p_rot = float(user.policy(obs_at(world, fast, switched=True))[ROTATE])
    assert rotate_rate(user, obs_at(world, fast, switched=True), 2000, 1) < p_rot + 0.02
    # early switches have their own rate
    early_user = ContextualUser(rho_slow=0.0, rho_early=1.0, rho_ok=0.0)
    early_user.begin_trial(world, 0)
    early = obs_at(world, world.state(0, 0, MODE_V), switched=True)  # 3 moves to go in H
    assert early_user.switch_was_early(early)
    assert rotate_rate(early_user, early, 100, 2) == 1.0


def test_resolve_population_loads_module_class_names() -> None:
    cls = resolve_population(f"{PLUGIN}:GreedyUser")
    assert cls.__name__ == "GreedyUser"
    assert cls.__module__ == PLUGIN
    user = make_user(f"{PLUGIN}:GreedyUser", beta=5.0)
    assert user.beta == 5.0
    world = World(load_map("open"))
    model = UserModel(world, soft_values(world, beta=3.0))
    log = run_episode(world, user, 1, Assistant(world, "direct"), model, np.random.default_rng(0))
    assert log.reached
    # greedy: the shortest route (8 up, 4 right, one rotation), no wasted input
    assert log.n_steps == 13
    assert cls is GreedyUser


def test_resolve_population_rejects_unknown_names() -> None:
    valid = "boltzmann, stubborn, adaptive, confused, contextual"
    with pytest.raises(ValueError, match=f"unknown population 'nope'; valid: {valid}"):
        resolve_population("nope")
    with pytest.raises(ValueError, match="cannot load population") as err:
        resolve_population("no_such_module_xyz:User")
    assert valid in str(err.value)
    with pytest.raises(ValueError, match="cannot load population"):
        resolve_population(f"{PLUGIN}:Missing")
    with pytest.raises(ValueError, match="not a class with begin_trial, act and end_trial"):
        resolve_population(f"{PLUGIN}:NotAUser")
    with pytest.raises(ValueError, match="not a class"):
        resolve_population(f"{PLUGIN}:GREEDY_INSTANCE")


def test_user_parameters_are_validated() -> None:
    with pytest.raises(ValueError, match=r"beta must be in \(0, 1000\]"):
        BoltzmannUser(beta=0.0)
    with pytest.raises(ValueError, match="rho must be in"):
        StubbornUser(rho=1.5)
    with pytest.raises(ValueError, match="decay must be in"):
        AdaptiveUser(decay=0.0)
    with pytest.raises(ValueError, match="beta must be a number, got True"):
        BoltzmannUser(beta=True)
    with pytest.raises(ValueError, match="rho must be a number"):
        StubbornUser(rho="0.5")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="q must be in"):
        ConfusedUser(q=-0.1)
    with pytest.raises(ValueError, match="rho_slow must be in"):
        ContextualUser(rho_slow=2.0)
    with pytest.raises(ValueError, match="goal must be 0..2"):
        BoltzmannUser().begin_trial(World(load_map("open")), 3)


def test_boltzmann_user_samples_its_own_p_me() -> None:
    world = World(parse_map("S..\n...\n..1\n"))
    user = BoltzmannUser(beta=1.5)
    user.begin_trial(world, 0)
    obs = obs_at(world, world.start_state, switched=False, last=-1, step=0)
    p = np.exp(soft_values(world, beta=1.5).log_policy[0, world.start_state])
    assert np.allclose(user.policy(obs), p)
    rng = np.random.default_rng(0)
    n = 5000
    counts = np.bincount([user.act(obs, rng) for _ in range(n)], minlength=5) / n
    assert np.max(np.abs(counts - p)) < 4 * np.sqrt(0.25 / n)


def _owner_rate(user: OwnerUser, history: list[int], obs: Observation, n: int, seed: int) -> float:
    """ROTATE rate of the owner's next input after its own inputs ``history`` (oldest
    first) and the observation ``obs``."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        user._inputs = list(history)
        out.append(user.act(obs, rng) == ROTATE)
    return float(np.mean(out))


def test_owner_fights_a_switch_after_its_own_rotation_two_or_three_inputs_back() -> None:
    world = World(parse_map(L_CORRIDOR))
    user = OwnerUser(rho_own=1.0, rho_ok=0.0)
    user.begin_trial(world, 0)
    # the rule on hand-built histories (most recent first: recent[0] preceded the switch)
    assert user.fight_rate([RIGHT, ROTATE, RIGHT]) == 1.0  # 2 back
    assert user.fight_rate([RIGHT, RIGHT, ROTATE]) == 1.0  # 3 back
    assert user.fight_rate([ROTATE]) == 1.0  # 1 back
    assert user.fight_rate([RIGHT, RIGHT, RIGHT, ROTATE]) == 0.0  # 4 back: forgotten
    assert user.fight_rate([]) == 0.0
    assert OwnerUser(window=2, rho_ok=0.0).fight_rate([RIGHT, RIGHT, ROTATE]) == 0.0
    # and in act: a good switch at the corner, which boltzmann would hardly undo
    corner = obs_at(world, world.state(3, 0, MODE_V), switched=True)
    p_rot = float(user.policy(corner)[ROTATE])
    assert p_rot < 0.05
    assert _owner_rate(user, [ROTATE, RIGHT, RIGHT], corner, 100, 0) == 1.0  # 3 back
    assert _owner_rate(user, [RIGHT, ROTATE, RIGHT], corner, 100, 1) == 1.0  # 2 back
    assert _owner_rate(user, [ROTATE, RIGHT, RIGHT, RIGHT], corner, 2000, 2) < p_rot + 0.02
    # no switch: the rule plays no part
    quiet = obs_at(world, corner.state, switched=False)
    assert _owner_rate(user, [RIGHT, ROTATE, RIGHT], quiet, 2000, 3) < 0.05
    # it remembers its own inputs within a trial, and forgets them at the next
    user._inputs = []
    user.act(obs_at(world, corner.state, switched=False), np.random.default_rng(4))
    assert len(user._inputs) == 1
    user.end_trial(reached=False)
    user.begin_trial(world, 0)
    assert user._inputs == []
    with pytest.raises(ValueError, match="window"):
        OwnerUser(window=4)


def test_the_rule_aware_oracle_switches_only_where_the_owner_accepts() -> None:
    from server.engine.assist import RuleAwareOracle
    from server.engine.history import encode_step, push_context
    from server.engine.world import KEEP, MOVED, ROTATED

    world = World(load_map("maze"))
    timeopt = Assistant(world, "timeopt")
    oracle = RuleAwareOracle(world, OwnerUser().fight_rate)
    never = RuleAwareOracle(world, lambda recent: 0.0)
    b = np.full(world.n_goals, 1.0 / world.n_goals)
    own = push_context(0, encode_step(ROTATE, ROTATED, KEEP), 2)
    seen = 0
    for s in range(world.n_states):
        for u in (LEFT, RIGHT):
            if world.effect[s, u] != MOVED:  # moves only
                continue
            s1 = int(world.next_state[s, u])
            if world.goal_at[s1] >= 0:
                continue
            t = timeopt.decide(s1, 0, u, MOVED, b)
            # a rule that never fights is timeopt
            assert never.decide(s1, 0, u, MOVED, b).action == t.action
            if t.action == SWITCH:
                seen += 1
                # its own rotation one step before (2 back): fought with 0.9, so no switch
                assert oracle.decide(s1, own, u, MOVED, b).action != SWITCH
                # nothing of its own in memory: fought with 0.05, still worth it
                assert oracle.decide(s1, 0, u, MOVED, b).action == SWITCH
    assert seen > 0
