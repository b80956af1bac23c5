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
from .features import encode_step, push_context
from .learn import MinCrossEntropy, TiltData, nll
from .predictor import UserModel

__all__ = ["Dagger", "RoundFit", "build_tilt_data", "step_contexts"]


def step_contexts(log: EpisodeLog, memory: int) -> NDArray[np.int64]:
    """History context before each input of an episode (the last ``memory`` steps)."""
    out = np.empty(log.n_steps, dtype=np.int64)
    ctx = 0
    for t in range(log.n_steps):
        out[t] = ctx
        ctx = push_context(
            ctx, encode_step(int(log.inputs[t]), int(log.effects[t]), int(log.actions[t])), memory
        )
    return out


def build_tilt_data(
    model: UserModel, episodes: Sequence[EpisodeLog], *, n_folds: int = 4
) -> TiltData:
    """Rows of identical (fold, goal, state, context, confident) merged, with counts.

    Episodes are assigned to folds by ``episode_id % n_folds``; the fold is the row's
    group, which is what the held-out lambda selection splits on.
    """
    memory, thr = model.memory, model.features.confidence
    cols = []
    for ep in episodes:
        if ep.n_steps == 0:
            continue
        T = ep.n_steps
        cols.append(
            np.stack(
                [
                    np.full(T, ep.episode_id % n_folds, dtype=np.int64),
                    np.full(T, ep.goal, dtype=np.int64),
                    ep.states.astype(np.int64),
                    step_contexts(ep, memory),
                    (ep.belief_max >= thr).astype(np.int64),
                    ep.inputs.astype(np.int64),
                ],
                axis=1,
            )
        )
    K, U = model.features.size, 5
    if not cols:
        return TiltData(
            np.zeros((0, U)), np.zeros((0, U, K)), np.zeros((0, U)), np.zeros(0, np.intp)
        )
    allrows = np.concatenate(cols)
    keys, inv = np.unique(allrows[:, :5], axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    R = keys.shape[0]
    counts = np.zeros((R, U))
    np.add.at(counts, (inv, allrows[:, 5]), 1.0)
    bound = model.bound_features
    logp0 = model.prior.log_policy[keys[:, 1], keys[:, 2], :]
    F = np.empty((R, U, K))
    # features depend on (state, context, confident), not on the fold: compute once each
    node_keys, node_inv = np.unique(keys[:, 2:5], axis=0, return_inverse=True)
    node_inv = node_inv.reshape(-1)
    node_F = bound.compute_many(node_keys[:, 0], node_keys[:, 1], node_keys[:, 2] > 0)
    F[:] = node_F[node_inv, keys[:, 1]]
    return TiltData(logp0, F, counts, keys[:, 0].astype(np.intp))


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
        self, model: UserModel, *, learner: MinCrossEntropy | None = None, n_folds: int = 4
    ) -> None:
        self.model = model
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
        data = build_tilt_data(self.model, episodes, n_folds=self.n_folds)
        return nll(np.asarray(self.model.theta), data)

    def refit(self) -> UserModel:
        data = build_tilt_data(self.prior_model, self.episodes, n_folds=self.n_folds)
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
