"""Example assistlab plug-ins (docs/engine.md): users who fight a switch mid-run.

``fight_in_a_run`` is a feature of the learned user model; ``RunnerUser`` is a simulated
population whose fights it describes. No family says "the last two inputs were the same
key" (a family member tests one value at one lag), so this one is written by hand.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from server.engine import FeatureView, Observation, SimulatedUser, World, register_feature
from server.engine.world import N_INPUTS, ROTATE

__all__ = ["RunnerUser", "fight_in_a_run"]

_ROTATE = np.eye(N_INPUTS)[ROTATE][None, None, :]  # shape (1, 1, 5): broadcasts to (N, G, 5)
_NOTHING = np.zeros((1, 1, N_INPUTS))


@register_feature(
    "fight_in_a_run",
    "fight, when the user's last two inputs were the same key (a switch mid-run)",
    uses=("pending", "u@1", "u@2"),  # what it reads: one table per value of these, no more
)
def fight_in_a_run(v: FeatureView) -> NDArray[np.float64]:
    """1 for u = ROTATE while an automatic switch is pending and the two inputs before
    it were the same key; 0 otherwise (for every state, goal and other input)."""
    info = v.info
    if info.pending and info.u(1) >= 0 and info.u(1) == info.u(2):
        return _ROTATE
    return _NOTHING


class RunnerUser(SimulatedUser):
    """Undoes an automatic switch with probability ``rho_run`` when its last two inputs
    were the same key (it was on a run), with ``rho_ok`` otherwise; else boltzmann."""

    name = "runner"

    def __init__(self, *, beta: float = 3.0, rho_run: float = 0.9, rho_ok: float = 0.05) -> None:
        super().__init__(beta=beta)
        for key, value in (("rho_run", rho_run), ("rho_ok", rho_ok)):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{key} must be a number in [0, 1], got {value!r}")
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{key} must be in [0, 1], got {value!r}")
        self.rho_run, self.rho_ok = float(rho_run), float(rho_ok)
        self._inputs: list[int] = []

    def begin_trial(self, world: World, goal: int) -> None:
        super().begin_trial(world, goal)
        self._inputs = []

    def act(self, obs: Observation, rng: np.random.Generator) -> int:
        if obs.auto_switched:
            run = len(self._inputs) >= 2 and self._inputs[-1] == self._inputs[-2]
            if rng.random() < (self.rho_run if run else self.rho_ok):
                self._inputs.append(ROTATE)
                return ROTATE
        u = super().act(obs, rng)
        self._inputs.append(u)
        return u
