"""The study's attention options (``[attention]``, docs/study-config.md): the controls
check after the instructions and the end of a participant's part after an idle timeout.
Service functions over a session (one transaction each, the caller's); no web code."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timedelta

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.study.comprehension import Graded, grade
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.study import Episode, Event, Participant, Step
from server.study.play import close_episode
from server.study.repository import Repository
from server.study.service import advance

__all__ = ["CheckState", "NotNow", "abandon_idle", "answer_check", "check_passed", "check_state"]


class NotNow(Exception):
    """The participant is not at the step this call belongs to; the message says why."""


@dataclass(frozen=True)
class CheckState:
    tries: int
    tries_left: int
    passed: bool


def check_state(
    session: Session, study: StudyConfig, participant: Participant
) -> CheckState | None:
    """Where the participant stands with the controls check (None: the study has none)."""
    tries = study.attention.comprehension_tries
    if tries == 0:
        return None
    attempts = Repository(session).comprehension_attempts(participant.id)
    return CheckState(
        tries=tries,
        tries_left=max(0, tries - len(attempts)),
        passed=any(a.get("passed") is True for a in attempts),
    )


def check_passed(session: Session, study: StudyConfig, participant: Participant) -> bool:
    """The participant may start the game: no check, or it was passed."""
    state = check_state(session, study, participant)
    return state is None or state.passed


def answer_check(
    session: Session, study: StudyConfig, participant: Participant, answers: Mapping[str, int]
) -> tuple[Graded, int]:
    """Grade one try and store it (event ``comprehension``); the last wrong try makes the
    participant ``screened_out``. Returns the grade and the tries left. A check passed
    already is passed again without a try. ValueError: answers that are not valid."""
    state = check_state(session, study, participant)
    if state is None:
        raise NotNow("this study has no controls check")
    if state.passed:
        return Graded(passed=True, wrong=[]), state.tries_left
    if participant.status != "consented":
        raise NotNow(
            "the controls check comes after consent and before the game "
            f"(status: {participant.status})"
        )
    graded = grade(answers)
    Repository(session).insert_event(
        Event(
            participant_id=participant.id,
            kind="comprehension",
            payload={
                "attempt": state.tries - state.tries_left + 1,
                "answers": dict(answers),
                "wrong": graded.wrong,
                "passed": graded.passed,
            },
        )
    )
    left = state.tries_left - 1
    if not graded.passed and left == 0:
        advance(session, participant, "screened_out")
    return graded, left


def abandon_idle(session: Session, participant: Participant, idle_s: float) -> None:
    """End the part of a participant whose page saw no key for the idle timeout: the
    running trial ends ``abandoned``, an event ``idle`` (``phase: abandoned``) is stored,
    the participant is ``abandoned`` and its game socket loses its claim."""
    if participant.status == "abandoned":
        return
    if participant.status != "started":
        raise NotNow(
            f"only a participant playing the trials can be idle (status: {participant.status})"
        )
    _end_part(session, participant, {"phase": "abandoned", "idle_s": idle_s})


def _end_part(session: Session, participant: Participant, payload: dict[str, object]) -> None:
    """The running trial ends ``abandoned``, an event ``idle`` with ``payload`` says why,
    and the participant is ``abandoned`` (its game socket's claim is cleared)."""
    running = session.scalars(
        sa.select(Episode).where(
            Episode.participant_id == participant.id, Episode.outcome == "running"
        )
    ).all()
    for episode in running:
        close_episode(session, episode, "abandoned")
    Repository(session).insert_event(
        Event(
            participant_id=participant.id,
            episode_id=running[0].id if running else None,
            kind="idle",
            payload=payload,
        )
    )
    participant.live_socket = None
    advance(session, participant, "abandoned")


# Statuses that hold a condition slot while the trials are still ahead or under way.
STALE_STATUSES = ("allocated", "consented", "started")


def abandon_stale(
    session: Session, study: StudyConfig, *, now: datetime | None = None, limit: int = 500
) -> list[str]:
    """Mark ``abandoned`` every participant of ``study`` not yet through the trials
    whose last activity (a change of its row, a stored key, an event) is older than
    ``study.stale_after_minutes``; their running trials end ``abandoned`` and an event
    ``idle`` (``phase: stale``) records why. Frees their condition slots (the
    least-filled count leaves out who left early). Returns their ids, at most ``limit``
    a call (the trainer's scheduler calls it every minute)."""
    minutes = study.stale_after_minutes
    if minutes <= 0:
        return []
    cutoff = (now or utcnow()) - timedelta(minutes=minutes)
    last_step = (
        sa.select(sa.func.max(Step.received_at))
        .join(Episode, Episode.id == Step.episode_id)
        .where(Episode.participant_id == Participant.id)
        .scalar_subquery()
    )
    last_event = (
        sa.select(sa.func.max(Event.created_at))
        .where(Event.participant_id == Participant.id)
        .scalar_subquery()
    )
    stale = session.scalars(
        sa.select(Participant)
        .where(
            Participant.study_id == study.id,
            Participant.status.in_(STALE_STATUSES),
            Participant.updated_at < cutoff,
            sa.or_(last_step.is_(None), last_step < cutoff),
            sa.or_(last_event.is_(None), last_event < cutoff),
        )
        .order_by(Participant.updated_at)
        .limit(limit)
        .with_for_update(skip_locked=True, key_share=True)
    ).all()
    for participant in stale:
        _end_part(session, participant, {"phase": "stale", "after_minutes": minutes})
    return [p.id for p in stale]
