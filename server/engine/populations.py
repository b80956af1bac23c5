"""Populations of our own whose fights depend on what the last few steps cannot show,
and every bundled rule written as a switch response for the rule-aware oracle.

- ``modal``: fights a switch that puts the robot in the mode it dislikes (the mode);
- ``weary``: accepts the first few switches of a trial, then fights (the whole trial);
- ``homing``: fights a switch near its goal (the map relative to the goal).

A population *with a rule* answers :func:`switch_response`: for the state the robot is
in right after the user's input, and the user's own state (what it has seen this trial,
its trust...), the probability per goal that it would undo an automatic switch made now
(``undo[g]``) and that it would press a key along the wrong axis instead (``waste[g]``),
as if its goal were g. :class:`~server.engine.oracle.ResponseOracle` prices those in.
A researcher's population writes a ``switch_response(self, s)`` method (docs/users.md).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from .geometry import path_distance
from .maps import SLOW
from .users import (
    POPULATIONS,
    AdaptiveUser,
    ConfusedUser,
    ContextualUser,
    Observation,
    OwnerUser,
    SimulatedUser,
    StubbornUser,
    _real,
)
from .world import MODE_H, MODE_V, ROTATE, World

__all__ = [
    "NEW_POPULATIONS",
    "HomingUser",
    "ModalUser",
    "SwitchResponse",
    "WearyUser",
    "has_rule",
    "switch_response",
]

#: ``(undo[g], waste[g])``: per goal, the probability of undoing a switch made now and of
#: pressing a wrong-axis key after it
SwitchResponse = tuple[NDArray[np.float64], NDArray[np.float64]]

_MODES = {"h": MODE_H, "v": MODE_V}


def _rate(user: SimulatedUser, obs: Observation, rng: np.random.Generator, rate: float) -> int:
    """ROTATE with probability ``rate`` after an automatic switch, else p_me."""
    if obs.auto_switched and rng.random() < rate:
        return ROTATE
    return SimulatedUser.act(user, obs, rng)


class ModalUser(SimulatedUser):
    """Dislikes one mode: undoes an automatic switch that put the robot in ``mode``
    (``"v"``, vertical, by default) with probability ``rho_mode``, any other with
    ``rho_ok``. Only the robot's mode after the switch tells the two apart."""

    name = "modal"

    def __init__(
        self, *, beta: float = 3.0, mode: str = "v", rho_mode: float = 0.9, rho_ok: float = 0.05
    ) -> None:
        super().__init__(beta=beta)
        if mode not in _MODES:
            raise ValueError(f"mode must be 'h' or 'v', got {mode!r}")
        self.mode = mode
        self.rho_mode = _real("rho_mode", rho_mode, 0.0, 1.0)
        self.rho_ok = _real("rho_ok", rho_ok, 0.0, 1.0)

    def fight_rate_at(self, s: int) -> float:
        """The probability of undoing a switch that left the robot in state ``s``."""
        return self.rho_mode if s % 2 == _MODES[self.mode] else self.rho_ok

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        return _rate(self, obs, rng, self.fight_rate_at(obs.state))

    def switch_response(self, s: int) -> SwitchResponse:
        g = self.world.n_goals
        after = int(self.world.switched[s])
        return np.full(g, self.fight_rate_at(after)), np.zeros(g)


class WearyUser(SimulatedUser):
    """Patience that wears out within a trial: takes the first ``patience`` automatic
    switches of a trial (undoing each with ``rho_ok``), then undoes every further one with
    ``rho_tired``. A new trial starts patient again. Only a count over the whole trial
    tells: the last three steps do not."""

    name = "weary"

    def __init__(
        self,
        *,
        beta: float = 3.0,
        patience: int = 2,
        rho_tired: float = 0.9,
        rho_ok: float = 0.05,
    ) -> None:
        super().__init__(beta=beta)
        if isinstance(patience, bool) or not isinstance(patience, int) or not 0 <= patience <= 20:
            raise ValueError(f"patience must be an integer 0..20, got {patience!r}")
        self.patience = patience
        self.rho_tired = _real("rho_tired", rho_tired, 0.0, 1.0)
        self.rho_ok = _real("rho_ok", rho_ok, 0.0, 1.0)
        self.switches_seen = 0

    def begin_trial(self, world: World, goal: int) -> None:
        super().begin_trial(world, goal)
        self.switches_seen = 0

    def fight_rate_nth(self, n: int) -> float:
        """The probability of undoing the n-th automatic switch of a trial (n >= 1)."""
        return self.rho_tired if n > self.patience else self.rho_ok

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        if obs.auto_switched:
            self.switches_seen += 1
        return _rate(self, obs, rng, self.fight_rate_nth(self.switches_seen))

    def switch_response(self, s: int) -> SwitchResponse:
        g = self.world.n_goals
        return np.full(g, self.fight_rate_nth(self.switches_seen + 1)), np.zeros(g)


