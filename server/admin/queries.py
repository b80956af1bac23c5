"""The admin side's reads of one study's data: the rows of each exported table, the
episodes the results score. (The model versions: ``Repository.list_model_versions``.)

Core ``SELECT`` statements and session queries only; nothing here writes or commits.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.study.models.base import Base
from server.study.models.study import Episode, Participant

__all__ = ["count_rows", "episodes_to_score", "scoped_rows"]

_EPISODE = Base.metadata.tables["episode"]
_PARTICIPANT = Base.metadata.tables["participant"]


def _scope(
    table: sa.Table, study_id: str, leave_out: Collection[str] = ()
) -> sa.ColumnElement[bool]:
    """The condition that keeps ``table``'s rows of ``study_id``: its own ``study_id``,
    or for steps their episode's and for events and answers their participant's; without
    the rows of the participants ``leave_out`` names (their own, their episodes', their
    steps', ...)."""
    out = sorted(leave_out)
    if table.name == "study":
        return table.c.id == study_id
    if table.name == "participant":
        keep = table.c.study_id == study_id
        return sa.and_(keep, table.c.id.not_in(out)) if out else keep
    if "study_id" in table.c and "participant_id" in table.c:  # the episodes
        keep = table.c.study_id == study_id
        return sa.and_(keep, table.c.participant_id.not_in(out)) if out else keep
    if "study_id" in table.c:
        return table.c.study_id == study_id
    if "episode_id" in table.c and "participant_id" not in table.c:
        episodes = sa.select(_EPISODE.c.id).where(_EPISODE.c.study_id == study_id)
        if out:
            episodes = episodes.where(_EPISODE.c.participant_id.not_in(out))
        return table.c.episode_id.in_(episodes)
    if "participant_id" in table.c:
        people = sa.select(_PARTICIPANT.c.id).where(_PARTICIPANT.c.study_id == study_id)
        if out:
            people = people.where(_PARTICIPANT.c.id.not_in(out))
        return table.c.participant_id.in_(people)
    raise ValueError(f"table {table.name} has no link to a study")


def scoped_rows(
    table: sa.Table,
    study_id: str,
    columns: Sequence[sa.ColumnElement[Any]],
    leave_out: Collection[str] = (),
) -> sa.Select[Any]:
    """``columns`` (of ``table``, or expressions over it) of ``table``'s rows of
    ``study_id``, in primary key order, without ``leave_out``'s participants' rows."""
    return (
        sa.select(*columns)
        .where(_scope(table, study_id, leave_out))
        .order_by(*table.primary_key.columns)
    )


def count_rows(table: sa.Table, study_id: str, leave_out: Collection[str] = ()) -> sa.Select[int]:
    """How many rows :func:`scoped_rows` gives."""
    return sa.select(sa.func.count()).select_from(table).where(_scope(table, study_id, leave_out))


def episodes_to_score(session: Session, study_id: str, *, include_bots: bool) -> Sequence[Episode]:
    """The study's scored (non-practice) episodes that were not restarted, of every
    attempt, in (participant, trial, attempt) order; platform ``bot`` left out unless
    ``include_bots``. (Which attempt counts is the caller's rule.)"""
    query = (
        sa.select(Episode)
        .join(Participant, Participant.id == Episode.participant_id)
        .where(
            Episode.study_id == study_id,
            Episode.practice.is_(False),
            Episode.outcome != "restarted",
        )
        .order_by(Episode.participant_id, Episode.trial_index, Episode.attempt)
    )
    if not include_bots:
        query = query.where(Participant.platform != "bot")
    return session.scalars(query).all()
