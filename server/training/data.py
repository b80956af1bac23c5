"""What one fit reads from the study's database, in one short read transaction.

:func:`read_training_data` returns plain arrays and small records (no ORM objects, no
session), so the fit can run after the database was let go, in another thread or
process. On SQLite the read goes through a read-only engine whose transactions begin
DEFERRED: it reads one WAL snapshot and never takes (or waits for) the write lock that
every keypress needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.engine.episode import EpisodeLog
from server.study.config import StudyConfig
from server.study.models.study import Episode, Participant, Step
from server.study.models.training import ModelVersion, TrainerRun
from server.study.prior import DEMONSTRATION_OUTCOMES, Demonstrations, demonstrations
from server.training.runs import active_versions

__all__ = ["TrainingData", "VersionInfo", "count_learned", "read_training_data"]


@dataclass(frozen=True)
class VersionInfo:
    """What the fit needs of a stored model version."""

    version: int
    kind: str
    features: tuple[str, ...]
    memory: int
    theta: tuple[float, ...]
    prior: dict[str, float]
    n_steps: int
    dagger_round: int | None
    created_at: datetime | None = None

    @classmethod
    def of(cls, mv: ModelVersion) -> VersionInfo:
        return cls(
            version=mv.version,
            kind=mv.kind,
            features=tuple(mv.features),
            memory=int(mv.memory),
            theta=tuple(float(x) for x in mv.theta),
            prior={k: float(v) for k, v in mv.prior.items()},
            n_steps=int(mv.n_steps),
            dagger_round=mv.dagger_round,
            created_at=mv.created_at,
        )


@dataclass
class TrainingData:
    """The direct demonstrations (for p_me) and every ended ``learned`` episode, per map,
    as the engine's :class:`EpisodeLog` (``participant`` is a dense index over the
    study's participants, ``episode_id`` a dense index over episodes)."""

    demos: Demonstrations
    learned: dict[str, list[EpisodeLog]] = field(default_factory=dict)
    active_prior: VersionInfo | None = None
    active_learned: VersionInfo | None = None
    base: VersionInfo | None = None  # version 0: the features and memory every fit uses
    skipped_changed_map: int = 0
    # The newest round: ``episode_id`` of the learned episodes the active learned version
    # never saw (they ended after its fit began to read; before the first one, all).
    unseen: set[int] = field(default_factory=set)

    @property
    def n_learned_steps(self) -> int:
        return sum(e.n_steps for eps in self.learned.values() for e in eps)

    @property
    def n_learned_episodes(self) -> int:
        return sum(len(eps) for eps in self.learned.values())

    @property
    def active_version(self) -> int:
        """The version that serves the learned condition now: the active learned one, or
        (before the first) the active prior."""
        active = self.active_learned or self.active_prior
        return active.version if active is not None else 0


def _ended_learned(query: Any, study: StudyConfig, include_bots: bool) -> Any:
    """``query`` restricted to the study's ended, scored ``learned`` episodes (and their
    participants' platform)."""
    query = query.join(Participant, Participant.id == Episode.participant_id).where(
        Episode.study_id == study.id,
        Episode.condition == "learned",
        Episode.practice.is_(False),
        Episode.outcome.in_(DEMONSTRATION_OUTCOMES),
    )
    return query if include_bots else query.where(Participant.platform != "bot")


def _learned_episodes(session: Session, study: StudyConfig, include_bots: bool) -> Any:
    query = sa.select(
        Episode.id,
        Episode.participant_id,
        Episode.map_name,
        Episode.map_digest,
        Episode.goal,
        Episode.model_version,
        Episode.outcome,
        Episode.ended_at,
    ).order_by(Episode.started_at, Episode.id)
    return session.execute(_ended_learned(query, study, include_bots)).all()


def count_learned(
    session: Session,
    study: StudyConfig,
    include_bots: bool,
    *,
    ended_after: datetime | None = None,
) -> tuple[int, int]:
    """``(episodes, steps)`` of the study's ended learned episodes (that ended after
    ``ended_after``, if given): what a fit would see."""
    query = sa.select(sa.func.count(), sa.func.coalesce(sa.func.sum(Episode.n_steps), 0))
    if ended_after is not None:
        query = query.where(Episode.ended_at > ended_after)
    n, steps = session.execute(_ended_learned(query, study, include_bots)).one()
    return int(n), int(steps)


def _read_at(session: Session, study_id: str, active: VersionInfo | None) -> datetime | None:
    """When the fit that made ``active`` began to read: episodes that ended later are
    the ones it never saw (the newest round). None before the first learned version."""
    if active is None:
        return None
    read_at = session.scalar(
        sa.select(TrainerRun.data_read_at).where(
            TrainerRun.study_id == study_id, TrainerRun.model_version == active.version
        )
    )
    return read_at if read_at is not None else active.created_at  # made without a run


