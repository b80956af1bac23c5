"""The modal-control grid world compiled to transition tables (ALGORITHMS.md section 1).

State index ``s = (y * width + x) * 2 + m`` with ``m`` in {MODE_H, MODE_V}. User inputs are
``LEFT, RIGHT, UP, DOWN, ROTATE``; assistance actions are ``KEEP, SWITCH``. Every table is
indexed ``[s, u]``. Times are in the world's time unit (one fast cell = ``t_fast``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .maps import MODE_H, MODE_V, SLOW, WALL, GridMap

__all__ = [
    "ACTION_NAMES",
    "BLOCKED",
    "DOWN",
    "EFFECT_NAMES",
    "INPUT_NAMES",
    "KEEP",
    "LEFT",
    "MODE_H",
    "MODE_V",
    "MOVED",
    "N_ACTIONS",
    "N_INPUTS",
    "RIGHT",
    "ROTATE",
    "ROTATED",
    "SWITCH",
    "UP",
    "WRONG_AXIS",
    "StepResult",
    "World",
    "WorldConfig",
]

LEFT, RIGHT, UP, DOWN, ROTATE = 0, 1, 2, 3, 4
N_INPUTS = 5
INPUT_NAMES = ("left", "right", "up", "down", "rotate")
KEEP, SWITCH = 0, 1
N_ACTIONS = 2
ACTION_NAMES = ("keep", "switch")
# What an input did: moved one cell; a key along the other axis (a wasted input);
# blocked by a wall or the grid's edge; toggled the mode.
MOVED, WRONG_AXIS, BLOCKED, ROTATED = 0, 1, 2, 3
EFFECT_NAMES = ("moved", "wrong_axis", "blocked", "rotated")

_DELTA = {LEFT: (-1, 0), RIGHT: (1, 0), UP: (0, -1), DOWN: (0, 1)}
_AXIS_MODE = {LEFT: MODE_H, RIGHT: MODE_H, UP: MODE_V, DOWN: MODE_V}


@dataclass(frozen=True)
class WorldConfig:
    """Every constant of the world and its cost (ALGORITHMS.md section 1).

    ``t_*`` are durations of effects; ``t_noop`` is the time of an input that does
    nothing (wrong axis, or into a wall): the press itself takes a moment. It must be
    positive for the soft values to exist at beta = 1 (with zero time a corner's three
    dead keys cost 1 each and 3 exp(-1) > 1: the entropy of pressing them wins).
    The cost of a user input is ``w_time * time + w_input``; of an automatic switch
    ``w_time * t_auto``.
    ``max_steps`` is the number of user inputs after which an episode fails.
    """

    t_fast: float = 1.0
    t_slow: float = 3.0
    t_rot: float = 1.0
    t_auto: float = 1.0
    t_noop: float = 1.0
    w_time: float = 1.0
    w_input: float = 1.0
    max_steps: int = 400

    def __post_init__(self) -> None:
        for name in ("t_fast", "t_slow", "t_rot", "t_auto", "t_noop", "w_time", "w_input"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise ValueError(f"WorldConfig.{name} must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"WorldConfig.{name} must be finite and >= 0, got {value!r}")
        if self.t_fast <= 0:
            raise ValueError(f"WorldConfig.t_fast must be > 0, got {self.t_fast!r}")
        if self.w_input <= 0 and self.w_time <= 0:
            raise ValueError("WorldConfig: w_time and w_input cannot both be 0")
        if not isinstance(self.max_steps, int) or isinstance(self.max_steps, bool):
            raise ValueError(f"WorldConfig.max_steps must be an integer, got {self.max_steps!r}")
        if self.max_steps < 1:
            raise ValueError(f"WorldConfig.max_steps must be >= 1, got {self.max_steps}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def switch_cost(self) -> float:
        """Cost of one automatic switch, ``C_r(SWITCH) = w_time * t_auto``."""
        return self.w_time * self.t_auto


@dataclass(frozen=True)
class StepResult:
    state: int
    effect: int
    time: float
    cost: float


class World:
    """A map plus a config, compiled to read-only tables.

    Attributes (S = number of states = 2 * height * width, G = number of goals):
      next_state[s, u]  int   T(s, D(u))
      effect[s, u]      int   MOVED / WRONG_AXIS / BLOCKED / ROTATED
      time[s, u]        float duration of the effect
      cost[s, u]        float w_time * time + w_input
      switched[s]       int   s with its mode toggled
      goal_mask[g, s]   bool  s lies on goal g's cell (either mode)
      goal_at[s]        int   index of the goal on s's cell, -1 if none
      cell_type[s]      int   FAST / SLOW / WALL
      valid[s]          bool  s is not inside a wall
    """

    def __init__(self, grid: GridMap, config: WorldConfig | None = None) -> None:
        self.map = grid
        self.config = config if config is not None else WorldConfig()
        cfg = self.config
        h, w = grid.height, grid.width
        self.height, self.width = h, w
        self.n_states = 2 * h * w
        self.n_goals = grid.n_goals
        cells = np.asarray(grid.cells, dtype=np.int8)

        s_idx = np.arange(self.n_states)
        cell = s_idx // 2
        mode = s_idx % 2
        xs, ys = cell % w, cell // w
        next_state = np.repeat(s_idx[:, None], N_INPUTS, axis=1)
        effect = np.full((self.n_states, N_INPUTS), BLOCKED, dtype=np.int8)
        time = np.full((self.n_states, N_INPUTS), cfg.t_noop, dtype=np.float64)
        enter_time = np.where(cells == SLOW, cfg.t_slow, cfg.t_fast).astype(np.float64)
        for u, (dx, dy) in _DELTA.items():
            nx, ny = xs + dx, ys + dy
            inside = (nx >= 0) & (nx < w) & (ny >= 0) & (ny < h)
            nxc, nyc = np.clip(nx, 0, w - 1), np.clip(ny, 0, h - 1)
            free = inside & (cells[nyc, nxc] != WALL)
            on_axis = mode == _AXIS_MODE[u]
            moves = on_axis & free
            next_state[moves, u] = ((nyc * w + nxc) * 2 + mode)[moves]
            time[moves, u] = enter_time[nyc, nxc][moves]
            effect[moves, u] = MOVED
            effect[~on_axis, u] = WRONG_AXIS
        next_state[:, ROTATE] = s_idx ^ 1
        effect[:, ROTATE] = ROTATED
        time[:, ROTATE] = cfg.t_rot

        self.next_state: NDArray[np.intp] = next_state.astype(np.intp)
        self.effect: NDArray[np.int8] = effect
        self.time: NDArray[np.float64] = time
        self.cost: NDArray[np.float64] = cfg.w_time * time + cfg.w_input
        self.switched: NDArray[np.intp] = (s_idx ^ 1).astype(np.intp)
        self.cell_type: NDArray[np.int8] = cells.reshape(-1)[cell]
        self.valid: NDArray[np.bool_] = self.cell_type != WALL
        goal_mask = np.zeros((self.n_goals, self.n_states), dtype=bool)
        goal_at = np.full(self.n_states, -1, dtype=np.intp)
        for g, (gx, gy) in enumerate(grid.goals):
            c = gy * w + gx
            goal_mask[g, 2 * c : 2 * c + 2] = True
            goal_at[2 * c : 2 * c + 2] = g
        self.goal_mask: NDArray[np.bool_] = goal_mask
        self.goal_at: NDArray[np.intp] = goal_at
        self.start_state = self.state(grid.start[0], grid.start[1], grid.start_mode)
        for arr in (
            self.next_state,
            self.effect,
            self.time,
            self.cost,
            self.switched,
            self.cell_type,
            self.valid,
            self.goal_mask,
            self.goal_at,
        ):
            arr.flags.writeable = False
        self.key = (grid.digest(), tuple(sorted(cfg.to_dict().items())))

    # Equal maps and configs are equal worlds: the per-map caches (values.py) then hit for
    # a World rebuilt elsewhere, e.g. per request in the server.
    def __eq__(self, other: object) -> bool:
        return isinstance(other, World) and other.key == self.key

    def __hash__(self) -> int:
        return hash(self.key)

    def state(self, x: int, y: int, mode: int) -> int:
        if not (0 <= x < self.width and 0 <= y < self.height) or mode not in (MODE_H, MODE_V):
            raise ValueError(
                f"no state ({x}, {y}, {mode}): x in 0..{self.width - 1}, "
                f"y in 0..{self.height - 1}, mode 0 (H) or 1 (V)"
            )
        return (y * self.width + x) * 2 + mode

    def coords(self, s: int) -> tuple[int, int, int]:
        """(x, y, mode) of state ``s``."""
        cell, mode = divmod(int(s), 2)
        return cell % self.width, cell // self.width, mode

    def step(self, s: int, u: int) -> StepResult:
        """Apply user input ``u`` at state ``s`` by direct teleoperation."""
        if not 0 <= u < N_INPUTS:
            raise ValueError(f"unknown input {u!r}: valid are 0..4 ({', '.join(INPUT_NAMES)})")
        return StepResult(
            int(self.next_state[s, u]),
            int(self.effect[s, u]),
            float(self.time[s, u]),
            float(self.cost[s, u]),
        )

    def goal_state_index(self, s: int) -> int:
        """Goal whose cell ``s`` lies on, or -1."""
        return int(self.goal_at[s])

    def __repr__(self) -> str:
        return f"World({self.map.name!r}, {self.width}x{self.height}, goals={self.n_goals})"
