"""The admin API's response bodies (docs/api.md): pydantic models, built by
``server/admin/service.py`` and serialised by the routes in ``server/admin/api.py``.

Column-shaped models (episodes, steps, events, model versions, trainer runs) carry the
columns of docs/data.md under the same names. Raw worker identifiers are fields that
are left out of the JSON when ``None``: the service only fills them for a write-scope
principal, and the database never holds them as NULL, so absent means hidden.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, computed_field

__all__ = [
    "ActiveVersions",
    "EpisodeCounts",
    "EpisodeDetail",
    "EpisodeOut",
    "EpisodePage",
    "EventOut",
    "MapOut",
    "ModelList",
    "ModelVersionOut",
    "ParticipantDetail",
    "ParticipantItem",
    "ParticipantPage",
    "PaymentOut",
    "PaymentPage",
    "PaymentTotals",
    "PlayingOut",
    "ReplayStep",
    "RunList",
    "StepList",
    "StepOut",
    "Summary",
    "TrainRequested",
    "TrainerRunOut",
]

ModeLetter = Literal["H", "V"]
Position = tuple[int, int, ModeLetter]  # [x, y, mode]


def _hidden_when_none(value: object) -> bool:
    return value is None


class _Columns(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class TrainerRunOut(_Columns):
    """A ``trainer_run`` row."""

    id: int
    study_id: str
    trigger: str
    status: str
    requested_by: str | None
    holder: str | None
    requested_at: datetime
    started_at: datetime | None
    data_read_at: datetime | None
    ended_at: datetime | None
    model_version: int | None
    prior_version: int | None
    n_steps: int | None
    n_episodes: int | None
    fit_seconds: float | None
    reason: str | None
    log: str | None


class ModelVersionOut(_Columns):
    """A ``model_version`` row, plus ``theta_by_feature`` (``features[k]: theta[k]``)."""

    study_id: str
    version: int
    kind: str
    created_at: datetime
    features: list[str]
    memory: int
    theta: list[float]
    lambda_reg: float = Field(validation_alias="lambda_")
    prior: dict[str, float]
    n_steps: int
    heldout_nll: float | None
    note: str | None
    status: str
    reason: str | None
    parent_version: int | None
    dagger_round: int | None
    n_episodes: int
    train_nll: float | None
    heldout_nll_active: float | None
    heldout_steps: int | None
    fit_seconds: float | None
    code_version: str | None
    metrics: dict[str, Any] | None
    activated_at: datetime | None

    @computed_field  # type: ignore[prop-decorator]
    @property
    def theta_by_feature(self) -> dict[str, float]:
        return dict(zip(self.features, self.theta, strict=False))


class EpisodeOut(_Columns):
    """An ``episode`` row (its totals are 0 while it is running)."""

    id: str
    participant_id: str
    study_id: str
    trial_index: int
    attempt: int
    practice: bool
    condition: str
    map_name: str
    map_digest: str
    goal: int
    model_version: int | None
    started_at: datetime
    ended_at: datetime | None
    outcome: str
    n_steps: int
    user_cost: float
    total_time: float
    n_inputs: int
    n_switches: int
    n_fights: int
    final_shown_ms: float | None
    final_rtt_ms: float | None
    typed_ahead: str | None
    reaction_ms: float | None
    planned_steps: bool | None


class StepOut(_Columns):
    """A ``step`` row, states and codes as stored."""

    id: int
    episode_id: str
    seq: int
    t: int
    state_before: int
    key: int
    effect: int
    state_input: int
    action: int
    state_after: int
    belief: list[float]
    q_keep: float | None
    q_switch: float | None
    cost: float
    time: float
    decision_us: float
    client_time_ms: float | None
    press: int | None
    seen: int | None
    queued: int | None
    prev_shown_ms: float | None
    prev_rtt_ms: float | None
    prev_shown_late_ms: float | None
    prev_rtt_late_ms: float | None
    received_at: datetime


class EventOut(_Columns):
    """An ``event`` row, without its participant id (it is the one asked for)."""

    id: int
    episode_id: str | None
    kind: str
    payload: dict[str, Any]
    client_time_ms: float | None
    created_at: datetime


class _ParticipantBase(BaseModel):
    id: str
    platform: str
    worker_pseudonym: str
    worker_id: str | None = Field(default=None, exclude_if=_hidden_when_none)
    condition: str | None
    status: str
    created_at: datetime
    consented_at: datetime | None
    started_at: datetime | None
    completed_at: datetime | None
    submitted_at: datetime | None
    user_cost: float
    # what the participant's page measured (server/admin/timing.py): None when nothing
    rtt_median_ms: float | None = None
    rtt_p95_ms: float | None = None
    typed_ahead_share: float | None = None


class ParticipantItem(_ParticipantBase):
    """One participant of a list: ``episodes`` counts its episodes (every attempt)."""

    episodes: int


class ParticipantPage(BaseModel):
    total: int
    limit: int
    offset: int
    items: list[ParticipantItem]


class ParticipantDetail(_ParticipantBase):
    """One participant with everything stored about it."""

    assignment_id: str | None = Field(default=None, exclude_if=_hidden_when_none)
    hit_id: str | None
    updated_at: datetime
    episodes: list[EpisodeOut]
    survey: dict[str, str]
    events: list[EventOut]


class EpisodePage(BaseModel):
    total: int
    limit: int
    offset: int
    items: list[EpisodeOut]


class MapOut(BaseModel):
    """The map as the game's ``state`` frame sends it, plus the start and ``changed``:
    the map file's layout is no longer the one the episode was played on."""

    name: str
    rows: list[str]
    width: int
    height: int
    goals: list[tuple[int, int]]
    start: Position
    changed: bool


