"""Transitions, times and costs of the modal-control grid world (ALGORITHMS.md section 1)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from server.engine.maps import FAST, MODE_H, MODE_V, SLOW, WALL, parse_map
from server.engine.world import (
    BLOCKED,
    DOWN,
    LEFT,
    MOVED,
    N_INPUTS,
    RIGHT,
    ROTATE,
    ROTATED,
    UP,
    WRONG_AXIS,
    World,
    WorldConfig,
)

# 4 wide, 3 high. Row 0: S . ~ 1   row 1: . # . .   row 2: ~ . . 2
SMALL = "S.~1\n.#..\n~..2\n"


def small_world(config: WorldConfig | None = None) -> World:
    return World(parse_map(SMALL), config)


def test_cell_types_follow_the_map() -> None:
    w = small_world()
    assert w.n_states == 2 * 4 * 3
    assert w.cell_type[w.state(2, 0, MODE_H)] == SLOW
    assert w.cell_type[w.state(1, 1, MODE_V)] == WALL
    assert w.cell_type[w.state(0, 0, MODE_V)] == FAST
    assert not w.valid[w.state(1, 1, MODE_H)]
    assert w.valid.sum() == 2 * 11


@pytest.mark.parametrize(
    ("mode", "u", "dest"),
    [
        (MODE_H, RIGHT, (2, 1)),
        (MODE_H, LEFT, (0, 1)),
        (MODE_V, UP, (1, 0)),
        (MODE_V, DOWN, (1, 2)),
    ],
)
def test_key_along_the_modes_axis_moves_one_cell(mode: int, u: int, dest: tuple[int, int]) -> None:
    # A 3x3 open map; the robot sits in the middle (1, 1).
    w = World(parse_map("1..\n.S.\n...\n"))
    s = w.state(1, 1, mode)
    r = w.step(s, u)
    assert r.effect == MOVED
    assert w.coords(r.state) == (*dest, mode)


@pytest.mark.parametrize(
    ("mode", "u"), [(MODE_H, UP), (MODE_H, DOWN), (MODE_V, LEFT), (MODE_V, RIGHT)]
)
def test_key_along_the_other_axis_is_wrong_axis_and_keeps_the_state(mode: int, u: int) -> None:
    w = World(parse_map("1..\n.S.\n...\n"))
    s = w.state(1, 1, mode)
    r = w.step(s, u)
    assert r.effect == WRONG_AXIS
    assert r.state == s
    assert r.time == w.config.t_noop


def test_walls_and_the_grid_edge_block() -> None:
    w = small_world()
    # (1, 0) has a wall below it; (0, 0) is on the left and top edges.
    below_wall = w.state(1, 0, MODE_V)
    assert w.step(below_wall, DOWN).effect == BLOCKED
    assert w.step(below_wall, DOWN).state == below_wall
    corner_h, corner_v = w.state(0, 0, MODE_H), w.state(0, 0, MODE_V)
    assert w.step(corner_h, LEFT).effect == BLOCKED
    assert w.step(corner_h, LEFT).state == corner_h
    assert w.step(corner_v, UP).effect == BLOCKED
    assert w.step(corner_v, UP).state == corner_v
    # the right edge and the bottom edge
    right = w.state(3, 1, MODE_H)
    assert w.step(right, RIGHT).effect == BLOCKED
    bottom = w.state(2, 2, MODE_V)
    assert w.step(bottom, DOWN).effect == BLOCKED
    # entering the wall from the side
    beside = w.state(2, 1, MODE_H)
    assert w.step(beside, LEFT).effect == BLOCKED
    assert w.step(beside, LEFT).state == beside
    # but the other direction moves
    assert w.step(beside, RIGHT).effect == MOVED


def test_rotate_toggles_the_mode_and_keeps_the_cell() -> None:
    w = small_world()
    for x, y in [(0, 0), (2, 0), (3, 2)]:
        for m in (MODE_H, MODE_V):
            s = w.state(x, y, m)
            r = w.step(s, ROTATE)
            assert r.effect == ROTATED
            assert w.coords(r.state) == (x, y, 1 - m)
            assert w.switched[s] == r.state
            assert w.step(r.state, ROTATE).state == s


def test_times_and_costs_of_each_effect() -> None:
    cfg = WorldConfig(t_fast=1.0, t_slow=3.5, t_rot=0.7, t_noop=0.3, w_time=2.0, w_input=0.5)
    w = small_world(cfg)
    s = w.state(1, 0, MODE_H)
    cases = {
        RIGHT: 3.5,  # into the slow cell (2, 0)
        LEFT: 1.0,  # into the fast start cell
        ROTATE: 0.7,
        UP: 0.3,  # wrong axis
        DOWN: 0.3,
    }
    for u, t in cases.items():
        r = w.step(s, u)
        assert r.time == pytest.approx(t)
        assert r.cost == pytest.approx(cfg.w_time * t + cfg.w_input)
    blocked = w.step(w.state(0, 0, MODE_H), LEFT)
    assert blocked.effect == BLOCKED
    assert blocked.time == pytest.approx(0.3)
    # the time of a move is the time of the cell entered, not the one left
    leave_slow = w.step(w.state(2, 0, MODE_H), LEFT)
    assert leave_slow.effect == MOVED
    assert leave_slow.time == pytest.approx(1.0)
    assert np.allclose(w.cost, cfg.w_time * w.time + cfg.w_input)
    assert cfg.switch_cost == pytest.approx(cfg.w_time * cfg.t_auto)


def test_default_times() -> None:
    w = small_world()
    cfg = w.config
    assert (cfg.t_fast, cfg.t_slow, cfg.t_rot, cfg.t_auto, cfg.t_noop) == (1, 3, 1, 1, 1)
    assert w.step(w.state(1, 0, MODE_H), RIGHT).time == 3.0
    assert w.step(w.state(1, 0, MODE_H), RIGHT).cost == 4.0
    assert w.step(w.state(1, 0, MODE_H), LEFT).cost == 2.0


def test_step_rejects_an_unknown_input() -> None:
    w = small_world()
    with pytest.raises(ValueError, match="unknown input 5"):
        w.step(0, N_INPUTS)
    with pytest.raises(ValueError, match="unknown input -1"):
        w.step(0, -1)


@pytest.mark.parametrize(
    "field", ["t_fast", "t_slow", "t_rot", "t_auto", "t_noop", "w_time", "w_input"]
)
@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), "1", None, True])
def test_world_config_rejects_bad_numbers_naming_the_field(field: str, bad: Any) -> None:
    with pytest.raises(ValueError, match=rf"WorldConfig\.{field}\b"):
        WorldConfig(**{field: bad})


@pytest.mark.parametrize("bad", [0, -3, 2.5, "10", True])
def test_world_config_rejects_bad_max_steps(bad: Any) -> None:
    with pytest.raises(ValueError, match=r"WorldConfig\.max_steps"):
        WorldConfig(max_steps=bad)


def test_world_config_rejects_zero_fast_time_and_zero_weights() -> None:
    with pytest.raises(ValueError, match="t_fast"):
        WorldConfig(t_fast=0.0)
    with pytest.raises(ValueError, match="w_time and w_input"):
        WorldConfig(w_time=0.0, w_input=0.0)
    # either weight alone may be zero; max_steps 1 is the smallest valid limit
    assert WorldConfig(w_time=0.0).w_input == 1.0
    assert WorldConfig(w_input=0.0, max_steps=1).max_steps == 1
    assert math.isclose(WorldConfig(t_auto=0.0).switch_cost, 0.0)


def test_goal_mask_and_goal_at() -> None:
    w = small_world()
    assert w.n_goals == 2
    assert w.goal_mask.shape == (2, w.n_states)
    for g, (x, y) in enumerate([(3, 0), (3, 2)]):
        on = {w.state(x, y, MODE_H), w.state(x, y, MODE_V)}
        assert set(np.flatnonzero(w.goal_mask[g]).tolist()) == on
        for s in on:
            assert w.goal_at[s] == g
            assert w.goal_state_index(s) == g
    assert (w.goal_at >= 0).sum() == 4
    assert w.goal_state_index(w.start_state) == -1
    assert w.coords(w.start_state) == (0, 0, MODE_H)


def test_start_mode_from_the_map() -> None:
    w = World(parse_map("; mode: V\nS.1\n"))
    assert w.coords(w.start_state) == (0, 0, MODE_V)


def test_state_and_coords_round_trip() -> None:
    w = small_world()
    seen = set()
    for y in range(w.height):
        for x in range(w.width):
            for m in (MODE_H, MODE_V):
                s = w.state(x, y, m)
                assert 0 <= s < w.n_states
                assert w.coords(s) == (x, y, m)
                seen.add(s)
    assert seen == set(range(w.n_states))


@pytest.mark.parametrize(("x", "y", "m"), [(-1, 0, 0), (4, 0, 0), (0, 3, 0), (0, -1, 1), (0, 0, 2)])
def test_state_rejects_outside_coordinates(x: int, y: int, m: int) -> None:
    w = small_world()
    with pytest.raises(ValueError, match=rf"no state \({x}, {y}, {m}\)"):
        w.state(x, y, m)


def test_tables_are_read_only() -> None:
    w = small_world()
    with pytest.raises(ValueError, match="read-only"):
        w.next_state[0, 0] = 1
    with pytest.raises(ValueError, match="read-only"):
        w.cost[0, 0] = 0.0
