"""What the admin API answers, built from the admin repository, the trainer's records
and the engine's names (no web code: routes parse, call one of these, serialise).

Each function takes the caller's ``Session`` and the id of the study the process
serves, and never commits. Unknown ids raise :class:`NotFound`.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any, cast

from sqlalchemy.orm import Session

from server.admin.pseudonym import pseudonymise
from server.admin.repository import AdminRepository, EpisodeFilter, ParticipantFilter
from server.admin.schemas import (
    ActiveVersions,
    EpisodeCounts,
    EpisodeDetail,
    EpisodeOut,
    EpisodePage,
    EventOut,
    KeydownList,
    KeydownOut,
    MapOut,
    ModeLetter,
    ModelList,
    ModelVersionOut,
    ParticipantDetail,
    ParticipantItem,
    ParticipantPage,
    PaymentOut,
    PaymentPage,
    PaymentTotals,
    PlayingOut,
    Position,
    ReplayStep,
    RunList,
    StepList,
    StepOut,
    Summary,
    TrainerRunOut,
    TrainRequested,
)
from server.admin.timing import Timing
from server.engine import ACTION_NAMES, EFFECT_NAMES, INPUT_NAMES, World
from server.engine.maps import MODE_NAMES
from server.requester import ledger
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.study import Participant
from server.study.play import EngineCache
from server.training import runs

__all__ = [
    "KEYS_WINDOW_S",
    "PLAYING_WINDOW_S",
    "NotFound",
    "episode_detail",
    "episode_steps",
    "list_episodes",
    "list_participants",
    "list_runs",
    "list_models",
    "list_payments",
    "participant_detail",
    "request_training",
    "summary",
]

PLAYING_WINDOW_S = 60  # "playing": a key (or the start) at most this long ago
KEYS_WINDOW_S = 10  # keys_per_s: steps stored in this window, per second
_MODE_LETTER = {mode: cast(ModeLetter, letter) for letter, mode in MODE_NAMES.items()}


class NotFound(LookupError):
    """No such participant or episode in the study (the message says which)."""


def summary(session: Session, study: StudyConfig, *, now: datetime | None = None) -> Summary:
    """The live view: who is playing, keys per second, counts, models, the last run."""
    now = now or utcnow()
    repo = AdminRepository(session, study.id)
    trials = study.practice_trials + study.trials_per_participant
    playing = [
        PlayingOut(
            participant=p.episode.participant_id,
            condition=p.episode.condition,
            episode=p.episode.id,
            trial=p.episode.trial_index,
            trials=trials,
            practice=p.episode.practice,
            map=p.episode.map_name,
            n_steps=p.n_steps,
            last_key_at=p.last_key_at,
        )
        for p in repo.playing(now - timedelta(seconds=PLAYING_WINDOW_S))
    ]
    keys = repo.steps_since(now - timedelta(seconds=KEYS_WINDOW_S))
    last = runs.list_runs(session, study.id, limit=1)
    return Summary(
        study=study.id,
        now=now,
        playing=playing,
        keys_per_s=keys / KEYS_WINDOW_S,
        participants_by_status=repo.participants_by_status(),
        episodes=EpisodeCounts(**repo.episodes_by_state()),
        active_versions=ActiveVersions(**runs.active_versions(session, study.id)),
        last_run=TrainerRunOut.model_validate(last[0]) if last else None,
    )


def _participant_fields(
    p: Participant, secret_key: str, *, raw: bool, user_cost: float, timing: Timing | None
) -> dict[str, Any]:
    fields: dict[str, Any] = {
        "id": p.id,
        "platform": p.platform,
        "worker_pseudonym": pseudonymise(secret_key, p.study_id, p.worker_id),
        "condition": p.condition,
        "status": p.status,
        "created_at": p.created_at,
        "consented_at": p.consented_at,
        "started_at": p.started_at,
        "completed_at": p.completed_at,
        "submitted_at": p.submitted_at,
        "user_cost": user_cost,
    }
    if timing is not None:
        fields["rtt_median_ms"] = timing.rtt_median_ms
        fields["rtt_p95_ms"] = timing.rtt_p95_ms
        fields["typed_ahead_share"] = timing.typed_ahead_share
    if raw:  # write scope only: the platform's own ids of the worker
        fields["worker_id"] = p.worker_id
    return fields


def list_participants(
    session: Session, study_id: str, f: ParticipantFilter, *, secret_key: str, raw: bool
) -> ParticipantPage:
    repo = AdminRepository(session, study_id)
    page = repo.participants(f)
    timings = repo.timing([r.participant.id for r in page.items])
    items = [
        ParticipantItem.model_validate(
            _participant_fields(
                r.participant,
                secret_key,
                raw=raw,
                user_cost=r.user_cost,
                timing=timings.get(r.participant.id),
            )
            | {"episodes": r.episodes}
        )
        for r in page.items
    ]
    return ParticipantPage(total=page.total, limit=f.limit, offset=f.offset, items=items)


def participant_detail(
    session: Session, study_id: str, participant_id: str, *, secret_key: str, raw: bool
) -> ParticipantDetail:
    repo = AdminRepository(session, study_id)
    p = repo.participant(participant_id)
    if p is None:
        raise NotFound(f"no participant {participant_id!r} in study {study_id!r}")
    _, cost = repo.episode_stats([p.id]).get(p.id, (0, 0.0))
    timing = repo.timing([p.id]).get(p.id)
    fields = _participant_fields(p, secret_key, raw=raw, user_cost=cost, timing=timing)
    if raw:
        fields["assignment_id"] = p.assignment_id
    return ParticipantDetail.model_validate(
        fields
        | {
            "hit_id": p.hit_id,
            "updated_at": p.updated_at,
            "episodes": [EpisodeOut.model_validate(e) for e in repo.participant_episodes(p.id)],
            "survey": repo.survey(p.id),
            "events": [EventOut.model_validate(e) for e in repo.events(p.id)],
        }
    )


def list_episodes(session: Session, study_id: str, f: EpisodeFilter) -> EpisodePage:
    page = AdminRepository(session, study_id).episodes(f)
    items = [EpisodeOut.model_validate(e) for e in page.items]
    return EpisodePage(total=page.total, limit=f.limit, offset=f.offset, items=items)


def _position(world: World | None, state: int) -> Position | None:
    if world is None:
        return None
    x, y, mode = world.coords(state)
    return (x, y, _MODE_LETTER[mode])


def episode_detail(
    session: Session, study_id: str, episode_id: str, cache: EngineCache
) -> EpisodeDetail:
    """The episode with its map and its steps decoded, for the replay. A map the study
    no longer has gives ``map`` None and positions None (names and numbers remain)."""
    repo = AdminRepository(session, study_id)
    episode = repo.episode(episode_id)
    if episode is None:
        raise NotFound(f"no episode {episode_id!r} in study {study_id!r}")
    grid = cache.grids.get(episode.map_name)
    world = cache.world(episode.map_name) if grid is not None else None
    map_out = None
    if grid is not None:
        map_out = MapOut(
            name=grid.name,
            rows=grid.to_text().splitlines(),
            width=grid.width,
            height=grid.height,
            goals=[(x, y) for x, y in grid.goals],
            start=(*grid.start, _MODE_LETTER[grid.start_mode]),
            changed=grid.digest() != episode.map_digest,
        )
    steps = [
        ReplayStep(
            seq=s.seq,
            t=s.t,
            key=INPUT_NAMES[s.key],
            effect=EFFECT_NAMES[s.effect],
            action=ACTION_NAMES[s.action],
            before=_position(world, s.state_before),
            after_input=_position(world, s.state_input),
            after=_position(world, s.state_after),
            belief=s.belief,
            q_keep=s.q_keep,
            q_switch=s.q_switch,
            cost=s.cost,
            time=s.time,
            decision_us=s.decision_us,
            client_time_ms=s.client_time_ms,
            received_at=s.received_at,
            seen=s.seen,
            queued=s.queued,
            prev_shown_ms=s.prev_shown_ms,
            prev_rtt_ms=s.prev_rtt_ms,
            prev_shown_late_ms=s.prev_shown_late_ms,
            prev_rtt_late_ms=s.prev_rtt_late_ms,
            **derived,
        )
        for s, derived in repo.steps_with_display(episode.id)
    ]
    return EpisodeDetail(
        **EpisodeOut.model_validate(episode).model_dump(), map=map_out, steps=steps
    )


def episode_steps(session: Session, study_id: str, episode_id: str) -> StepList:
    repo = AdminRepository(session, study_id)
    if repo.episode(episode_id) is None:
        raise NotFound(f"no episode {episode_id!r} in study {study_id!r}")
    return StepList(items=[StepOut.model_validate(s) for s in repo.steps(episode_id)])


def episode_keydowns(session: Session, study_id: str, episode_id: str) -> KeydownList:
    repo = AdminRepository(session, study_id)
    if repo.episode(episode_id) is None:
        raise NotFound(f"no episode {episode_id!r} in study {study_id!r}")
    return KeydownList(items=[KeydownOut.model_validate(k) for k in repo.keydowns(episode_id)])


def list_models(session: Session, study_id: str) -> ModelList:
    versions = AdminRepository(session, study_id).model_versions()
    return ModelList(
        active=ActiveVersions(**runs.active_versions(session, study_id)),
        items=[ModelVersionOut.model_validate(mv) for mv in versions],
    )


def list_runs(session: Session, study_id: str, *, status: str | None, limit: int) -> RunList:
    rows = runs.list_runs(session, study_id, status=status, limit=limit)
    return RunList(items=[TrainerRunOut.model_validate(r) for r in rows])


def request_training(session: Session, study_id: str, *, requested_by: str) -> TrainRequested:
    """A ``requested`` manual trainer run (the one already waiting, if there is one)."""
    run = runs.request_fit(session, study_id, requested_by=requested_by)
    return TrainRequested(
        run=run.id, status=run.status, requested_at=run.requested_at, requested_by=run.requested_by
    )


def list_payments(
    session: Session,
    study_id: str,
    *,
    platform: str | None,
    environment: str | None,
    status: str | None,
    secret_key: str,
    raw: bool,
) -> PaymentPage:
    """The study's payment ledger, oldest first, filtered, with its totals (read only:
    the requester commands write it, docs/prolific.md)."""
    rows = ledger.ledger_rows(session, study_id, platform=platform, environment=environment)
    if status is not None:
        rows = [r for r in rows if r.status == status]
    items = []
    for r in rows:
        fields: dict[str, Any] = {
            c: getattr(r, c)
            for c in (
                "id",
                "participant_id",
                "platform",
                "environment",
                "kind",
                "amount_cents",
                "fee_cents",
                "status",
                "attempts",
                "token",
                "reason",
                "external_id",
                "error",
                "created_at",
                "sent_at",
                "paid_at",
            )
        }
        fields["worker_pseudonym"] = pseudonymise(secret_key, r.study_id, r.worker_id)
        if raw:  # write scope only, as in the participant list
            fields.update(worker_id=r.worker_id, assignment_id=r.assignment_id)
        items.append(PaymentOut.model_validate(fields))
    summary = ledger.ledger_summary(rows)
    totals: dict[str, dict[str, int]] = {}
    for by_status in summary.values():
        for state, t in by_status.items():
            acc = totals.setdefault(state, {"rows": 0, "amount_cents": 0, "fee_cents": 0})
            for k in acc:
                acc[k] += t[k]
    return PaymentPage(
        items=items,
        summary={
            where: {state: PaymentTotals(**t) for state, t in by.items()}
            for where, by in summary.items()
        },
        totals={state: PaymentTotals(**t) for state, t in totals.items()},
    )
