"""One episode of assisted teleoperation, and the record of it.

The loop (ALGORITHMS.md sections 1, 3, 4): the user presses a key; direct teleoperation
applies it; the goal belief is updated with the current predictor; unless the user's goal
was reached, the assistant chooses KEEP or SWITCH. ``EpisodeLog`` is the record that both
the simulator and the study's database produce; the learner reads nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .assist import Assistant
from .features import encode_step, push_context
from .predictor import UserModel, uniform_belief, update_belief
from .world import KEEP, ROTATE, SWITCH, World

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
    assistant: Assistant,
    predictor: UserModel,
    rng: np.random.Generator,
    *,
    max_steps: int | None = None,
) -> EpisodeLog:
    """Play one trial. ``user`` follows the SimulatedUser interface; ``predictor`` is the
    model used for the goal belief (the same as the assistant's for prior/learned)."""
    from .users import Observation  # local: users imports values only

    limit = world.config.max_steps if max_steps is None else max_steps
    memory = predictor.memory
    threshold = predictor.features.confidence
    s = world.start_state
    ctx = 0
    belief = uniform_belief(world.n_goals)
    user.begin_trial(world, goal)  # type: ignore[attr-defined]
    states, inputs, effects, actions = [], [], [], []
    beliefs = [belief]
    qs: list[tuple[float, float]] = []
    costs: list[float] = []
    times: list[float] = []
    switched, last_u, reached = False, -1, False
    ruled_out = np.zeros(world.n_goals, dtype=bool)  # goals the user stood on and left
    nxt, eff_t, time_t, cost_t = world.next_state, world.effect, world.time, world.cost
    c_sw, t_auto = world.config.switch_cost, world.config.t_auto
    goal_at = world.goal_at
    for t in range(limit):
        x, y, m = world.coords(s)
        obs = Observation(s, x, y, m, switched, last_u, t)
        u = int(user.act(obs, rng))  # type: ignore[attr-defined]
        s1, e = int(nxt[s, u]), int(eff_t[s, u])
        confident = bool(belief.max() >= threshold)
        loglik = predictor.log_probs(s, ctx, confident)[:, u]
        g_here = int(goal_at[s1])
        reached = g_here == goal
        if g_here >= 0 and not reached:
            ruled_out[g_here] = True
        # Every later update too: once one goal is left, the clip would otherwise spread
        # 1 - MAX_BELIEF back onto the goals ruled out (they are the only "others").
        belief = update_belief(belief, loglik, excluded=ruled_out if ruled_out.any() else None)
        if reached:
            a, q = KEEP, (0.0, 0.0)
        else:
            d = assistant.decide(s1, ctx, u, e, belief)
            a, q = d.action, d.q
        step_cost, step_time = float(cost_t[s, u]), float(time_t[s, u])
        if a == SWITCH:
            step_cost += c_sw
            step_time += t_auto
            s1 = int(world.switched[s1])
        states.append(s)
        inputs.append(u)
        effects.append(e)
        actions.append(a)
        beliefs.append(belief)
        qs.append(q)
        costs.append(step_cost)
        times.append(step_time)
        ctx = push_context(ctx, encode_step(u, e, a), memory)
        s, switched, last_u = s1, a == SWITCH, u
        if reached:
            break
    user.end_trial(reached=reached)  # type: ignore[attr-defined]
    return EpisodeLog(
        goal=goal,
        condition=assistant.condition,
        model_version=predictor.version,
        states=np.asarray(states, dtype=np.intp),
        inputs=np.asarray(inputs, dtype=np.intp),
        effects=np.asarray(effects, dtype=np.intp),
        actions=np.asarray(actions, dtype=np.intp),
        beliefs=np.asarray(beliefs, dtype=np.float64),
        q=np.asarray(qs, dtype=np.float64).reshape(-1, 2),
        cost=np.asarray(costs, dtype=np.float64),
        time=np.asarray(times, dtype=np.float64),
        reached=reached,
    )
