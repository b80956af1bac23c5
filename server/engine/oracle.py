"""The rule-aware oracle for any population with a switch rule (calibration, not a
study condition).

:class:`ResponseOracle` is bound to the participant it plays with (``bind_user``) and
asks it, before each decision, how it would answer a switch made now
(:func:`~server.engine.populations.switch_response`: per goal, the probability of undoing
it and of a wasted key after it). It takes time-optimal switching (``timeopt``: the
belief-weighted takeover values of the two modes) and prices those answers in, goal by
goal::

    Q_switch = sum_g b(g) [ (1 - undo_g) (c_sw + W_g(s')) + undo_g (W_g(s) + c_sw + c_rot)
                            + waste_g c_waste ]

and switches only where that is below ``Q_keep = sum_g b(g) W_g(s)``. It knows the rule
and the participant's own state (what it saw this trial, its trust), not the goal. It
looks one switch ahead: a rule whose price grows with every switch (``weary``) is priced
for the switch at hand only. ``owner``'s :class:`~server.engine.assist.RuleAwareOracle`
is the same rule read from the remembered inputs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .assist import Decision
from .populations import switch_response
from .predictor import UserModel
from .values import Takeover, takeover_values
from .world import KEEP, ROTATE, SWITCH, World

__all__ = ["ResponseOracle"]


class ResponseOracle:
    """Time-optimal switching with the bound participant's switch responses priced in."""

    model: UserModel | None = None

    def __init__(
        self, world: World, *, takeover: Takeover | None = None, condition: str = "oracle"
    ) -> None:
        self.world = world
        self.condition = condition
        self.memory = 0
        tk = takeover if takeover is not None else takeover_values(world)
        self._leaf = np.where(world.goal_mask, 0.0, tk.W)
        cfg = world.config
        self._c_sw = cfg.switch_cost
        self._c_waste = cfg.w_time * cfg.t_noop + cfg.w_input
        self._user: object | None = None

    def bind_user(self, user: object) -> None:
        """The participant whose rule (and state) the next decisions read."""
        self._user = user

    def decide(
        self, s: int, ctx: int, u: int, effect: int, belief: NDArray[np.float64]
    ) -> Decision:
        if self._user is None:
            raise RuntimeError("ResponseOracle.bind_user(user) first")
        w = self.world
        sw = int(w.switched[s])
        keep, switch = self._leaf[:, s], self._leaf[:, sw]
        undo, waste = switch_response(self._user, s)
        undo_cost = self._c_sw + float(w.cost[sw, ROTATE])
        q_sw_g = (1.0 - undo) * (self._c_sw + switch) + undo * (keep + undo_cost)
        q_sw_g = q_sw_g + waste * self._c_waste
        q_keep, q_switch = float(belief @ keep), float(belief @ q_sw_g)
        action = SWITCH if q_switch < q_keep - 1e-9 else KEEP
        return Decision(action, (q_keep, q_switch))