class HomingUser(SimulatedUser):
    """Wants control near its goal: undoes an automatic switch made within ``near`` cells
    of its goal (path distance, :func:`~server.engine.geometry.path_distance`) with
    probability ``rho_near``, any other with ``rho_ok``."""

    name = "homing"

    def __init__(
        self, *, beta: float = 3.0, near: int = 5, rho_near: float = 0.9, rho_ok: float = 0.05
    ) -> None:
        super().__init__(beta=beta)
        if isinstance(near, bool) or not isinstance(near, int) or not 0 <= near <= 100:
            raise ValueError(f"near must be an integer 0..100, got {near!r}")
        self.near = near
        self.rho_near = _real("rho_near", rho_near, 0.0, 1.0)
        self.rho_ok = _real("rho_ok", rho_ok, 0.0, 1.0)

    def _rates(self, s: int) -> NDArray[np.float64]:
        """Per goal: the probability of undoing a switch with the robot in state ``s``."""
        near = path_distance(self.world)[:, s] <= self.near
        return np.where(near, self.rho_near, self.rho_ok)

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        return _rate(self, obs, rng, float(self._rates(obs.state)[self.goal]))

    def switch_response(self, s: int) -> SwitchResponse:
        return self._rates(int(self.world.switched[s])), np.zeros(self.world.n_goals)


NEW_POPULATIONS: tuple[type[SimulatedUser], ...] = (ModalUser, WearyUser, HomingUser)


# -- the bundled rules as switch responses --------------------------------------------
def _stubborn(user: StubbornUser, s: int) -> SwitchResponse:
    g = user.world.n_goals
    return np.full(g, user.rho), np.zeros(g)


def _adaptive(user: AdaptiveUser, s: int) -> SwitchResponse:
    g = user.world.n_goals
    return np.full(g, user.rho0 * (1.0 - user.trust)), np.zeros(g)


def _confused(user: ConfusedUser, s: int) -> SwitchResponse:
    g = user.world.n_goals
    return np.zeros(g), np.full(g, user.q)


def _contextual(user: ContextualUser, s: int) -> SwitchResponse:
    w = user.world
    assert user._takeover is not None, "begin_trial() first"
    slow = w.cell_type[s] == SLOW
    early = user._takeover.turn[:, s] >= 2  # the mode before the switch: s's
    rho = np.where(slow, user.rho_slow, np.where(early, user.rho_early, user.rho_ok))
    return rho.astype(np.float64), np.zeros(w.n_goals)


def _owner(user: OwnerUser, s: int) -> SwitchResponse:
    g = user.world.n_goals
    return np.full(g, user.fight_rate(user._inputs[::-1])), np.zeros(g)


_BUNDLED: dict[type, Callable[..., SwitchResponse]] = {
    StubbornUser: _stubborn,
    AdaptiveUser: _adaptive,
    ConfusedUser: _confused,
    ContextualUser: _contextual,
    OwnerUser: _owner,
}


def _rule_of(cls: type) -> Callable[..., SwitchResponse] | None:
    own = getattr(cls, "switch_response", None)
    if callable(own):
        return lambda user, s: own(user, s)
    for base in cls.__mro__:
        if base in _BUNDLED:
            return _BUNDLED[base]
    return None


def has_rule(cls: type) -> bool:
    """Whether a population class has a switch rule the oracle can price."""
    return _rule_of(cls) is not None


def switch_response(user: object, s: int) -> SwitchResponse:
    """``(undo[g], waste[g])`` of ``user`` for a switch made now, the robot in state ``s``
    after the user's input (before the switch). ValueError for a population without a
    rule."""
    rule = _rule_of(type(user))
    if rule is None:
        raise ValueError(
            f"population {type(user).__name__} has no switch rule: write a "
            f"switch_response(self, s) method (docs/users.md)"
        )
    return rule(user, s)


for _cls in NEW_POPULATIONS:  # beside the bundled ones (server.engine imports this module)
    if POPULATIONS.setdefault(_cls.name, _cls) is not _cls:
        raise ValueError(f"population {_cls.name!r} is already registered")
