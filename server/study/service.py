"""The participant lifecycle: allocation, status transitions, sessions, the trial plan.

Functions over a SQLAlchemy ``Session`` (through :class:`Repository`) and the
:class:`StudyConfig`; no web framework here. None of them commits: the caller's unit
of work does, once. The rules are in docs/participants.md.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.engine.maps import GridMap
from server.study import identity, tokens
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.study import Participant, Study
from server.study.repository import ENDED_EARLY, Repository

__all__ = [
    "ALLOWED",
    "PREVIEW_ASSIGNMENT",
    "Allocation",
    "AllocationError",
    "BadTransition",
    "NeedsProof",
    "PlatformRefused",
    "RepeatWorker",
    "TrialSpec",
    "advance",
    "allocate",
    "authenticate",
    "condition_orders",
    "ensure_study",
    "trial_plan",
]

# MTurk's assignmentId while a worker previews a HIT they have not accepted.
PREVIEW_ASSIGNMENT = "ASSIGNMENT_ID_NOT_AVAILABLE"
PRACTICE_CONDITION = "direct"

# Allowed moves: the happy path, leaving early from any live status, and the
# researcher's decision on a submission (a bonus usually follows an approval).
# a participant may leave (``returned``, ``abandoned``) at any step before submitting; only
# the controls check, between consent and the game, screens one out (``screened_out``)
_LEAVE = ("returned", "abandoned")
ALLOWED: Mapping[str, tuple[str, ...]] = {
    "allocated": ("consented", *_LEAVE),
    "consented": ("started", *_LEAVE, "screened_out"),
    "started": ("completed", *_LEAVE),
    "completed": ("submitted", *_LEAVE),
    "submitted": ("approved", "rejected", "bonused"),
    "approved": ("bonused",),
    "rejected": (),
    "bonused": (),
    "returned": (),
    "abandoned": (),
    "screened_out": (),
}
# The timestamp column each status sets when it is entered.
_TIMESTAMP = {
    "consented": "consented_at",
    "started": "started_at",
    "completed": "completed_at",
    "submitted": "submitted_at",
}


class AllocationError(ValueError):
    """A worker who cannot be given a place in the study."""


class RepeatWorker(AllocationError):
    """A worker who already took part in this study or in one it excludes."""

    def __init__(self, message: str, *, study_id: str) -> None:
        super().__init__(message)
        self.study_id = study_id


class BadTransition(ValueError):
    """A status change the lifecycle does not allow."""

    def __init__(self, from_status: str, to_status: str, allowed: Sequence[str]) -> None:
        nexts = ", ".join(allowed) if allowed else "none: the status is final"
        super().__init__(
            f"participant cannot move from {from_status!r} to {to_status!r} (allowed: {nexts})"
        )
        self.from_status, self.to_status, self.allowed = from_status, to_status, tuple(allowed)


@dataclass(frozen=True)
class Allocation:
    """A participant's place in the study and a fresh session token for it."""

    participant: Participant
    token: str
    resumed: bool
    resume_key: str | None = None
    """The attempt's new resume key (a first join, or a recovery); None on a resume."""


@dataclass(frozen=True)
class TrialSpec:
    """One trial of a participant's plan; ``index`` is the episode's ``trial_index``."""

    index: int
    practice: bool
    condition: str
    map_name: str
    goal: int


logger = logging.getLogger(__name__)


def ensure_study(session: Session, study: StudyConfig) -> Study:
    """The study's row, inserted with its prior model (version 0) on first use. Version
    0's features and memory stay what the study file said then: a changed ``features``
    or ``feature_memory`` is logged as a warning and changes no model."""
    repo = Repository(session)
    existing = repo.get_study(study.id)
    if existing is not None:
        _warn_if_features_changed(repo, study)
        return existing
    try:
        with session.begin_nested():  # several app processes start at once on a new database
            return repo.insert_study(study)
    except IntegrityError:  # another process inserted it first: use that row
        winner = repo.get_study(study.id)
        if winner is None:
            raise
        return winner


def _warn_if_features_changed(repo: Repository, study: StudyConfig) -> None:
    base = repo.get_model_version(study.id, 0)
    wanted = study.feature_set()
    if base is None or (tuple(base.features), base.memory) == (wanted.names, wanted.memory):
        return
    logger.warning(
        "study %s: the study file's features (%s) at feature_memory %d differ from model "
        "version 0's (%s) at %d; every fit keeps version 0's (docs/study-config.md)",
        study.id,
        ", ".join(wanted.names),
        wanted.memory,
        ", ".join(base.features),
        base.memory,
    )


# --- allocation ------------------------------------------------------------------------


