"""A user class and a feature defined outside the engine, loaded by name in tests."""

from __future__ import annotations

import numpy as np

from server.engine.features import FeatureView
from server.engine.users import Observation, SimulatedUser
from server.engine.world import ROTATE


class AlwaysRotateOnSwitch(SimulatedUser):
    """Undoes every automatic switch, otherwise Boltzmann: a plug-in population."""

    def __init__(self, *, beta: float = 3.0, label: str = "plugin") -> None:
        super().__init__(beta=beta)
        self.label = label

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        if obs.auto_switched:
            return ROTATE
        return super().act(obs, rng)


class NotAUser:
    pass


class ReturnsText(SimulatedUser):
    """A broken plug-in: answers with a key name instead of an input number."""

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        return "left"  # type: ignore[return-value]


class Crashes(SimulatedUser):
    """A broken plug-in: fails as soon as it is asked to play."""

    def begin_trial(self, world: object, goal: int) -> None:
        raise RuntimeError("broken plug-in")


def rotate_on_fast(view: FeatureView) -> np.ndarray:
    """u is ROTATE on a fast cell (states x goals x inputs)."""
    out = np.zeros((view.s.size, 1, 5))
    out[:, 0, ROTATE] = ~view.tables.slow[view.s]
    return out
