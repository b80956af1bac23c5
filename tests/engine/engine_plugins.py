"""Plug-ins loaded by ``module:name`` in the engine tests (not a test module itself)."""

from __future__ import annotations

import numpy as np

from server.engine.users import Observation, SimulatedUser


class GreedyUser(SimulatedUser):
    """Always presses the most likely input of p_me: a deterministic plug-in population."""

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        return int(np.argmax(self.policy(obs)))


class NotAUser:
    """Lacks begin_trial, act and end_trial."""


GREEDY_INSTANCE = GreedyUser()