def condition_orders(conditions: Sequence[str]) -> list[tuple[str, ...]]:
    """The rows of a Williams Latin square over ``conditions``: each condition appears
    once in every position and follows every other equally often (n rows for even n,
    2n for odd n)."""
    n = len(conditions)
    base = [0]
    for k in range(1, n):  # 0, 1, n-1, 2, n-2, ...
        base.append((k + 1) // 2 if k % 2 else n - k // 2)
    rows = [tuple(conditions[(b + r) % n] for b in base) for r in range(n)]
    if n % 2:
        rows += [row[::-1] for row in rows]
    return rows


def _choose_condition(repo: Repository, study: StudyConfig) -> str:
    """Least filled: the option with fewest participants who have not left early; ties go
    to the earliest option (the config's order, or the Latin square's row order)."""
    if study.design == "within":
        options = [",".join(row) for row in condition_orders(study.conditions)]
    else:
        options = list(study.conditions)
    counts = repo.count_by_condition(study.id)
    return min(options, key=lambda option: (counts.get(option, 0), options.index(option)))


class NeedsProof(AllocationError):
    """A join of an existing attempt that did not present its resume key."""


class PlatformRefused(AllocationError):
    """A platform this server does not take links from (``local``/``bot`` in production)."""


def _resume(repo: Repository, participant: Participant, secret: str) -> Allocation:
    if participant.status in ENDED_EARLY:
        raise RepeatWorker(
            f"your part in study {participant.study_id!r} has ended ({participant.status})",
            study_id=participant.study_id,
        )
    token = tokens.issue(participant.id, secret)
    repo.set_token_hash(participant, tokens.token_hash(token))  # retires older tokens
    return Allocation(participant=participant, token=token, resumed=True)


def _proven(participant: Participant, hashes: set[str]) -> bool:
    stored = participant.resume_hash
    return stored is not None and any(hmac.compare_digest(stored, h) for h in hashes)


def allocate(
    session: Session,
    study: StudyConfig,
    *,
    platform: str,
    worker_id: str,
    assignment_id: str,
    hit_id: str | None,
    external_session_id: str | None,
    secret: str,
    resume_keys: Sequence[str] = (),
    new_key: str | None = None,
    development: bool = True,
) -> Allocation:
    """Give ``worker_id`` a place in ``study``, or hand back the place they have
    (docs/participants.md, "Joining again").

    Ids are normalised per platform first (:func:`identity.normalise`). The same worker
    and assignment again resumes that attempt only with its resume key among
    ``resume_keys`` (:class:`NeedsProof` otherwise). A worker who took part before (in
    this study or one of ``study.excluded_studies``) under another assignment is refused
    (:class:`RepeatWorker`) when a key proves it; without one, ``study.repeat_workers``
    decides: ``admit`` gives a new place marked ``repeat_of``. :class:`PlatformRefused`
    for ``local``/``bot`` unless ``development``; :class:`AllocationError` for a preview
    or a bad id. A new place's :attr:`Allocation.resume_key` is set (once: only its hash
    is stored): ``new_key`` when the client proposed one (it keeps it before it joins,
    so that a join repeated after a lost answer proves itself), else a fresh one.
    """
    if not development and platform in identity.DEVELOPMENT_PLATFORMS:
        raise PlatformRefused(
            f"platform {platform!r} is for development and tests; this server takes "
            "mturk and prolific links"
        )
    try:
        worker = identity.normalise(platform, "worker id", worker_id)
        assignment = identity.normalise(platform, "assignment id", assignment_id)
        hit = identity.normalise(platform, "HIT id", hit_id)
        session_id = identity.normalise(platform, "session id", external_session_id)
    except identity.IdError as exc:
        raise AllocationError(str(exc)) from exc
    if worker is None or assignment is None:
        raise AllocationError("worker id and assignment id are required")
    if assignment.upper() == PREVIEW_ASSIGNMENT:
        raise AllocationError("a HIT preview cannot start the study: accept the HIT first")
    proposed = identity.key_hash(new_key) if new_key is not None else None
    if new_key is not None and proposed is None:
        raise AllocationError(
            "new_key must be 20 to 64 characters of URL-safe base64 (A-Z, a-z, 0-9, - and _)"
        )
    hashes = {h for h in map(identity.key_hash, resume_keys[: identity.MAX_KEYS]) if h}
    if proposed is not None:
        hashes.add(proposed)
    repo = Repository(session)
    # One allocation at a time per study: least-filled counts must see every earlier one.
    if repo.lock_study(study.id) is None:
        raise LookupError(f"study {study.id!r} is not in the database: call ensure_study first")

    existing = repo.find_attempt(study.id, worker, assignment)
    if existing is not None:
        if not _proven(existing, hashes):
            raise NeedsProof(
                "this assignment was started in another browser (or this browser's data "
                "was cleared): go on in that browser, or ask the researcher for a "
                "recovery code and enter it here"
            )
        return _resume(repo, existing, secret)
    earlier = [  # other attempts (this one's row, if a concurrent join made it, is not)
        p
        for p in repo.attempts_of(worker, [study.id, *study.excluded_studies])
        if (p.study_id, p.assignment_id) != (study.id, assignment)
    ]
    proven = [p for p in earlier if _proven(p, hashes)]
    if proven or (earlier and study.repeat_workers == "refuse"):
        seen = (proven or earlier)[0].study_id
        where = "this study" if seen == study.id else f"study {seen!r}, which it excludes"
        raise RepeatWorker(f"worker already took part in {where}", study_id=seen)

    key = new_key if new_key is not None else identity.new_resume_key()
    participant = Participant(
        study_id=study.id,
        platform=platform,
        worker_id=worker,
        assignment_id=assignment,
        hit_id=hit,
        external_session_id=session_id,
        condition=_choose_condition(repo, study),
        status="allocated",
        resume_hash=identity.key_hash(key),
        repeat_of=earlier[0].id if earlier else None,
    )
    if not repo.insert_participant(participant):
        # Another request for the same attempt committed first (a double click, two tabs):
        # it resumes if it proves the winner (the page proposes one key per attempt)
        winner = repo.find_attempt(study.id, worker, assignment)
        if winner is not None and _proven(winner, hashes):
            return _resume(repo, winner, secret)
        raise NeedsProof(
            "this assignment was just started by another request (a second tab or a double "
            "click): reload the page"
        )
    token = tokens.issue(participant.id, secret)
    repo.set_token_hash(participant, tokens.token_hash(token))
    return Allocation(participant=participant, token=token, resumed=False, resume_key=key)


def authenticate(
    session: Session,
    token: str,
    secret: str,
    *,
    max_age: float = tokens.DEFAULT_MAX_AGE_S,
) -> Participant:
    """The participant ``token`` belongs to; :class:`tokens.TokenError` if it is invalid,
    expired, or retired by a newer token (a resume elsewhere)."""
    participant_id = tokens.verify(token, secret, max_age=max_age)
    participant = Repository(session).get_participant(participant_id)
    if participant is None:
        raise tokens.TokenError("session token names no participant")
    stored = participant.token_hash or ""
    if not hmac.compare_digest(stored, tokens.token_hash(token)):
        raise tokens.TokenError("session token was replaced by a newer one (resumed elsewhere)")
    return participant


# --- status lifecycle ------------------------------------------------------------------


def advance(
    session: Session, participant: Participant, to_status: str, *, now: datetime | None = None
) -> Participant:
    """Move ``participant`` to ``to_status``, setting that status's ``*_at`` timestamp;
    :class:`BadTransition` if the move is not allowed (or another process moved it)."""
    from_status = participant.status
    allowed = ALLOWED.get(from_status, ())
    if to_status not in allowed:
        raise BadTransition(from_status, to_status, allowed)
    column = _TIMESTAMP.get(to_status)
    timestamps = {column: now or utcnow()} if column else {}
    repo = Repository(session)
    if not repo.update_status(
        participant, from_status=from_status, to_status=to_status, timestamps=timestamps
    ):
        # The row moved under us; report the transition from where it actually is.
        raise BadTransition(participant.status, to_status, ALLOWED.get(participant.status, ()))
    return participant


# --- the trial plan --------------------------------------------------------------------


def _plan_rng(study: StudyConfig, participant_id: str) -> np.random.Generator:
    # hashlib, not hash(): str hashes are salted per process, and every process (and a
    # replay next year) must rebuild the same plan.
    digest = hashlib.sha256(f"assistlab.plan\x00{study.id}\x00{participant_id}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "big"))


def _scored_conditions(study: StudyConfig, participant: Participant) -> list[str]:
    n = study.trials_per_participant
    if participant.condition is None:
        raise ValueError(f"participant {participant.id} has no condition yet")
    if study.design == "between":
        return [participant.condition] * n
    order = participant.condition.split(",")
    if sorted(order) != sorted(study.conditions):
        raise ValueError(f"condition order {participant.condition!r} does not fit the study")
    per_condition = n // len(order)  # the config guarantees an even split
    return [condition for condition in order for _ in range(per_condition)]


def trial_plan(
    study: StudyConfig,
    participant: Participant,
    *,
    maps: Mapping[str, GridMap] | None = None,
) -> list[TrialSpec]:
    """The participant's trials in order: ``practice_trials`` in ``direct``, then the
    scored ones (under ``within``, blocks in the participant's condition order).

    Practice and scored trials each cycle through ``study.maps`` from the first map; true
    goals are drawn from a generator seeded by the study and participant ids, so the plan
    is the same in every process. ``maps`` (``study.grid_maps()``) saves parsing them.
    """
    grids = maps if maps is not None else study.grid_maps()
    rng = _plan_rng(study, participant.id)
    kinds = [(True, PRACTICE_CONDITION, i) for i in range(study.practice_trials)]
    kinds += [(False, c, i) for i, c in enumerate(_scored_conditions(study, participant))]
    plan = []
    for index, (practice, condition, k) in enumerate(kinds):
        map_name = study.maps[k % len(study.maps)]
        goal = int(rng.integers(grids[map_name].n_goals))
        plan.append(TrialSpec(index, practice, condition, map_name, goal))
    return plan