def read_training_data(session: Session, study: StudyConfig, *, include_bots: bool) -> TrainingData:
    """Everything one fit needs. Call inside one (read) transaction."""
    demos = demonstrations(session, study, include_bots=include_bots)
    active = active_versions(session, study.id)
    infos = {}
    for kind in ("prior", "learned"):
        v = active[kind]
        if v is not None:
            mv = session.get(ModelVersion, (study.id, v))
            if mv is not None:
                infos[kind] = VersionInfo.of(mv)
    base_mv = session.get(ModelVersion, (study.id, 0))
    data = TrainingData(
        demos=demos,
        active_prior=infos.get("prior"),
        active_learned=infos.get("learned"),
        base=VersionInfo.of(base_mv) if base_mv is not None else None,
    )
    digests = {name: grid.digest() for name, grid in study.grid_maps().items()}
    n_goals = {name: grid.n_goals for name, grid in study.grid_maps().items()}
    keep: dict[str, tuple[str, int, int, int, bool, bool]] = {}
    people: dict[str, int] = {}
    seen_before = _read_at(session, study.id, data.active_learned)
    for ep_id, person, map_name, digest, goal, version, outcome, ended in _learned_episodes(
        session, study, include_bots
    ):
        if digests.get(map_name) != digest:
            data.skipped_changed_map += 1
            continue
        people.setdefault(person, len(people))
        unseen = seen_before is None or ended is None or ended > seen_before
        keep[ep_id] = (
            map_name,
            int(goal),
            people[person],
            int(version or 0),
            outcome == "reached",
            unseen,
        )
    if not keep:
        return data
    rows: dict[str, list[tuple[Any, ...]]] = {ep: [] for ep in keep}
    steps = (
        sa.select(
            Step.episode_id,
            Step.state_before,
            Step.key,
            Step.effect,
            Step.action,
            Step.belief,
            Step.cost,
            Step.time,
            Step.client_time_ms,
            Step.seen,
            # what the page drew, where the key frame could not say it yet: the late
            # display its input log told (planned steps; the live assistant never read it)
            sa.func.coalesce(Step.prev_shown_ms, Step.prev_shown_late_ms),
            Step.queued,
            sa.func.coalesce(Step.prev_rtt_ms, Step.prev_rtt_late_ms),
        )
        .where(Step.episode_id.in_(list(keep)))
        .order_by(Step.episode_id, Step.seq)
    )
    for row in session.execute(steps):
        rows[row[0]].append(tuple(row[1:]))
    for index, (ep_id, (map_name, goal, person, version, reached, unseen)) in enumerate(
        keep.items()
    ):
        st = rows[ep_id]
        if not st:
            continue
        if unseen:
            data.unseen.add(index)
        G = n_goals[map_name]
        beliefs = np.empty((len(st) + 1, G))
        beliefs[0] = 1.0 / G  # the uniform prior before the first key
        beliefs[1:] = np.asarray([r[4] for r in st], dtype=float)
        log = EpisodeLog(
            goal=goal,
            condition="learned",
            model_version=version,
            states=np.asarray([r[0] for r in st], dtype=np.intp),
            inputs=np.asarray([r[1] for r in st], dtype=np.intp),
            effects=np.asarray([r[2] for r in st], dtype=np.intp),
            actions=np.asarray([r[3] for r in st], dtype=np.intp),
            beliefs=beliefs,
            q=np.zeros((len(st), 2)),
            cost=np.asarray([r[5] for r in st], dtype=float),
            time=np.asarray([r[6] for r in st], dtype=float),
            reached=reached,
            episode_id=index,
            participant=person,
            **_timing(st),
        )
        data.learned.setdefault(map_name, []).append(log)
    return data


def _timing(st: list[tuple[Any, ...]]) -> dict[str, Any]:
    """The EpisodeLog's timing arrays (server/engine/episode.py) from the steps' display
    facts (docs/data.md, "What the worker saw"): press_ms (``client_time_ms``), seen,
    shown_prev_ms (``prev_shown_ms``, else ``prev_shown_late_ms``), queued and
    rtt_prev_ms (``prev_rtt_ms``, else ``prev_rtt_late_ms``), NaN or
    the engine's -2 (seen) and -1 (queued) where a key did not say. An episode whose page
    said nothing of its display (the bots, a page before migration 0009) has none: the
    learner reads it as untimed."""
    press, seen, shown, queued, rtt = (list(col) for col in zip(*(r[7:] for r in st), strict=True))
    if all(v is None for v in seen) and all(v is None for v in shown):
        return {}

    def floats(values: list[Any]) -> np.ndarray:
        return np.asarray([np.nan if v is None else v for v in values], dtype=np.float64)

    def ints(values: list[Any], unknown: int) -> np.ndarray:
        return np.asarray([unknown if v is None else v for v in values], dtype=np.intp)

    return {
        "press_ms": floats(press),
        "seen": ints(seen, -2),
        "shown_prev_ms": floats(shown),
        "queued": ints(queued, -1),
        "rtt_prev_ms": floats(rtt),
    }
