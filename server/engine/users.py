"""Simulated users: the brains of the bots (ALGORITHMS.md section 7).

A simulated user sees what a player sees (the map, its own goal, the robot's cell and
mode, whether the system just switched the mode) and returns one of the five inputs.
One instance is one participant: it lives across the trials it plays, so users who adapt
carry their experience from trial to trial. Interface (see docs/users.md)::

    user = SomeUser(**params)
    user.begin_trial(world, goal)          # goal: index into world.map.goals
    u = user.act(obs, rng)                 # obs: Observation; rng: np.random.Generator
    user.end_trial(reached=True)

Plug in your own class as ``"module:Class"``.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from .maps import SLOW
from .values import SoftValues, Takeover, soft_values, takeover_values
from .world import DOWN, LEFT, MODE_H, N_INPUTS, RIGHT, ROTATE, UP, World

__all__ = [
    "POPULATIONS",
    "AdaptiveUser",
    "BoltzmannUser",
    "ConfusedUser",
    "ContextualUser",
    "Observation",
    "OwnerUser",
    "SimulatedUser",
    "StubbornUser",
    "make_user",
    "resolve_population",
]


@dataclass(frozen=True, slots=True)
class Observation:
    """What the player sees before an input. ``auto_switched``: the system switched the
    mode right after the player's previous input; ``last_input`` is -1 at a trial's start."""

    state: int
    x: int
    y: int
    mode: int
    auto_switched: bool
    last_input: int
    step: int


def _real(name: str, value: object, low: float, high: float, *, open_low: bool = False) -> float:
    """A parameter that must be a real number in [low, high] (or (low, high])."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    ok = (low < v if open_low else low <= v) and v <= high
    if not ok or v != v:
        lo = "(" if open_low else "["
        raise ValueError(f"{name} must be in {lo}{low:g}, {high:g}], got {value!r}")
    return v


class SimulatedUser:
    """Base class: a Boltzmann-rational teleoperator with its own ``beta``."""

    name: ClassVar[str] = "base"

    def __init__(self, *, beta: float = 3.0) -> None:
        # soft values exist for beta > ln(5)/2 with the default costs; 1000 is deterministic
        self.beta = _real("beta", beta, 0.0, 1000.0, open_low=True)
        self.trials_played = 0
        self._world: World | None = None
        self._goal = 0
        self._values: SoftValues | None = None
        self._takeover: Takeover | None = None

    # -- lifecycle ----------------------------------------------------------------------
    def begin_trial(self, world: World, goal: int) -> None:
        if not 0 <= goal < world.n_goals:
            raise ValueError(f"goal must be 0..{world.n_goals - 1}, got {goal}")
        self._world = world
        self._goal = goal
        self._values = soft_values(world, beta=self.beta)
        self._takeover = takeover_values(world)

    def end_trial(self, *, reached: bool) -> None:
        self.trials_played += 1

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        return self._sample(self.policy(obs), rng)

    # -- helpers for subclasses ------------------------------------------------------
    def policy(self, obs: Observation) -> NDArray[np.float64]:
        """p_me(. | s, own goal) with the user's own beta."""
        assert self._values is not None, "begin_trial() first"
        p: NDArray[np.float64] = np.exp(self._values.log_policy[self._goal, obs.state])
        return p

    @property
    def world(self) -> World:
        assert self._world is not None, "begin_trial() first"
        return self._world

    @property
    def goal(self) -> int:
        return self._goal

    def switch_was_good(self, obs: Observation) -> bool:
        """The new mode is a best mode for my goal here."""
        assert self._takeover is not None
        return bool(self._takeover.mode_good[self._goal, obs.state])

    def switch_was_early(self, obs: Observation) -> bool:
        """The mode I had still had 2+ moves to go before I needed to turn."""
        assert self._takeover is not None
        old = int(self.world.switched[obs.state])
        return bool(self._takeover.turn[self._goal, old] >= 2)

    @staticmethod
    def _sample(p: NDArray[np.float64], rng: np.random.Generator) -> int:
        c = np.cumsum(p)
        return int(min(np.searchsorted(c, rng.random() * c[-1], side="right"), N_INPUTS - 1))


class BoltzmannUser(SimulatedUser):
    """Samples p_me with its own beta: the prior is right about this user."""

    name = "boltzmann"


class StubbornUser(SimulatedUser):
    """Undoes each automatic switch with probability ``rho``, else acts as boltzmann."""

    name = "stubborn"

    def __init__(self, *, beta: float = 3.0, rho: float = 0.8) -> None:
        super().__init__(beta=beta)
        self.rho = _real("rho", rho, 0.0, 1.0)

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        if obs.auto_switched and rng.random() < self.rho:
            return ROTATE
        return super().act(obs, rng)


class AdaptiveUser(SimulatedUser):
    """Starts stubborn; each switch that put it in a good mode makes it trust the system:
    its probability of undoing a switch and of rotating by itself both shrink by
    ``decay`` per good switch, across trials."""

    name = "adaptive"

    def __init__(self, *, beta: float = 3.0, rho: float = 0.8, decay: float = 0.75) -> None:
        super().__init__(beta=beta)
        self.rho0 = _real("rho", rho, 0.0, 1.0)
        self.decay = _real("decay", decay, 0.0, 1.0, open_low=True)
        self.good_switches = 0

    @property
    def trust(self) -> float:
        """1 - decay ** (good switches seen): 0 for a new participant."""
        return 1.0 - self.decay**self.good_switches

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        if obs.auto_switched:
            good = self.switch_was_good(obs)
            if rng.random() < self.rho0 * (1.0 - self.trust):
                if good:
                    self.good_switches += 1
                return ROTATE
            if good:
                self.good_switches += 1
        p = self.policy(obs).copy()
        p[ROTATE] *= 1.0 - self.trust
        return self._sample(p / p.sum(), rng)


