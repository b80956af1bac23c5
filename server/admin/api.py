"""The admin JSON API, ``/admin/api`` (docs/api.md): what the console's pages fetch and
what a researcher's scripts call with a bearer token.

Each route authenticates first (its first parameter is :data:`ReadDep` or
:data:`WriteDep`), parses its query into a filter, calls one function of
``server/admin/service.py`` in one short transaction and returns its pydantic model.
Only the study this process serves is visible.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from sqlalchemy.orm import Session

from server.admin import service
from server.admin.auth import ADMIN_ERRORS, ReadDep, WriteDep
from server.admin.repository import MAX_LIMIT, EpisodeFilter, ParticipantFilter
from server.admin.schemas import (
    EpisodeDetail,
    EpisodePage,
    KeydownList,
    ModelList,
    ParticipantDetail,
    ParticipantPage,
    PaymentPage,
    RunList,
    StepList,
    Summary,
    TrainRequested,
)
from server.deps import SettingsDep, StudyDep, reading, transaction
from server.engine import CONDITIONS
from server.study.models.payment import ENVIRONMENTS, PAY_PLATFORMS, PAYMENT_STATUSES
from server.study.models.study import EPISODE_OUTCOMES, PARTICIPANT_STATUSES, PLATFORMS
from server.study.models.training import TRAINER_RUN_STATUSES

__all__ = ["router"]

router = APIRouter(prefix="/admin/api", tags=["admin"], responses=ADMIN_ERRORS)

NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"description": "no such participant or episode in the served study"}
}
Limit = Annotated[int, Query(ge=1, le=MAX_LIMIT, description=f"page size, 1 to {MAX_LIMIT}")]
# bounded: a database integer is 64 bits (SQLite refused 2^70 with an OverflowError, a 500)
MAX_INT = 2**31 - 1
Offset = Annotated[int, Query(ge=0, le=MAX_INT, description=f"rows to skip, 0 to {MAX_INT}")]


@contextmanager
def _work(request: Request, *, write: bool = False) -> Iterator[Session]:
    """One transaction (a read-only one unless ``write``: on SQLite a reader never takes
    the write lock every keypress needs); an unknown id becomes a 404 with the service's
    message."""
    try:
        if write:
            with transaction(request) as session:
                yield session
        else:
            with reading(request) as session:
                yield session
    except service.NotFound as exc:
        raise HTTPException(404, str(exc)) from exc


def _choice(name: str, value: str | None, valid: Sequence[str]) -> str | None:
    """``value`` if it is one of ``valid``; None for absent or empty (an unset filter)."""
    if not value:
        return None
    if value not in valid:
        raise HTTPException(422, f"{name} must be one of {', '.join(valid)}; got {value!r}")
    return value


def _utc(value: datetime | None) -> datetime | None:
    """An aware datetime; one without an offset is read as UTC."""
    if value is None:
        return None
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def participant_filter(
    status: str | None = None,
    condition: Annotated[str | None, Query(description="exact stored condition")] = None,
    platform: str | None = None,
    created_since: Annotated[datetime | None, Query(description="ISO time, inclusive")] = None,
    created_until: Annotated[datetime | None, Query(description="ISO time, exclusive")] = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> ParticipantFilter:
    since, until = _utc(created_since), _utc(created_until)
    if since is not None and until is not None and since >= until:
        raise HTTPException(
            422,
            f"created_since ({since.isoformat()}) must be before created_until "
            f"({until.isoformat()})",
        )
    return ParticipantFilter(
        status=_choice("status", status, PARTICIPANT_STATUSES),
        condition=condition or None,
        platform=_choice("platform", platform, PLATFORMS),
        created_since=since,
        created_until=until,
        limit=limit,
        offset=offset,
    )


def episode_filter(
    participant: Annotated[str | None, Query(description="a participant id")] = None,
    condition: str | None = None,
    outcome: str | None = None,
    model_version: Annotated[int | None, Query(ge=0, le=MAX_INT)] = None,
    practice: bool | None = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> EpisodeFilter:
    return EpisodeFilter(
        participant=participant or None,
        condition=_choice("condition", condition, CONDITIONS),
        outcome=_choice("outcome", outcome, EPISODE_OUTCOMES),
        model_version=model_version,
        practice=practice,
        limit=limit,
        offset=offset,
    )


@router.get("/summary")
def get_summary(principal: ReadDep, request: Request, study: StudyDep) -> Summary:
    """Who is playing now, keys per second, counts, the active models, the last run."""
    with _work(request) as session:
        return service.summary(session, study)


@router.get("/participants")
def get_participants(
    principal: ReadDep,
    request: Request,
    study: StudyDep,
    settings: SettingsDep,
    f: Annotated[ParticipantFilter, Depends(participant_filter)],
) -> ParticipantPage:
    """The study's participants, newest first; raw worker ids for write scope only."""
    with _work(request) as session:
        return service.list_participants(
            session, study.id, f, secret_key=settings.secret_key, raw=principal.can_write
        )


