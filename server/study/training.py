"""Fitting models on the study's own data (no web code): the prior p_me from direct
teleoperation.

Practice rounds are played in ``direct`` (no assistance), and so are the scored trials
of the ``direct`` condition: both are demonstrations of how workers teleoperate alone,
with the goal known. :func:`fit_prior` fits p_me's ``beta`` and time weight on all of
them by maximum likelihood (MaxEnt IOC, ALGORITHMS.md section 2; one fit across the
study's maps) and stores the result as a new model version of kind ``prior``. New
episodes of every condition then use it (``play.model_version_for``); running ones keep
the version they started with.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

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

__all__ = ["DEMONSTRATION_OUTCOMES", "Demonstrations", "PriorFit", "demonstrations", "fit_prior"]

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


@dataclass(frozen=True)
class PriorFit:
    """The outcome of :func:`fit_prior`: the stored version (None if there was no data
    and nothing was stored) and what the fit saw."""

    version: ModelVersion | None
    beta: float
    w_time: float
    w_input: float
    n_steps: int
    n_episodes: int
    nll: float | None
    skipped_changed_map: int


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
    grids = study.grid_maps()
    config = study.world_config()
    worlds = {name: World(grids[name], config) for name in data.states}
    beta, w_time, nll = 1.0, config.w_time, None  # the defaults, with no data
    if data.n_steps:
        fit = MaxEntPrior().fit_many(
            [
                (worlds[name], data.states[name], data.inputs[name], data.goals[name])
                for name in sorted(data.states)
            ]
        )
        beta, w_time, nll = float(fit.beta_), float(fit.w_time_), float(fit.nll_)
    result = PriorFit(
        version=None,
        beta=beta,
        w_time=w_time,
        w_input=float(config.w_input),
        n_steps=data.n_steps,
        n_episodes=data.episodes,
        nll=nll,
        skipped_changed_map=data.skipped_changed_map,
    )
    if data.n_steps < min_steps:
        return result
    repo = Repository(session)
    now = utcnow()
    if repo.lock_study(study.id) is None:
        raise LookupError(f"study {study.id!r} is not in the database: start the server once")
    base = repo.get_model_version(study.id, 0)
    memory = base.memory if base is not None else study.feature_memory
    features = list(base.features) if base is not None else list(study.feature_set().names)
    mv = repo.add_model_version(
        ModelVersion(
            study_id=study.id,
            kind="prior",
            features=features,
            memory=memory,
            theta=[0.0] * len(features),
            lambda_=0.0,
            prior={"beta": beta, "w_time": w_time, "w_input": float(config.w_input)},
            n_steps=data.n_steps,
            heldout_nll=None,
            n_episodes=data.episodes,
            train_nll=nll,
            status="accepted",
            reason="prior refit by assistlab models fit-prior",
            parent_version=repo.latest_model_version(study.id, "prior"),
            dagger_round=0,
            code_version=code_version(),
            created_at=now,
            activated_at=now,
            note=note
            or f"prior p_me refit on {data.n_steps} direct steps of {data.episodes} episodes",
        )
    )
    return replace(result, version=mv)
