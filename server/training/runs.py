"""Queries of the trainer's records: runs, the lease, the active model versions.

Every function takes a SQLAlchemy ``Session`` and never commits: the caller's unit of
work does.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.study.models.training import ModelVersion, TrainerRun

__all__ = ["NOTIFY_CHANNEL", "active_version", "active_versions", "list_runs", "request_fit"]

# The trainer notifies this channel (payload: the study id) on PostgreSQL when it stored
# a version; every app process's model watcher listens (server/training/hotswap.py).
NOTIFY_CHANNEL = "assistlab_models"


def active_version(session: Session, study_id: str, kind: str) -> int | None:
    """The newest ``accepted`` version of ``kind`` (``prior`` or ``learned``), or None."""
    query = sa.select(sa.func.max(ModelVersion.version)).where(
        ModelVersion.study_id == study_id,
        ModelVersion.kind == kind,
        ModelVersion.status == "accepted",
    )
    latest = session.scalar(query)
    return None if latest is None else int(latest)


def active_versions(session: Session, study_id: str) -> dict[str, int | None]:
    """``{"prior": v, "learned": v}``: what new episodes use (learned falls back to the
    prior in :func:`server.study.play.model_version_for` while it is None)."""
    return {kind: active_version(session, study_id, kind) for kind in ("prior", "learned")}


def request_fit(session: Session, study_id: str, *, requested_by: str) -> TrainerRun:
    """Ask the trainer for a fit now (``POST /admin/api/train``): a ``requested`` run that
    the next trainer to look picks up. A request already waiting is returned instead of
    queueing a second one."""
    waiting = session.scalars(
        sa.select(TrainerRun)
        .where(TrainerRun.study_id == study_id, TrainerRun.status == "requested")
        .order_by(TrainerRun.id)
        .limit(1)
    ).first()
    if waiting is not None:
        return waiting
    run = TrainerRun(
        study_id=study_id, trigger="manual", status="requested", requested_by=requested_by
    )
    session.add(run)
    session.flush()
    return run


def list_runs(
    session: Session, study_id: str, *, status: str | None = None, limit: int = 100
) -> Sequence[TrainerRun]:
    """The study's trainer runs, newest first."""
    query = sa.select(TrainerRun).where(TrainerRun.study_id == study_id)
    if status is not None:
        query = query.where(TrainerRun.status == status)
    return session.scalars(query.order_by(TrainerRun.id.desc()).limit(limit)).all()