class ConfusedUser(SimulatedUser):
    """After an automatic switch, with probability ``q`` presses the key it meant to
    press in the old mode (now along the wrong axis), then carries on."""

    name = "confused"

    def __init__(self, *, beta: float = 3.0, q: float = 0.5) -> None:
        super().__init__(beta=beta)
        self.q = _real("q", q, 0.0, 1.0)

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        if obs.auto_switched and rng.random() < self.q:
            old_state = int(self.world.switched[obs.state])
            assert self._values is not None
            lp = self._values.log_policy[self.goal, old_state]
            keys = (LEFT, RIGHT) if obs.mode != MODE_H else (UP, DOWN)  # the old mode's axis
            return int(keys[int(np.argmax(lp[list(keys)]))])
        return super().act(obs, rng)


class ContextualUser(SimulatedUser):
    """Accepts a timely switch but fights one that comes where it wants control: on a
    slow cell (with probability ``rho_slow``) or early, while the old mode still had
    2+ moves to go (``rho_early``); elsewhere it undoes a switch with ``rho_ok``. An
    average fight rate cannot describe it: the model must see the context."""

    name = "contextual"

    def __init__(
        self,
        *,
        beta: float = 3.0,
        rho_slow: float = 0.9,
        rho_early: float = 0.8,
        rho_ok: float = 0.05,
    ) -> None:
        super().__init__(beta=beta)
        self.rho_slow = _real("rho_slow", rho_slow, 0.0, 1.0)
        self.rho_early = _real("rho_early", rho_early, 0.0, 1.0)
        self.rho_ok = _real("rho_ok", rho_ok, 0.0, 1.0)

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        if obs.auto_switched:
            if self.world.cell_type[obs.state] == SLOW:
                rho = self.rho_slow
            elif self.switch_was_early(obs):
                rho = self.rho_early
            else:
                rho = self.rho_ok
            if rng.random() < rho:
                return ROTATE
        return super().act(obs, rng)


class OwnerUser(SimulatedUser):
    """Keeps a mode it chose itself: it undoes an automatic switch with probability
    ``rho_own`` when it pressed ROTATE itself within its last ``window`` inputs (the
    input the switch followed is 1 back; with the default window 3 the rotation may lie
    2 or 3 inputs back), and with ``rho_ok`` otherwise. The last input alone does not
    tell: a model must see 2 and 3 steps back. :class:`OwnerOracle` knows the rule."""

    name = "owner"

    def __init__(
        self,
        *,
        beta: float = 3.0,
        rho_own: float = 0.9,
        rho_ok: float = 0.05,
        window: int = 3,
    ) -> None:
        super().__init__(beta=beta)
        self.rho_own = _real("rho_own", rho_own, 0.0, 1.0)
        self.rho_ok = _real("rho_ok", rho_ok, 0.0, 1.0)
        if isinstance(window, bool) or not isinstance(window, int) or not 1 <= window <= 3:
            raise ValueError(f"window must be 1, 2 or 3, got {window!r}")
        self.window = window
        self._inputs: list[int] = []

    def begin_trial(self, world: World, goal: int) -> None:
        super().begin_trial(world, goal)
        self._inputs = []

    def fight_rate(self, recent: Sequence[int]) -> float:
        """The probability of undoing a switch that came after ``recent`` (the user's
        inputs this trial, most recent first: ``recent[0]`` is the one the switch
        followed)."""
        own = any(u == ROTATE for u in recent[: self.window])
        return self.rho_own if own else self.rho_ok

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        if obs.auto_switched and rng.random() < self.fight_rate(self._inputs[::-1]):
            u = ROTATE
        else:
            u = super().act(obs, rng)
        self._inputs.append(u)
        return u


POPULATIONS: dict[str, type[SimulatedUser]] = {
    cls.name: cls
    for cls in (
        BoltzmannUser,
        StubbornUser,
        AdaptiveUser,
        ConfusedUser,
        ContextualUser,
        OwnerUser,
    )
}


def resolve_population(name: str) -> type[SimulatedUser]:
    """A bundled population name or ``module:Class``; ValueError lists what is valid."""
    if name in POPULATIONS:
        return POPULATIONS[name]
    valid = ", ".join(POPULATIONS)
    if ":" in name:
        module, _, attr = name.partition(":")
        try:
            obj = getattr(importlib.import_module(module), attr)
        except Exception as exc:  # ImportError, AttributeError, or any error in the module
            raise ValueError(
                f"cannot load population {name!r} ({type(exc).__name__}: {exc}); "
                f"valid: {valid}, or module:Class"
            ) from exc
        if not (
            isinstance(obj, type)
            and all(callable(getattr(obj, m, None)) for m in ("begin_trial", "act", "end_trial"))
        ):
            raise ValueError(f"{name!r} is not a class with begin_trial, act and end_trial")
        return obj
    raise ValueError(f"unknown population {name!r}; valid: {valid}, or module:Class")


def make_user(name: str, **params: Any) -> SimulatedUser:
    return resolve_population(name)(**params)
