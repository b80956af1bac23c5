"""Plug-ins loaded by ``module:name`` in the engine tests (not a test module itself)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from server.engine.families import Family, FamilyParam
from server.engine.features import Feature, FeatureView
from server.engine.users import Observation, SimulatedUser
from server.engine.world import INPUT_NAMES, N_INPUTS, ROTATE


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


def rotate_after_left(v: FeatureView) -> NDArray[np.float64]:
    """u is ROTATE right after a LEFT."""
    return _ROT if v.info.u(1) == 0 else _ZERO


rotate_after_left.uses = ("u@1",)  # type: ignore[attr-defined]


def _make_rotate_after(u: str) -> Feature:
    want = INPUT_NAMES.index(u)

    def fn(v: FeatureView) -> NDArray[np.float64]:
        return _ROT if v.info.u(1) == want else _ZERO

    return Feature(f"rotate_after[u={u}]", fn, f"u is ROTATE right after {u}", frozenset({"u@1"}))


#: a feature family (one parameter: the input one step back), for the entry-point tests
ROTATE_AFTER = Family(
    "rotate_after",
    "u is ROTATE right after the input u",
    (FamilyParam("u", INPUT_NAMES),),
    _make_rotate_after,
)

NOT_A_FEATURE = 42
