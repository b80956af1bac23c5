"""One episode of assisted teleoperation and its record."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.assist import Assistant
from server.engine.episode import FIGHT_WINDOW, EpisodeLog, count_fights, run_episode
from server.engine.maps import load_map, parse_map
from server.engine.predictor import UserModel
from server.engine.users import BoltzmannUser, StubbornUser
from server.engine.values import soft_values
from server.engine.world import KEEP, RIGHT, ROTATE, SWITCH, UP, World, WorldConfig

ARRAYS = ("states", "inputs", "effects", "actions", "beliefs", "q", "cost", "time")


def play(
    world: World, condition: str, seed: int, *, user: object | None = None, goal: int = 0
) -> EpisodeLog:
    model = UserModel(world, soft_values(world, beta=3.0), version=7)
    assistant = Assistant(world, condition, model=model if condition == "prior" else None)
    u = user if user is not None else StubbornUser(rho=0.5)
    return run_episode(world, u, goal, assistant, model, np.random.default_rng(seed))


def test_same_seed_same_episode_other_seed_differs() -> None:
    world = World(load_map("corridors"))
    a = play(world, "prior", 11)
    b = play(world, "prior", 11)
    for name in ARRAYS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.reached == b.reached
    c = play(world, "prior", 12)
    assert any(
        getattr(a, n).shape != getattr(c, n).shape
        or not np.array_equal(getattr(a, n), getattr(c, n))
        for n in ("states", "inputs")
    )


def test_the_log_is_consistent_with_the_world() -> None:
    cfg = WorldConfig(t_auto=0.5, t_slow=2.5, w_time=2.0, w_input=0.75)
    world = World(load_map("swamps"), cfg)
    log = play(world, "timeopt", 3, goal=2)
    T = log.n_steps
    assert log.reached
    assert log.condition == "timeopt"
    assert log.model_version == 7
    assert log.states[0] == world.start_state
    assert log.beliefs.shape == (T + 1, world.n_goals)
    assert log.q.shape == (T, 2)
    assert log.belief_max.shape == (T,)
    for t in range(T):
        s, u, a = int(log.states[t]), int(log.inputs[t]), int(log.actions[t])
        assert log.effects[t] == world.effect[s, u]
        s1 = int(world.next_state[s, u])
        want_cost = world.cost[s, u] + (cfg.switch_cost if a == SWITCH else 0.0)
        want_time = world.time[s, u] + (cfg.t_auto if a == SWITCH else 0.0)
        assert log.cost[t] == pytest.approx(want_cost)
        assert log.time[t] == pytest.approx(want_time)
        if t + 1 < T:
            assert log.states[t + 1] == (world.switched[s1] if a == SWITCH else s1)
    # the last input enters the goal, and the robot keeps after it
    assert world.goal_at[world.next_state[log.states[-1], log.inputs[-1]]] == 2
    assert log.actions[-1] == KEEP
    assert tuple(log.q[-1]) == (0.0, 0.0)
    # the switch cost shows up in a step with a switch
    sw = np.flatnonzero(log.actions == SWITCH)
    assert sw.size > 0
    t = int(sw[0])
    assert log.cost[t] == pytest.approx(
        world.cost[log.states[t], log.inputs[t]] + cfg.w_time * cfg.t_auto
    )


def test_stats_totals_are_sums_of_the_steps() -> None:
    world = World(load_map("corridors"), WorldConfig(t_auto=0.7))
    log = play(world, "timeopt", 5, user=StubbornUser(rho=0.9), goal=0)
    st = log.stats()
    assert st.user_cost == pytest.approx(float(log.cost.sum()))
    assert st.time == pytest.approx(float(log.time.sum()))
    assert st.inputs == log.n_steps
    assert st.rotations == int(np.sum(log.inputs == ROTATE))
    assert st.switches == int(np.sum(log.actions == SWITCH))
    assert st.fights == count_fights(log.inputs, log.actions)
    assert st.reached == log.reached
    # recomputed from the world's tables: user inputs plus the automatic switches
    base = float(world.cost[log.states, log.inputs].sum())
    assert st.user_cost == pytest.approx(base + st.switches * world.config.switch_cost)
    assert st.time == pytest.approx(
        float(world.time[log.states, log.inputs].sum()) + st.switches * 0.7
    )
    assert st.switches > 0
    assert st.fights > 0  # a stubborn user with rho = 0.9 fights some of them


def test_direct_never_switches() -> None:
    world = World(load_map("corridors"))
    log = play(world, "direct", 2, user=BoltzmannUser())
    assert log.reached
    assert not np.any(log.actions == SWITCH)
    assert log.stats().fights == 0
    assert np.all(log.q == 0.0)


def test_step_limit_ends_the_episode_as_a_failure() -> None:
    world = World(load_map("maze"), WorldConfig(max_steps=5))
    log = play(world, "direct", 0, user=BoltzmannUser())
    assert not log.reached
    assert log.n_steps == 5
    assert not log.stats().reached
    log = run_episode(
        World(load_map("maze")),
        BoltzmannUser(),
        0,
        Assistant(world, "direct"),
        UserModel(world, soft_values(world, beta=3.0)),
        np.random.default_rng(0),
        max_steps=3,
    )
    assert log.n_steps == 3
    assert not log.reached


def test_passing_another_goal_rules_it_out() -> None:
    # goal 1 lies on the way to goal 2: a user bound for 2 walks over it
    world = World(parse_map("S.1.2\n"))
    log = play(world, "direct", 0, user=BoltzmannUser(beta=5.0), goal=1)
    assert log.reached
    over = [
        t
        for t in range(log.n_steps)
        if world.goal_at[world.next_state[log.states[t], log.inputs[t]]] == 0
    ]
    assert over
    assert np.all(log.beliefs[over[0] + 1 :, 0] == 0.0)
    assert log.beliefs[-1, 1] == 1.0


@pytest.mark.parametrize(
    ("inputs", "actions", "fights"),
    [
        ([RIGHT, ROTATE], [SWITCH, KEEP], 1),
        ([RIGHT, UP, ROTATE], [SWITCH, KEEP, KEEP], 1),  # within the window
        ([RIGHT, UP, UP, ROTATE], [SWITCH, KEEP, KEEP, KEEP], 0),  # too late
        ([ROTATE, ROTATE], [KEEP, KEEP], 0),  # the user's own rotations
        ([RIGHT, ROTATE, ROTATE], [SWITCH, KEEP, KEEP], 1),  # one switch, one fight
        ([ROTATE, ROTATE], [SWITCH, SWITCH], 1),  # fought, and switched again
        ([RIGHT, ROTATE, RIGHT, ROTATE], [SWITCH, KEEP, SWITCH, KEEP], 2),
        ([], [], 0),
    ],
)
def test_count_fights(inputs: list[int], actions: list[int], fights: int) -> None:
    assert FIGHT_WINDOW == 2
    got = count_fights(np.asarray(inputs, dtype=np.intp), np.asarray(actions, dtype=np.intp))
    assert got == fights
