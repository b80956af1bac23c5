"""The study's Prolific rows in the database: its Prolific studies (table ``posting``,
kind ``study``) and its Prolific participants."""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.requester.prolific.client import PLATFORM
from server.study.models.payment import Posting
from server.study.models.study import Participant

__all__ = ["created_ids", "study_participants", "study_postings"]


def study_postings(session: Session, study_id: str) -> Sequence[Posting]:
    """The study's Prolific studies, oldest first."""
    return session.scalars(
        sa.select(Posting)
        .where(
            Posting.study_id == study_id,
            Posting.platform == PLATFORM,
            Posting.kind == "study",
        )
        .order_by(Posting.id)
    ).all()


def created_ids(session: Session, study_id: str) -> list[str]:
    """Prolific's ids of the study's created Prolific studies."""
    return [
        str(p.external_id)
        for p in study_postings(session, study_id)
        if p.status == "created" and p.external_id
    ]


def study_participants(session: Session, study_id: str) -> list[Participant]:
    """The study's Prolific participants, in the order they joined."""
    return list(
        session.scalars(
            sa.select(Participant)
            .where(Participant.study_id == study_id, Participant.platform == PLATFORM)
            .order_by(Participant.created_at, Participant.id)
        )
    )
