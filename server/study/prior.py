"""The prior p_me, fitted on the study's own direct teleoperation (no web code).

Practice rounds are played in ``direct`` (no assistance), and so are the scored trials
of the ``direct`` condition: both are demonstrations of how workers teleoperate alone,
with the goal known. :func:`fit_prior` fits p_me's ``beta`` and time weight on all of
them by maximum likelihood (MaxEnt IOC, ALGORITHMS.md section 2; one fit across the
study's maps: :func:`estimate_prior`, which the trainer's refit uses too) and stores the
result as a new model version of kind ``prior`` (:func:`prior_version`). New
episodes of every condition then use it (``play.model_version_for``); running ones keep
the version they started with.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from datetime import datetime

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.engine import World
from server.engine.predictor import MaxEntPrior
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.study import Episode, Participant, Step
from server.study.models.training import ModelVersion
from server.study.repository import Repository
from server.version import code_version

__all__ = [
    "DEMONSTRATION_OUTCOMES",
    "Demonstrations",
    "PriorFit",
    "demonstrations",
    "estimate_prior",
    "fit_prior",
    "prior_version",
]

# Ended episodes: the goal is known and every stored key is a real demonstration (a
# restarted or excluded attempt's keys were pressed like any other).
DEMONSTRATION_OUTCOMES = ("reached", "step_limit", "restarted", "excluded", "abandoned")


@dataclass
class Demonstrations:
    """Direct-teleoperation steps per map: ``(state, input, goal)`` arrays."""

    states: dict[str, list[int]] = field(default_factory=dict)
    inputs: dict[str, list[int]] = field(default_factory=dict)
    goals: dict[str, list[int]] = field(default_factory=dict)
    episodes: int = 0
    skipped_changed_map: int = 0  # episodes played on another version of a map file

    @property
    def n_steps(self) -> int:
        return sum(len(v) for v in self.states.values())


def demonstrations(
    session: Session, study: StudyConfig, *, include_bots: bool = False
) -> Demonstrations:
    """Every stored step of the study's ended ``direct`` episodes (practice rounds and
    direct trials) on the study's current maps. Bots' episodes are left out unless
    ``include_bots`` (they are rehearsal, not workers)."""
    grids = study.grid_maps()
    digests = {name: grid.digest() for name, grid in grids.items()}
    query = (
        sa.select(Episode.id, Episode.map_name, Episode.map_digest, Episode.goal)
        .join(Participant, Participant.id == Episode.participant_id)
        .where(
            Episode.study_id == study.id,
            Episode.condition == "direct",
            Episode.outcome.in_(DEMONSTRATION_OUTCOMES),
        )
        .order_by(Episode.started_at, Episode.id)
    )
    if not include_bots:
        query = query.where(Participant.platform != "bot")
    out = Demonstrations()
    keep: dict[str, tuple[str, int]] = {}
    for episode_id, map_name, digest, goal in session.execute(query).all():
        if digests.get(map_name) != digest:
            out.skipped_changed_map += 1
            continue
        keep[episode_id] = (map_name, int(goal))
    out.episodes = len(keep)
    if not keep:
        return out
    steps = (
        sa.select(Step.episode_id, Step.state_before, Step.key)
        .where(Step.episode_id.in_(list(keep)))
        .order_by(Step.episode_id, Step.seq)
    )
    for episode_id, state, key in session.execute(steps).all():
        map_name, goal = keep[episode_id]
        out.states.setdefault(map_name, []).append(int(state))
        out.inputs.setdefault(map_name, []).append(int(key))
        out.goals.setdefault(map_name, []).append(goal)
    return out


@dataclass(frozen=True)
class PriorFit:
    """p_me's parameters fitted on direct teleoperation (or kept, without data), what the
    fit saw, and what became of it: the one result type of both prior fits, ``assistlab
    models fit-prior`` (:func:`fit_prior`) and the trainer's refit
    (``server/training/fit.py``).

    ``nll`` is None when nothing was fitted; ``new``: fitted on more direct steps than
    the active prior saw, so worth storing; ``version``: the stored version, if any."""

    beta: float
    w_time: float
    w_input: float
    n_steps: int
    n_episodes: int
    nll: float | None
    skipped_changed_map: int = 0
    new: bool = False
    version: ModelVersion | None = None

    @property
    def params(self) -> dict[str, float]:
        """The ``prior`` column of a model version (and soft_values' arguments)."""
        return {"beta": self.beta, "w_time": self.w_time, "w_input": self.w_input}


def estimate_prior(
    data: Demonstrations,
    study: StudyConfig,
    *,
    beta: float = 1.0,
    w_time: float | None = None,
    fit: bool = True,
) -> PriorFit:
    """p_me by maximum likelihood (MaxEnt IOC, ALGORITHMS.md section 2) on ``data``, one
    fit across the study's maps; with no steps (or ``fit`` False) ``beta`` and ``w_time``
    are kept (``w_time`` defaults to the study's world config). Computation only."""
    config = study.world_config()
    kept_w_time = config.w_time if w_time is None else w_time
    if not (fit and data.n_steps):
        return PriorFit(beta, kept_w_time, float(config.w_input), 0, 0, None)
    grids = study.grid_maps()
    worlds = {name: World(grids[name], config) for name in data.states}
    found = MaxEntPrior().fit_many(
        [
            (worlds[name], data.states[name], data.inputs[name], data.goals[name])
            for name in sorted(data.states)
        ]
    )
    return PriorFit(
        float(found.beta_),
        float(found.w_time_),
        float(config.w_input),
        data.n_steps,
        data.episodes,
        float(found.nll_),
        skipped_changed_map=data.skipped_changed_map,
        new=True,
    )


def prior_version(
    study_id: str,
    fit: PriorFit,
    *,
    features: list[str],
    memory: int,
    parent_version: int | None,
    reason: str,
    note: str,
    now: datetime,
    fit_seconds: float | None = None,
) -> ModelVersion:
    """The model version row of a refit prior (kind ``prior``, theta 0, accepted and
    active from ``now``), as both prior fits store it."""
    return ModelVersion(
        study_id=study_id,
        kind="prior",
        features=features,
        memory=memory,
        theta=[0.0] * len(features),
        lambda_=0.0,
        prior=fit.params,
        n_steps=fit.n_steps,
        n_episodes=fit.n_episodes,
        heldout_nll=None,
        train_nll=fit.nll,
        status="accepted",
        reason=reason,
        parent_version=parent_version,
        dagger_round=0,
        fit_seconds=fit_seconds,
        code_version=code_version(),
        created_at=now,
        activated_at=now,
        note=note,
    )


def fit_prior(
    session: Session,
    study: StudyConfig,
    *,
    min_steps: int = 1,
    include_bots: bool = False,
    note: str | None = None,
) -> PriorFit:
    """Fit p_me on the study's direct-teleoperation data and store it as the next model
    version (kind ``prior``, theta = 0), unless there are fewer than ``min_steps``
    steps. Does not commit: the caller's unit of work does."""
    if min_steps < 1:
        raise ValueError(f"min_steps must be >= 1, got {min_steps}")
    data = demonstrations(session, study, include_bots=include_bots)
    result = replace(
        estimate_prior(data, study),
        n_steps=data.n_steps,
        n_episodes=data.episodes,
        skipped_changed_map=data.skipped_changed_map,
    )
    if data.n_steps < min_steps:
        return result
    repo = Repository(session)
    if repo.lock_study(study.id) is None:
        raise LookupError(f"study {study.id!r} is not in the database: start the server once")
    base = repo.get_model_version(study.id, 0)
    mv = repo.add_model_version(
        prior_version(
            study.id,
            result,
            features=list(base.features) if base is not None else list(study.feature_set().names),
            memory=base.memory if base is not None else study.feature_memory,
            parent_version=repo.latest_model_version(study.id, "prior"),
            reason="prior refit by assistlab models fit-prior",
            note=note
            or f"prior p_me refit on {data.n_steps} direct steps of {data.episodes} episodes",
            now=utcnow(),
        )
    )
    return replace(result, version=mv)