class ReplayStep(BaseModel):
    """A step decoded for the replay: names for codes, ``[x, y, mode]`` for states
    (``None`` when the episode's map is not in the study any more)."""

    seq: int
    t: int
    key: str
    effect: str
    action: str
    before: Position | None
    after_input: Position | None
    after: Position | None
    belief: list[float]
    q_keep: float | None
    q_switch: float | None
    cost: float
    time: float
    decision_us: float
    client_time_ms: float | None
    received_at: datetime
    # what was on the worker's screen (docs/data.md, "What the worker saw"): stored ...
    seen: int | None
    queued: int | None
    prev_shown_ms: float | None
    prev_rtt_ms: float | None
    prev_shown_late_ms: float | None
    prev_rtt_late_ms: float | None
    # ... and derived (server/admin/timing.py)
    typed_ahead: bool | None
    since_shown_ms: float | None
    shown_ms: float | None
    rtt_ms: float | None


class EpisodeDetail(EpisodeOut):
    map: MapOut | None
    steps: list[ReplayStep]


class StepList(BaseModel):
    items: list[StepOut]


class KeydownOut(_Columns):
    """A ``keydown`` row (the page's input log), as stored."""

    id: int
    episode_id: str
    n: int
    key: int
    repeat: bool
    outcome: str
    reason: str | None
    client_time_ms: float | None
    seen: int | None
    received_at: datetime


class KeydownList(BaseModel):
    items: list[KeydownOut]


class ActiveVersions(BaseModel):
    prior: int | None
    learned: int | None


class ModelList(BaseModel):
    active: ActiveVersions
    items: list[ModelVersionOut]


class RunList(BaseModel):
    items: list[TrainerRunOut]


class TrainRequested(BaseModel):
    run: int
    status: str
    requested_at: datetime
    requested_by: str | None


class PlayingOut(BaseModel):
    participant: str
    condition: str
    episode: str
    trial: int
    trials: int
    practice: bool
    map: str
    n_steps: int
    last_key_at: datetime | None


class EpisodeCounts(BaseModel):
    running: int
    ended: int


class Summary(BaseModel):
    study: str
    now: datetime
    playing: list[PlayingOut]
    keys_per_s: float
    participants_by_status: dict[str, int]
    episodes: EpisodeCounts
    active_versions: ActiveVersions
    last_run: TrainerRunOut | None


class PaymentOut(BaseModel):
    """A ``payment`` row of the ledger (docs/data.md): a worker by pseudonym, and the raw
    ``worker_id`` and ``assignment_id`` for a write-scope principal only."""

    id: int
    participant_id: str
    platform: str
    environment: str
    kind: str
    worker_pseudonym: str
    worker_id: str | None = Field(default=None, exclude_if=_hidden_when_none)
    assignment_id: str | None = Field(default=None, exclude_if=_hidden_when_none)
    amount_cents: int
    fee_cents: int
    status: str
    attempts: int
    token: str
    reason: str
    external_id: str | None
    error: str | None
    created_at: datetime
    sent_at: datetime | None
    paid_at: datetime | None

    @computed_field  # type: ignore[prop-decorator]
    @property
    def uncertain(self) -> bool:
        """A Prolific bonus sent to be paid and never confirmed: check the platform before
        paying again. (An MTurk row like it is not: the next ``assistlab mturk bonus``
        resends it under the same UniqueRequestToken, which MTurk pays only once.)"""
        return (
            self.platform == "prolific"
            and self.status == "pending"
            and self.sent_at is not None
            and self.paid_at is None
        )


class PaymentTotals(BaseModel):
    rows: int
    amount_cents: int
    fee_cents: int


class PaymentPage(BaseModel):
    """The ledger's rows (oldest first) and their totals: ``summary`` by
    ``"platform/environment"`` and status, ``totals`` by status over all of them."""

    items: list[PaymentOut]
    summary: dict[str, dict[str, PaymentTotals]]
    totals: dict[str, PaymentTotals]
