"""Every query of the admin side (no web code): participants, episodes, steps, models,
and the counts behind the live summary.

:class:`AdminRepository` wraps one ``Session`` and one study id: nothing of another
study is ever returned, so a process only shows the study it serves. It never commits
(the caller's unit of work does) and never writes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Generic, TypeVar

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.admin.timing import Timing, derived_step_columns, participant_timing
from server.study.models.study import (
    PARTICIPANT_STATUSES,
    Episode,
    Event,
    Keydown,
    Participant,
    Step,
    SurveyAnswer,
)
from server.study.models.training import ModelVersion

__all__ = [
    "MAX_LIMIT",
    "AdminRepository",
    "EpisodeFilter",
    "Page",
    "ParticipantFilter",
    "ParticipantRow",
    "Playing",
]

MAX_LIMIT = 1000  # the largest page a list query returns
T = TypeVar("T")


@dataclass(frozen=True)
class ParticipantFilter:
    """Which participants to list; ``None`` matches anything. ``created_since`` is
    inclusive, ``created_until`` exclusive (aware datetimes)."""

    status: str | None = None
    condition: str | None = None
    platform: str | None = None
    created_since: datetime | None = None
    created_until: datetime | None = None
    limit: int = 100
    offset: int = 0


@dataclass(frozen=True)
class EpisodeFilter:
    """Which episodes to list; ``None`` matches anything."""

    participant: str | None = None
    condition: str | None = None
    outcome: str | None = None
    model_version: int | None = None
    practice: bool | None = None
    limit: int = 100
    offset: int = 0


@dataclass(frozen=True)
class Page(Generic[T]):
    """One page of a list: ``total`` rows match the filter, ``items`` is the page."""

    total: int
    items: Sequence[T]


@dataclass(frozen=True)
class ParticipantRow:
    """A participant with its episode count (every attempt, practice included) and the
    summed ``user_cost`` of its ended scored trials (practice and restarted attempts
    left out)."""

    participant: Participant
    episodes: int
    user_cost: float


@dataclass(frozen=True)
class Playing:
    """A running episode with its stored steps and the time of its last one."""

    episode: Episode
    n_steps: int
    last_key_at: datetime | None


def _check_page(limit: int, offset: int) -> None:
    if not 1 <= limit <= MAX_LIMIT:
        raise ValueError(f"limit must be 1 to {MAX_LIMIT}, got {limit}")
    if offset < 0:
        raise ValueError(f"offset must be >= 0, got {offset}")


class AdminRepository:
    """The admin side's read queries over one session, for one study."""

    def __init__(self, session: Session, study_id: str) -> None:
        self.session = session
        self.study_id = study_id

    def _count(self, query: sa.Select[Any]) -> int:
        counted = sa.select(sa.func.count()).select_from(query.subquery())
        return int(self.session.scalar(counted) or 0)

    # --- participants -----------------------------------------------------------------

    def participants(self, f: ParticipantFilter) -> Page[ParticipantRow]:
        """Participants matching ``f``, newest first."""
        _check_page(f.limit, f.offset)
        query = sa.select(Participant).where(Participant.study_id == self.study_id)
        for column, value in (
            (Participant.status, f.status),
            (Participant.condition, f.condition),
            (Participant.platform, f.platform),
        ):
            if value is not None:
                query = query.where(column == value)
        if f.created_since is not None:
            query = query.where(Participant.created_at >= f.created_since)
        if f.created_until is not None:
            query = query.where(Participant.created_at < f.created_until)
        total = self._count(query)
        page = self.session.scalars(
            query.order_by(Participant.created_at.desc(), Participant.id.desc())
            .limit(f.limit)
            .offset(f.offset)
        ).all()
        stats = self.episode_stats([p.id for p in page])
        rows = [ParticipantRow(p, *stats.get(p.id, (0, 0.0))) for p in page]
        return Page(total=total, items=rows)

    def episode_stats(self, participant_ids: Sequence[str]) -> dict[str, tuple[int, float]]:
        """Participant id -> (episodes, user cost) as in :class:`ParticipantRow`, for
        those of ``participant_ids`` that have episodes."""
        if not participant_ids:
            return {}
        scored = sa.and_(
            Episode.practice.is_(False), Episode.outcome.not_in(("running", "restarted"))
        )
        query = (
            sa.select(
                Episode.participant_id,
                sa.func.count(),
                sa.func.coalesce(sa.func.sum(sa.case((scored, Episode.user_cost))), 0.0),
            )
            .where(Episode.participant_id.in_(participant_ids))
            .group_by(Episode.participant_id)
        )
        return {pid: (int(n), float(cost)) for pid, n, cost in self.session.execute(query)}

    def participant(self, participant_id: str) -> Participant | None:
        """The participant, if it is one of this study's."""
        p = self.session.get(Participant, participant_id)
        return p if p is not None and p.study_id == self.study_id else None

    def participant_episodes(self, participant_id: str) -> Sequence[Episode]:
        query = (
            sa.select(Episode)
            .where(Episode.participant_id == participant_id, Episode.study_id == self.study_id)
            .order_by(Episode.trial_index, Episode.attempt)
        )
        return self.session.scalars(query).all()

    def survey(self, participant_id: str) -> dict[str, str]:
        query = (
            sa.select(SurveyAnswer.item, SurveyAnswer.value)
            .where(SurveyAnswer.participant_id == participant_id)
            .order_by(SurveyAnswer.id)
        )
        return {item: value for item, value in self.session.execute(query)}

    def events(self, participant_id: str) -> Sequence[Event]:
        query = sa.select(Event).where(Event.participant_id == participant_id).order_by(Event.id)
        return self.session.scalars(query).all()

    # --- episodes and steps -----------------------------------------------------------

    def episodes(self, f: EpisodeFilter) -> Page[Episode]:
        """Episodes matching ``f``, newest first."""
        _check_page(f.limit, f.offset)
        query = sa.select(Episode).where(Episode.study_id == self.study_id)
        for column, value in (
            (Episode.participant_id, f.participant),
            (Episode.condition, f.condition),
            (Episode.outcome, f.outcome),
            (Episode.model_version, f.model_version),
            (Episode.practice, f.practice),
        ):
            if value is not None:
                query = query.where(column == value)
        total = self._count(query)
        items = self.session.scalars(
            query.order_by(Episode.started_at.desc(), Episode.id.desc())
            .limit(f.limit)
            .offset(f.offset)
        ).all()
        return Page(total=total, items=items)

    def episode(self, episode_id: str) -> Episode | None:
        """The episode, if it is one of this study's."""
        e = self.session.get(Episode, episode_id)
        return e if e is not None and e.study_id == self.study_id else None

    def steps(self, episode_id: str) -> Sequence[Step]:
        query = sa.select(Step).where(Step.episode_id == episode_id).order_by(Step.seq)
        return self.session.scalars(query).all()

    def steps_with_display(self, episode_id: str) -> list[tuple[Step, dict[str, Any]]]:
        """The episode's steps by ``seq``, each with its derived display facts
        (server/admin/timing.py: ``typed_ahead``, ``since_shown_ms``, ...)."""
        derived = derived_step_columns()
        query = sa.select(Step, *derived).where(Step.episode_id == episode_id).order_by(Step.seq)
        names = [d.name for d in derived]
        return [
            (row[0], dict(zip(names, row[1:], strict=True))) for row in self.session.execute(query)
        ]

    def timing(self, participant_ids: Sequence[str]) -> dict[str, Timing]:
        """The round trips and keys typed ahead of these participants."""
        return participant_timing(self.session, self.study_id, participant_ids)

    def keydowns(self, episode_id: str) -> Sequence[Keydown]:
        query = sa.select(Keydown).where(Keydown.episode_id == episode_id).order_by(Keydown.n)
        return self.session.scalars(query).all()

    # --- models -----------------------------------------------------------------------

    def model_versions(self) -> Sequence[ModelVersion]:
        query = (
            sa.select(ModelVersion)
            .where(ModelVersion.study_id == self.study_id)
            .order_by(ModelVersion.version)
        )
        return self.session.scalars(query).all()

    # --- the live summary -------------------------------------------------------------

    def playing(self, since: datetime) -> Sequence[Playing]:
        """Running episodes that got a key, or started, at ``since`` or later (oldest
        start first)."""
        last = (
            sa.select(
                Step.episode_id,
                sa.func.count().label("n"),
                sa.func.max(Step.received_at).label("last"),
            )
            .join(Episode, Episode.id == Step.episode_id)
            .where(Episode.study_id == self.study_id, Episode.outcome == "running")
            .group_by(Step.episode_id)
            .subquery()
        )
        query = (
            sa.select(Episode, last.c.n, last.c.last)
            .outerjoin(last, last.c.episode_id == Episode.id)
            .where(
                Episode.study_id == self.study_id,
                Episode.outcome == "running",
                sa.or_(Episode.started_at >= since, last.c.last >= since),
            )
            .order_by(Episode.started_at, Episode.id)
        )
        return [Playing(e, int(n or 0), at) for e, n, at in self.session.execute(query)]

    def steps_since(self, since: datetime) -> int:
        """Steps of this study stored at ``since`` or later. Only episodes running or
        ended since then are looked at, so the step table is read through its
        (episode_id, seq) index, not scanned."""
        recent = sa.select(Episode.id).where(
            Episode.study_id == self.study_id,
            sa.or_(Episode.outcome == "running", Episode.ended_at >= since),
        )
        query = (
            sa.select(sa.func.count())
            .select_from(Step)
            .where(Step.episode_id.in_(recent), Step.received_at >= since)
        )
        return int(self.session.scalar(query) or 0)

    def participants_by_status(self) -> dict[str, int]:
        """Participants per status, every status listed (0 for none)."""
        query = (
            sa.select(Participant.status, sa.func.count())
            .where(Participant.study_id == self.study_id)
            .group_by(Participant.status)
        )
        counts = {str(status): int(n) for status, n in self.session.execute(query)}
        return {status: counts.get(status, 0) for status in PARTICIPANT_STATUSES}

    def episodes_by_state(self) -> dict[str, int]:
        """``{"running": n, "ended": n}``: episodes still running, and every other."""
        query = (
            sa.select(Episode.outcome, sa.func.count())
            .where(Episode.study_id == self.study_id)
            .group_by(Episode.outcome)
        )
        counts = {str(outcome): int(n) for outcome, n in self.session.execute(query)}
        running = counts.pop("running", 0)
        return {"running": running, "ended": sum(counts.values())}
