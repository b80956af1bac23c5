"""Plug-ins loaded by ``module:name`` in the engine tests (not a test module itself)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from server.engine.features import Feature, FeatureView
from server.engine.users import Observation, SimulatedUser
from server.engine.world import N_INPUTS, ROTATE


class GreedyUser(SimulatedUser):
    """Always presses the most likely input of p_me: a deterministic plug-in population."""

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        return int(np.argmax(self.policy(obs)))


class NotAUser:
    """Lacks begin_trial, act and end_trial."""


GREEDY_INSTANCE = GreedyUser()


_ROT = np.eye(N_INPUTS)[ROTATE][None, None, :]
_ZERO = np.zeros((1, 1, N_INPUTS))


def rotate_again(v: FeatureView) -> NDArray[np.float64]:
    """u is ROTATE right after the user's own ROTATE."""
    return _ROT if v.info.u(1) == ROTATE else _ZERO


#: ``tests.engine.engine_plugins:ROTATE_AGAIN``: the feature above with the history
#: field it reads declared (named as ``module:function``, a bare function reads "any")
ROTATE_AGAIN = Feature(
    "rotate_again", rotate_again, "u is ROTATE after a ROTATE", frozenset({"u@1"})
)
