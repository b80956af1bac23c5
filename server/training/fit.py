"""One DAgger iteration on data read from the study (ALGORITHMS.md sections 2, 5, 6).

:func:`fit_iteration` is computation only (no database, no clock but the fit timer):

1. refit p_me (beta, w_time) by MaxEnt IOC on every direct/practice step (the same fit
   as ``assistlab models fit-prior``), or keep the active prior;
2. fit the minimum cross-entropy tilt of that prior on *all* stored steps of every
   ended ``learned`` episode of every version so far (DAgger aggregates), lambda chosen
   by held-out NLL over participant folds, as ``simulate`` does;
3. score the newest round (the learned episodes played under the active version): its
   NLL per step under the active model (which never saw them) and under the new model,
   held out by participant folds (each fold's steps scored by a fit on the other folds
   at the chosen lambda);
4. apply the acceptance rule of the study file's ``[training]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from datetime import datetime
from typing import Any

import numpy as np

from server.engine import FeatureSet, UserModel, World, soft_values
from server.engine.dagger import build_tilt_data
from server.engine.episode import EpisodeLog
from server.engine.learn import MinCrossEntropy, TiltData, nll
from server.study.config import StudyConfig
from server.study.prior import PriorFit, estimate_prior
from server.training.data import TrainingData, VersionInfo

__all__ = ["FitOutcome", "fit_iteration"]


@dataclass(frozen=True)
class FitOutcome:
    """What a fit found; the trainer stores it. ``theta`` is None when there were no
    learned steps (only the prior may have been refit)."""

    prior: PriorFit
    features: tuple[str, ...]
    memory: int
    theta: tuple[float, ...] | None
    lambda_: float | None
    cv_nll: dict[str, float]
    train_nll: float | None
    prior_nll: float | None  # the training steps under the refit prior alone (theta = 0)
    heldout_nll: float | None  # newest round, new model, participant folds
    heldout_nll_active: float | None  # newest round, active model
    heldout_steps: int
    n_steps: int
    n_episodes: int
    n_rows: int
    steps_per_map: dict[str, int]
    accepted: bool
    reason: str
    fit_seconds: float
    log: list[str] = field(default_factory=list)
    data_read_at: datetime | None = None  # set by the job that read the data

    @property
    def theta_by_feature(self) -> dict[str, float]:
        return dict(zip(self.features, self.theta or (), strict=False))


def _concat(parts: list[TiltData]) -> TiltData:
    return TiltData(
        np.concatenate([p.logp0 for p in parts]),
        np.concatenate([p.F for p in parts]),
        np.concatenate([p.counts for p in parts]),
        np.concatenate([p.group for p in parts]),
    )


def _refit_prior(data: TrainingData, study: StudyConfig) -> PriorFit:
    """p_me refit on every direct step (``refit_prior``), else the active prior kept;
    ``new`` when it saw another number of steps than the active prior did."""
    cfg = study.world_config()
    active = data.active_prior
    beta = active.prior.get("beta", 1.0) if active is not None else 1.0
    w_time = active.prior.get("w_time", cfg.w_time) if active is not None else cfg.w_time
    demos = data.demos
    fit = estimate_prior(demos, study, beta=beta, w_time=w_time, fit=study.training.refit_prior)
    if fit.nll is None:
        return fit
    return replace(fit, new=active is None or demos.n_steps != active.n_steps)


def _model(
    world: World, info: VersionInfo | None, prior: dict[str, float], fs: FeatureSet
) -> UserModel:
    sv = soft_values(world, beta=prior["beta"], w_time=prior["w_time"], w_input=prior["w_input"])
    theta = np.asarray(info.theta, float) if info is not None and info.kind == "learned" else None
    return UserModel(world, sv, features=fs, theta=theta, version=info.version if info else 0)


def _nothing(
    prior: PriorFit,
    names: tuple[str, ...],
    memory: int,
    reason: str,
    t0: float,
    log: list[str],
    n_steps: int = 0,
    n_episodes: int = 0,
    steps_per_map: dict[str, int] | None = None,
) -> FitOutcome:
    """A fit that stores no learned version (the prior refit may still be new)."""
    log.append(reason)
    return FitOutcome(
        prior=prior,
        features=names,
        memory=memory,
        theta=None,
        lambda_=None,
        cv_nll={},
        train_nll=None,
        prior_nll=None,
        heldout_nll=None,
        heldout_nll_active=None,
        heldout_steps=0,
        n_steps=n_steps,
        n_episodes=n_episodes,
        n_rows=0,
        steps_per_map=steps_per_map or {},
        accepted=False,
        reason=reason,
        fit_seconds=time.perf_counter() - t0,
        log=log,
    )


def fit_iteration(data: TrainingData, study: StudyConfig) -> FitOutcome:
    """One DAgger iteration; see the module's docstring."""
    t0 = time.perf_counter()
    log: list[str] = []
    cfg = study.world_config()
    grids = study.grid_maps()
    maps = sorted(set(data.demos.states) | set(data.learned))
    worlds = {name: World(grids[name], cfg) for name in maps}
    prior = _refit_prior(data, study)
    if prior.n_steps:
        log.append(
            f"prior p_me refit on {prior.n_steps} direct steps of {prior.n_episodes} "
            f"episodes: beta {prior.beta:.3f}, w_time {prior.w_time:.3f}"
        )
    base = data.base
    # version 0's features and memory, fixed when the study first started (docs/trainer.md)
    if base is not None:
        fs = FeatureSet(names=tuple(base.features), memory=base.memory)
    else:
        fs = study.feature_set()
    names, memory = fs.names, fs.memory
    tr = study.training
    n_folds = tr.folds
    # a key chosen before an automatic switch was in view is fit in the state the worker
    # saw (docs/users.md, "Timing"), from the page's display facts stored with it
    reaction = study.reaction_ms if tr.unseen == "perceived" else None
    prior_params = {"beta": prior.beta, "w_time": prior.w_time, "w_input": prior.w_input}
    active_version = data.active_version
    parts_all: list[TiltData] = []
    parts_new: list[TiltData] = []
    parts_active: list[TiltData] = []
    active_theta = np.zeros(fs.size)
    steps_per_map: dict[str, int] = {}
    for name in sorted(data.learned):
        eps: list[EpisodeLog] = data.learned[name]
        world = worlds[name]
        base_model = _model(world, None, prior_params, fs)
        folds = [ep.participant % n_folds for ep in eps]
        parts_all.append(
            build_tilt_data(base_model, eps, n_folds=n_folds, folds=folds, reaction_ms=reaction)
        )
        steps_per_map[name] = sum(ep.n_steps for ep in eps)
        recent = [ep for ep in eps if ep.episode_id in data.unseen]
        if recent:
            recent_folds = [ep.participant % n_folds for ep in recent]
            parts_new.append(
                build_tilt_data(
                    base_model, recent, n_folds=n_folds, folds=recent_folds, reaction_ms=reaction
                )
            )
            # the active model scores them with its own prior and theta
            active = data.active_learned or data.active_prior
            active_prior = active.prior if active is not None else prior_params
            active_model = _model(world, data.active_learned, active_prior, fs)
            active_theta = np.asarray(active_model.theta, float)
            parts_active.append(
                build_tilt_data(active_model, recent, n_folds=n_folds, reaction_ms=reaction)
            )
    n_steps = sum(steps_per_map.values())
    n_episodes = data.n_learned_episodes
    if not parts_all or n_steps == 0:
        return _nothing(prior, names, memory, "no learned steps to fit on", t0, log)
    all_data = _concat(parts_all)
    learner = MinCrossEntropy(lambdas=tuple(tr.lambdas), n_folds=n_folds).fit(all_data)
    theta = np.asarray(learner.theta_, float)
    log.append(
        f"tilt fit on {n_steps} steps of {n_episodes} learned episodes ({all_data.logp0.shape[0]} "
        f"rows): lambda {learner.lambda_:g}, train NLL {learner.train_nll_:.4f}"
    )
    heldout = heldout_active = None
    heldout_steps = 0
    if parts_new:
        new_data = _concat(parts_new)
        heldout_steps = int(new_data.n_steps)
        heldout_active = nll(active_theta, _concat(parts_active))
        total, count = 0.0, 0.0
        for f in np.unique(new_data.group).tolist():
            test = new_data.subset(new_data.group == f)
            train = all_data.subset(all_data.group != f)
            th = learner.fit_lambda(train, learner.lambda_) if train.n_steps else np.zeros(fs.size)
            total += nll(th, test) * test.n_steps
            count += test.n_steps
        heldout = total / count if count else None
    if heldout is None or heldout_active is None:
        # Nothing ended since the active version was stored: this fit saw the data it
        # saw. Store nothing learned (the prior refit, if any, still stands).
        why = (
            f"no learned episode ended since version {active_version} was stored: "
            "nothing new to learn from or to compare on"
        )
        return _nothing(prior, names, memory, why, t0, log, n_steps, n_episodes, steps_per_map)
    limit = heldout_active + tr.max_nll_increase
    accepted = heldout <= limit
    verdict = "accepted" if accepted else "rejected"
    sign = "<=" if accepted else ">"
    reason = (
        f"{verdict}: held-out NLL on the newest round ({heldout_steps} steps the active "
        f"version {active_version} never saw) {heldout:.4f} {sign} active "
        f"{heldout_active:.4f} + margin {tr.max_nll_increase:g}"
    )
    log.append(reason)
    return FitOutcome(
        prior=prior,
        features=tuple(names),
        memory=memory,
        theta=tuple(float(x) for x in theta),
        lambda_=float(learner.lambda_),
        cv_nll={f"{k:g}": float(v) for k, v in learner.cv_nll_.items()},
        train_nll=float(learner.train_nll_),
        prior_nll=float(nll(np.zeros(fs.size), all_data)),
        heldout_nll=None if heldout is None else float(heldout),
        heldout_nll_active=None if heldout_active is None else float(heldout_active),
        heldout_steps=heldout_steps,
        n_steps=n_steps,
        n_episodes=n_episodes,
        n_rows=int(all_data.logp0.shape[0]),
        steps_per_map=steps_per_map,
        accepted=accepted,
        reason=reason,
        fit_seconds=time.perf_counter() - t0,
        log=log,
    )


def outcome_metrics(outcome: FitOutcome) -> dict[str, Any]:
    """The ``model_version.metrics`` JSON of a fit."""
    return {
        "cv_nll": outcome.cv_nll,
        "rows": outcome.n_rows,
        "prior_nll": outcome.prior_nll,
        "steps_per_map": outcome.steps_per_map,
        "prior_refit": {
            "beta": outcome.prior.beta,
            "w_time": outcome.prior.w_time,
            "n_steps": outcome.prior.n_steps,
            "nll": outcome.prior.nll,
        },
    }
