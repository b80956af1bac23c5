"""One episode of assisted teleoperation, and the record of it.

The loop (ALGORITHMS.md sections 1, 3, 4): the user presses a key; direct teleoperation
applies it; the goal belief is updated with the current predictor; unless the user's goal
was reached, the assistant chooses KEEP or SWITCH. ``EpisodeLog`` is the record that both
the simulator and the study's database produce; the learner reads nothing else.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .assist import Assistant, RuleAwareOracle
from .explore import Exploration
from .oracle import ResponseOracle
from .predictor import UserModel
from .world import ROTATE, SWITCH, World

__all__ = ["EpisodeLog", "EpisodeStats", "count_fights", "run_episode"]

# Window for the "fights" metric: a ROTATE within this many inputs after an automatic
# switch that the user had not undone yet.
FIGHT_WINDOW = 2


@dataclass
class EpisodeLog:
    """Everything that happened, one entry per user input t.

    states[t]: state before input t; inputs[t]; effects[t]; actions[t]: the robot's action
    after input t (KEEP after the input that reached the goal); belief_max[t]: largest
    belief entry before input t; beliefs[t, g]: belief before input t (``T+1`` rows, the
    last is the final one); q[t, a]: expected costs compared after input t;
    cost[t], time[t]: the user's cost and time of step t including an automatic switch.

    What the user had on the screen (docs/data.md, "What the worker saw"), ``None`` for
    a record without timing (the idealised simulator, data from an old page); one entry
    per input, on the page's clock in ms: ``press_ms[t]`` when key t was pressed;
    ``seen[t]`` the last step whose result had finished drawing at that press (-1: only
    the trial's start; -2: unknown); ``shown_prev_ms[t]`` when step t-1's result (for
    t = 0 the trial's start) finished drawing; ``queued[t]`` keys waiting on the page
    behind key t when it was sent (-1: unknown); ``rtt_prev_ms[t]`` the round trip of key
    t-1. Unknown floats are NaN.
    """

    goal: int
    condition: str
    model_version: int
    states: NDArray[np.intp]
    inputs: NDArray[np.intp]
    effects: NDArray[np.intp]
    actions: NDArray[np.intp]
    beliefs: NDArray[np.float64]
    q: NDArray[np.float64]
    cost: NDArray[np.float64]
    time: NDArray[np.float64]
    reached: bool
    episode_id: int = 0
    participant: int = 0
    trial: int = 0
    extra: dict[str, float] = field(default_factory=dict)
    press_ms: NDArray[np.float64] | None = None
    seen: NDArray[np.intp] | None = None
    shown_prev_ms: NDArray[np.float64] | None = None
    queued: NDArray[np.intp] | None = None
    rtt_prev_ms: NDArray[np.float64] | None = None

    @classmethod
    def from_records(
        cls,
        goal: int,
        condition: str,
        model_version: int,
        records: Sequence[Any],
        beliefs: Sequence[NDArray[np.float64]],
        *,
        reached: bool,
        **timing: Any,
    ) -> EpisodeLog:
        """The record of a played episode from its live steps (``StepRecord``s, in
        order) and the beliefs before each and after the last; ``timing`` are the
        optional per-input arrays (``press_ms``, ``seen``, ...)."""
        return cls(
            goal=goal,
            condition=condition,
            model_version=model_version,
            states=np.asarray([r.state for r in records], dtype=np.intp),
            inputs=np.asarray([r.input for r in records], dtype=np.intp),
            effects=np.asarray([r.effect for r in records], dtype=np.intp),
            actions=np.asarray([r.action for r in records], dtype=np.intp),
            beliefs=np.asarray(beliefs, dtype=np.float64),
            q=np.asarray([r.q for r in records], dtype=np.float64).reshape(-1, 2),
            cost=np.asarray([r.cost for r in records], dtype=np.float64),
            time=np.asarray([r.time for r in records], dtype=np.float64),
            reached=reached,
            **timing,
        )

    @property
    def timed(self) -> bool:
        """The record says when each key was pressed and what was on screen."""
        return self.press_ms is not None and self.shown_prev_ms is not None

    @property
    def n_steps(self) -> int:
        return int(self.inputs.size)

    @property
    def belief_max(self) -> NDArray[np.float64]:
        return np.asarray(self.beliefs[:-1].max(axis=1)) if self.n_steps else np.zeros(0)

    def stats(self) -> EpisodeStats:
        return EpisodeStats(
            user_cost=float(self.cost.sum()),
            inputs=self.n_steps,
            time=float(self.time.sum()),
            fights=count_fights(self.inputs, self.actions),
            rotations=int(np.sum(self.inputs == ROTATE)),
            switches=int(np.sum(self.actions == SWITCH)),
            reached=self.reached,
        )


@dataclass(frozen=True)
class EpisodeStats:
    user_cost: float
    inputs: int
    time: float
    fights: int
    rotations: int
    switches: int
    reached: bool


def count_fights(inputs: NDArray[np.intp], actions: NDArray[np.intp]) -> int:
    """ROTATE inputs that undo an automatic switch made within FIGHT_WINDOW inputs."""
    fights, pending = 0, -1  # pending: index of the input after which the switch came
    for t in range(inputs.size):
        if pending >= 0 and t - pending > FIGHT_WINDOW:
            pending = -1
        if inputs[t] == ROTATE and pending >= 0:
            fights += 1
            pending = -1
        elif inputs[t] == ROTATE:
            pending = -1
        if actions[t] == SWITCH:
            pending = t
    return fights


def run_episode(
    world: World,
    user: object,
    goal: int,
    assistant: Assistant | RuleAwareOracle | ResponseOracle,
    predictor: UserModel,
    rng: np.random.Generator,
    *,
    max_steps: int | None = None,
    explore: Exploration | None = None,
    explore_seed: int = 0,
) -> EpisodeLog:
    """Play one trial with a simulated user (the SimulatedUser interface); ``predictor``
    is the model behind the goal belief (the assistant's own for prior/learned).
    ``explore`` (with ``explore_seed``): exploration with a price in this episode; the
    log's ``extra["explored"]`` counts its switches.

    ``rng`` is drawn from once per episode; input t gets its own generator seeded by that
    draw and t. So a user that draws extra numbers after a switch (stubborn, adaptive...)
    does not shift the random numbers of its later inputs, and the same participant under
    two conditions keeps the same dice step by step (common random numbers)."""
    from .live import LiveEpisode  # live imports users, which imports values only

    explorer = (
        explore.for_episode(world, explore_seed) if explore is not None and explore.on else None
    )
    live = LiveEpisode(world, goal, assistant, predictor, max_steps=max_steps, explorer=explorer)
    user.begin_trial(world, goal)  # type: ignore[attr-defined]
    beliefs = [live.belief]
    recs = []
    base = int(rng.integers(2**63))
    while not live.done:
        step_rng = np.random.Generator(np.random.PCG64([base, live.t]))
        rec = live.step(int(user.act(live.observation(), step_rng)))  # type: ignore[attr-defined]
        recs.append(rec)
        beliefs.append(rec.belief)
    user.end_trial(reached=live.reached)  # type: ignore[attr-defined]
    log = EpisodeLog.from_records(
        goal, assistant.condition, predictor.version, recs, beliefs, reached=live.reached
    )
    if explorer is not None:
        log.extra["explored"] = float(explorer.explored)
    return log
