"""Exploration with a price: the learned condition keeps gathering evidence about the
switches it has stopped making (ALGORITHMS.md section 6).

Where the learned model cannot tell the cases apart it may learn to switch almost never;
that is safe, but DAgger then collects no more answers to switches and no later round
can correct it. An :class:`Exploration` lets the learned policy, in an episode, make a
few switches it would not make: only where time-optimal switching (``timeopt``, the
belief-weighted takeover values) says a switch helps a user who takes it, each with
probability ``rate``, and never more than the researcher's ``budget`` allows.

**The price.** Each exploratory switch is charged ``c_sw + c(ROTATE)`` (by default
1 + 2 = 3 cost units, 2 units of time): its own time plus undoing it by hand. A user who
does not want the switch loses at most that by pressing ROTATE at once, which puts the
robot back where KEEP would have; a user who takes it gains, since timeopt chose it. An
episode explores only while the charges stay within ``budget``, so the expected extra
cost of exploration to a participant is at most ``budget`` per episode, whatever the
model believes (a user who answers worse than by undoing, e.g. a wasted key and then an
undo, can pay more: ``confused`` pays the wasted key and takes the switch).

Decisions are deterministic given the episode's ``seed`` and the step (a hash, no
generator), so a live episode replays to the same actions.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from .values import takeover_values
from .world import KEEP, SWITCH, World

__all__ = ["Exploration", "Explorer"]

_MASK = (1 << 64) - 1


def _uniform(seed: int, t: int) -> float:
    """A number in [0, 1) from (seed, t): splitmix64 of the pair."""
    z = (seed * 0x9E3779B97F4A7C15 + (t + 1) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return float((z ^ (z >> 31)) >> 11) / float(1 << 53)


@dataclass(frozen=True)
class Exploration:
    """``budget``: the most an episode may be charged for exploratory switches, in cost
    units (0 turns exploration off); ``rate``: the probability of exploring at each
    opportunity while the budget lasts."""

    budget: float
    rate: float = 0.5

    def __post_init__(self) -> None:
        if not (isinstance(self.budget, int | float) and 0.0 <= self.budget <= 1000.0):
            raise ValueError(f"exploration budget must be 0..1000 cost units, got {self.budget!r}")
        if not (isinstance(self.rate, int | float) and 0.0 < self.rate <= 1.0):
            raise ValueError(f"exploration rate must be in (0, 1], got {self.rate!r}")

    @property
    def on(self) -> bool:
        return self.budget > 0.0

    @staticmethod
    def price(world: World) -> float:
        """What one exploratory switch is charged: ``c_sw + c(ROTATE)``."""
        cfg = world.config
        return cfg.switch_cost + cfg.w_time * cfg.t_rot + cfg.w_input

    def switches_per_episode(self, world: World) -> int:
        """The most exploratory switches one episode can make."""
        return int(self.budget // self.price(world) + 1e-9)

    def for_episode(self, world: World, seed: int) -> Explorer:
        return Explorer(self, world, seed)


@lru_cache(maxsize=16)
def _leaf(world: World) -> NDArray[np.float64]:
    out: NDArray[np.float64] = np.where(world.goal_mask, 0.0, takeover_values(world).W)
    out.flags.writeable = False
    return out


class Explorer:
    """One episode's exploration: what is left of the budget, and the choice."""

    def __init__(self, spec: Exploration, world: World, seed: int) -> None:
        self.spec = spec
        self.world = world
        self.seed = int(seed)
        self.left = float(spec.budget)
        self.price = Exploration.price(world)
        self.explored = 0
        self._leaf = _leaf(world)
        self._c_sw = world.config.switch_cost

    def choose(self, s: int, t: int, action: int, belief: NDArray[np.float64]) -> int:
        """The action after the assistant chose ``action`` at state ``s`` (after input
        ``t``): SWITCH in place of KEEP when timeopt would switch, the budget covers the
        price and the episode's dice say so; else ``action``."""
        if action != KEEP or self.left + 1e-9 < self.price:
            return action
        leaf = self._leaf
        sw = int(self.world.switched[s])
        if not self._c_sw + float(belief @ leaf[:, sw]) < float(belief @ leaf[:, s]) - 1e-9:
            return action  # a switch would not help even a user who takes it
        if _uniform(self.seed, t) >= self.spec.rate:
            return action
        self.left -= self.price
        self.explored += 1
        return SWITCH
