"""DAgger over the user model (ALGORITHMS.md section 6).

Round 0 uses p_0 = p_me. After each round the episodes it produced are added to all
earlier ones (never only the newest), p_{i+1} is fit on the aggregate with p_me as the
prior, and the assistant of the next round rolls out p_{i+1}. Each episode keeps the
model version that chose its assistance.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .episode import EpisodeLog
from .history import context_info, encode_step, push_context
from .learn import MinCrossEntropy, TiltData, nll
from .predictor import UserModel
from .timing import in_view_ms
from .trial import CTX_STEPS, TrialCounters, trial_codes
from .world import KEEP, ROTATE, SWITCH, World

__all__ = ["Dagger", "RoundFit", "build_tilt_data", "perceived_steps", "step_contexts"]


def step_contexts(
    log: EpisodeLog, memory: int, counters: TrialCounters | None = None
) -> NDArray[np.int64]:
    """History context before each input of an episode (the last ``memory`` steps, and
    the trial ``counters`` a model reads: ``model.features.trial_counters``)."""
    t = np.arange(log.n_steps)
    ctx = _contexts(log.inputs, log.effects, log.actions, t, memory)
    if counters is None or not counters.any:
        return ctx
    return _with_trial(ctx, log.inputs, log.actions, log.time, t, counters)


def _with_trial(
    ctx: NDArray[np.int64],
    inputs: NDArray[np.intp],
    actions: NDArray[np.intp],
    time: NDArray[np.float64],
    t: NDArray[np.intp],
    counters: TrialCounters,
) -> NDArray[np.int64]:
    """The contexts with the trial counters before each step above the steps (as
    ``advance_context`` builds them step by step)."""
    uniq, inv = np.unique(ctx, return_inverse=True)
    pending = np.array([context_info(int(c)).pending for c in uniq.tolist()], dtype=bool)
    fought = (inputs == ROTATE) & pending[inv.reshape(-1)]
    code = trial_codes(counters, t, actions == SWITCH, fought, time.astype(np.float64))
    out: NDArray[np.int64] = ctx + code * CTX_STEPS
    return out


def _contexts(
    inputs: NDArray[np.intp],
    effects: NDArray[np.intp],
    actions: NDArray[np.intp],
    t: NDArray[np.intp],
    memory: int,
) -> NDArray[np.int64]:
    """Vectorised ``push_context`` over concatenated episodes; ``t`` is each step's index
    in its episode (so no step sees the previous episode's)."""
    code = inputs.astype(np.int64) * 8 + effects.astype(np.int64) * 2 + actions + 1
    ctx = np.zeros(code.size, dtype=np.int64)
    for j in range(1, memory + 1):  # step t - j sits in digit j - 1 (most recent lowest)
        prev = np.zeros(code.size, dtype=np.int64)
        prev[j:] = code[:-j]
        ctx += np.where(t >= j, prev, 0) * (64 ** (j - 1))
    return ctx


def perceived_steps(
    log: EpisodeLog, world: World, ctx: NDArray[np.int64], memory: int, reaction_ms: float
) -> list[tuple[int, int, int]]:
    """``(t, state, ctx)`` for the inputs of a timed record that were chosen before an
    automatic switch was seen: the state and history the user had in view (the last step
    in view ``reaction_ms`` before the press, :func:`~server.engine.timing.in_view_ms`,
    then its own keys since, by direct control and with no switch), in place of the real
    ones. ``ctx`` is the record's real history
    context before each input. Inputs whose view matched the real state are not listed,
    nor is anything of a record without timing."""
    if log.press_ms is None or log.shown_prev_ms is None or log.n_steps < 2:
        return []
    view = in_view_ms(log)[1:]  # view[j]: when step j came into view
    out: list[tuple[int, int, int]] = []
    switched = log.actions == SWITCH
    for t in range(1, log.n_steps):
        p = float(log.press_ms[t])
        if not (np.isfinite(p) and np.isfinite(view[t - 1])) or p >= view[t - 1] + reaction_ms:
            continue  # the step before was in view (or the page did not say)
        seen = np.flatnonzero(view[:t] <= p - reaction_ms)
        j = int(seen[-1]) if seen.size else -1
        if not switched[j + 1 : t].any():
            continue  # no switch out of view: the user's view was the real state
        s, c = int(log.states[j + 1]), int(ctx[j + 1])
        for i in range(j + 1, t):
            u = int(log.inputs[i])
            e = int(world.effect[s, u])
            c = push_context(c, encode_step(u, e, KEEP), memory)
            s = int(world.next_state[s, u])
        out.append((t, s, c))
    return out


def build_tilt_data(
    model: UserModel,
    episodes: Sequence[EpisodeLog],
    *,
    n_folds: int = 4,
    folds: Sequence[int] | None = None,
    reaction_ms: float | None = None,
) -> TiltData:
    """The learner's rows: steps with the same (fold, goal, state, visible history) merged,
    with counts per input. The visible history is what the model's features can see of
    the context (:meth:`BoundFeatures.history_key`), so rows merge as far as they can.

    Folds hold out people: an episode goes to fold ``participant % n_folds`` (or
    ``episode_id % n_folds`` when every episode has the same participant, as in data
    with no participants). The fold is the row's group, which the held-out lambda
    selection splits on; all of a participant's trials land in one fold. ``folds``
    (one per episode) sets them instead, so that data built map by map shares folds.

    ``reaction_ms``: an input of a timed record pressed before an automatic switch had
    been in view that long is evidence of what the user wanted in the state it saw, not
    of how it answers the switch: its row takes that state and history
    (:func:`perceived_steps`). ``None`` reads every input as chosen in the real state
    (the idealised learner).
    """
    if folds is not None and len(folds) != len(episodes):
        raise ValueError(f"folds has {len(folds)} entries for {len(episodes)} episodes")
    K, U = model.features.size, 5
    given = (
        None if folds is None else [f for f, ep in zip(folds, episodes, strict=True) if ep.n_steps]
    )
    eps = [ep for ep in episodes if ep.n_steps]
    if not eps:
        return TiltData(
            np.zeros((0, U)), np.zeros((0, U, K)), np.zeros((0, U)), np.zeros(0, np.intp)
        )
    memory, thr = model.memory, model.features.confidence
    lengths = np.array([ep.n_steps for ep in eps])
    by_person = len({ep.participant for ep in eps}) > 1
    unit = [ep.participant if by_person else ep.episode_id for ep in eps]
    # consecutive participant numbers spread evenly; rank them so ids with gaps do too
    rank = {u: i for i, u in enumerate(sorted(set(unit)))}
    per_episode = [rank[u] % n_folds for u in unit] if given is None else list(given)
    fold = np.repeat(np.array(per_episode, dtype=np.int64), lengths)
    goal = np.repeat(np.array([ep.goal for ep in eps], dtype=np.int64), lengths)
    state = np.concatenate([ep.states for ep in eps]).astype(np.int64)
    inputs = np.concatenate([ep.inputs for ep in eps]).astype(np.intp)
    effects = np.concatenate([ep.effects for ep in eps]).astype(np.intp)
    actions = np.concatenate([ep.actions for ep in eps]).astype(np.intp)
    conf = np.concatenate([ep.belief_max >= thr for ep in eps]).astype(np.int64)
    t_in = np.arange(state.size) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    ctx = _contexts(inputs, effects, actions, t_in, memory)
    counters = model.features.trial_counters
    if counters.any:
        time = np.concatenate([ep.time for ep in eps]).astype(np.float64)
        ctx = _with_trial(ctx, inputs, actions, time, t_in, counters)
    if reaction_ms is not None:
        offset = 0
        for ep in eps:
            if ep.timed:
                here = ctx[offset : offset + ep.n_steps]
                for t, st, c in perceived_steps(ep, model.world, here, memory, reaction_ms):
                    state[offset + t], ctx[offset + t] = st, c
            offset += ep.n_steps

    # Map each distinct (context, confident) to the id of what the features can see of it.
    bound = model.bound_features
    pair, pair_inv = np.unique(ctx * 2 + conf, return_inverse=True)
    hist_ids: dict[tuple[object, ...], int] = {}
    hist_of_pair = np.empty(pair.size, dtype=np.int64)
    hist_rep: list[tuple[int, bool]] = []
    for i, code in enumerate(pair.tolist()):
        c, b = code // 2, bool(code % 2)
        key = bound.history_key(context_info(c), b)
        if key not in hist_ids:
            hist_ids[key] = len(hist_rep)
            hist_rep.append((c, b))
        hist_of_pair[i] = hist_ids[key]
    hist = hist_of_pair[pair_inv.reshape(-1)]

    # One int64 key per row: fold, goal, state, history id.
    S, G, H = model.world.n_states, model.world.n_goals, len(hist_rep)
    packed = ((fold * G + goal) * S + state) * H + hist
    keys, inv = np.unique(packed, return_inverse=True)
    inv = inv.reshape(-1)
    R = keys.size
    counts = np.zeros((R, U))
    np.add.at(counts, (inv, inputs), 1.0)
    k_hist = keys % H
    k_state = (keys // H) % S
    k_goal = (keys // (H * S)) % G
    k_fold = keys // (H * S * G)
    logp0 = model.prior.log_policy[k_goal, k_state, :]
    F = np.empty((R, U, K))
    for h in np.unique(k_hist).tolist():  # features are vectorised over states
        rows = np.flatnonzero(k_hist == h)
        c, b = hist_rep[h]
        Fh = bound.compute_states(k_state[rows], context_info(c), b)  # (n, G, U, K)
        F[rows] = Fh[np.arange(rows.size), k_goal[rows]]
    return TiltData(logp0, F, counts, k_fold.astype(np.intp))


@dataclass(frozen=True)
class RoundFit:
    version: int
    n_episodes: int
    n_steps: int
    n_rows: int
    lam: float
    train_nll: float
    cv_nll: dict[float, float]
    theta: tuple[float, ...]


class Dagger:
    """Aggregates episodes across rounds and refits the model on all of them."""

    def __init__(
        self,
        model: UserModel,
        *,
        learner: MinCrossEntropy | None = None,
        n_folds: int = 4,
        reaction_ms: float | None = None,
    ) -> None:
        """``reaction_ms``: read inputs chosen before a switch was in view as the user's
        view of the state (:func:`build_tilt_data`); None: every input as a response."""
        self.model = model
        self.reaction_ms = reaction_ms
        self.prior_model = model.with_theta(np.zeros(model.features.size), version=0)
        self.learner = learner if learner is not None else MinCrossEntropy(n_folds=n_folds)
        self.n_folds = n_folds
        self.episodes: list[EpisodeLog] = []
        self.history: list[RoundFit] = []

    def add(self, episodes: Iterable[EpisodeLog]) -> None:
        self.episodes.extend(episodes)

    def heldout_nll(self, episodes: Sequence[EpisodeLog]) -> float:
        """Mean NLL per input of ``episodes`` under the current model (before they are
        added, they are held out)."""
        data = build_tilt_data(
            self.model, episodes, n_folds=self.n_folds, reaction_ms=self.reaction_ms
        )
        return nll(np.asarray(self.model.theta), data)

    def refit(self) -> UserModel:
        data = build_tilt_data(
            self.prior_model, self.episodes, n_folds=self.n_folds, reaction_ms=self.reaction_ms
        )
        fit = self.learner.fit(data)
        version = self.model.version + 1
        self.model = self.model.with_theta(fit.theta_, version=version)
        self.history.append(
            RoundFit(
                version=version,
                n_episodes=len(self.episodes),
                n_steps=int(data.n_steps),
                n_rows=int(data.logp0.shape[0]),
                lam=fit.lambda_,
                train_nll=fit.train_nll_,
                cv_nll=dict(fit.cv_nll_),
                theta=tuple(float(x) for x in fit.theta_),
            )
        )
        return self.model