@router.get("/participants/{participant_id}", responses=NOT_FOUND)
def get_participant(
    principal: ReadDep,
    participant_id: str,
    request: Request,
    study: StudyDep,
    settings: SettingsDep,
) -> ParticipantDetail:
    """One participant with its episodes, survey answers and events."""
    with _work(request) as session:
        return service.participant_detail(
            session,
            study.id,
            participant_id,
            secret_key=settings.secret_key,
            raw=principal.can_write,
        )


@router.get("/episodes")
def get_episodes(
    principal: ReadDep,
    request: Request,
    study: StudyDep,
    f: Annotated[EpisodeFilter, Depends(episode_filter)],
) -> EpisodePage:
    """The study's episodes, newest first."""
    with _work(request) as session:
        return service.list_episodes(session, study.id, f)


@router.get("/episodes/{episode_id}", responses=NOT_FOUND)
def get_episode(
    principal: ReadDep, episode_id: str, request: Request, study: StudyDep
) -> EpisodeDetail:
    """One episode with its map and decoded steps (what the console's replay plays)."""
    with _work(request) as session:
        return service.episode_detail(
            session, study.id, episode_id, request.app.state.runtime.engines
        )


@router.get("/episodes/{episode_id}/steps", responses=NOT_FOUND)
def get_episode_steps(
    principal: ReadDep, episode_id: str, request: Request, study: StudyDep
) -> StepList:
    """The episode's step rows as stored."""
    with _work(request) as session:
        return service.episode_steps(session, study.id, episode_id)


@router.get("/episodes/{episode_id}/keydowns", responses=NOT_FOUND)
def get_episode_keydowns(
    principal: ReadDep, episode_id: str, request: Request, study: StudyDep
) -> KeydownList:
    """The episode's input log as stored: every game key the page saw."""
    with _work(request) as session:
        return service.episode_keydowns(session, study.id, episode_id)


@router.get("/models")
def get_models(principal: ReadDep, request: Request, study: StudyDep) -> ModelList:
    """Every model version of the study and the active one of each kind."""
    with _work(request) as session:
        return service.list_models(session, study.id)


@router.get("/trainer/runs")
def get_trainer_runs(
    principal: ReadDep,
    request: Request,
    study: StudyDep,
    status: str | None = None,
    limit: Limit = 100,
) -> RunList:
    """The trainer's runs, newest first."""
    run_status = _choice("status", status, TRAINER_RUN_STATUSES)
    with _work(request) as session:
        return service.list_runs(session, study.id, status=run_status, limit=limit)


@router.get("/payments")
def get_payments(
    principal: ReadDep,
    request: Request,
    study: StudyDep,
    settings: SettingsDep,
    platform: Annotated[str | None, Query(description="mturk or prolific")] = None,
    environment: Annotated[str | None, Query(description="sandbox or live")] = None,
    status: Annotated[str | None, Query(description="pending, paid or cancelled")] = None,
) -> PaymentPage:
    """The payment ledger (bonuses), oldest first, with its totals; raw worker and
    assignment ids for write scope only."""
    f = {
        "platform": _choice("platform", platform, PAY_PLATFORMS),
        "environment": _choice("environment", environment, ENVIRONMENTS),
        "status": _choice("status", status, PAYMENT_STATUSES),
    }
    with _work(request) as session:
        return service.list_payments(
            session, study.id, **f, secret_key=settings.secret_key, raw=principal.can_write
        )


@router.post("/train", status_code=202)
def post_train(principal: WriteDep, request: Request, study: StudyDep) -> TrainRequested:
    """Ask the trainer for a fit now; a request already waiting is returned instead."""
    with _work(request, write=True) as session:
        return service.request_training(session, study.id, requested_by=principal.label)
