"""Approve and reject on Prolific (docs/prolific.md, "Approve", "Reject"): the plan from
Prolific's submissions (the snapshot for a dry run) and the study's ``[review]`` rules
(:mod:`server.requester.review_rules`), each submission transition sent and then
recorded here."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from sqlalchemy.orm import Session

from server.requester import review_rules
from server.requester.cost import cents
from server.requester.ledger import Refused
from server.requester.prolific.client import ProlificClient
from server.requester.prolific.reconcile import ReconcileRow, SnapshotClient, categorise
from server.requester.prolific.records import study_postings
from server.requester.review_rules import PROLIFIC
from server.study.config import StudyConfig
from server.study.models.study import Participant

__all__ = [
    "MIN_REJECT_MESSAGE",
    "REJECTION_CATEGORY",
    "ReviewItem",
    "ReviewPlan",
    "ReviewResult",
    "approve",
    "plan_approve",
    "plan_reject",
    "reject",
]

# "message ... Required if action is 'REJECT' ... It must be at least 100 chars long."
# https://docs.prolific.com/api-reference/submissions/transition-submission
MIN_REJECT_MESSAGE = 100
# Our [review] reject rules as Prolific's rejection categories (the enum of the page
# above: TOO_QUICKLY, TOO_SLOWLY, FAILED_INSTRUCTIONS, INCOMP_LONGITUDINAL, FAILED_CHECK,
# LOW_EFFORT, MALINGERING, NO_CODE, BAD_CODE, NO_DATA, UNSUPP_DEVICE, OTHER).
REJECTION_CATEGORY = {
    "unknown": "NO_DATA",  # no participant here has that submission: no data of it
    "not_completed": "FAILED_INSTRUCTIONS",  # the trials were not played to the end
    "screened_out": "FAILED_CHECK",  # failed the controls check
}


@dataclass(frozen=True)
class ReviewItem:
    submission: str
    prolific_study: str
    worker: str
    participant: Participant | None
    rule: str | None  # reject: the [review] rule that marks it


@dataclass(frozen=True)
class ReviewPlan:
    action: str  # APPROVE or REJECT
    items: list[ReviewItem]
    reward_cents: int  # per submission, as posted (approve pays it)
    message: str | None = None
    skipped: list[ReconcileRow] = field(default_factory=list)


def _reward(session: Session, study: StudyConfig) -> int:
    for p in reversed(study_postings(session, study.id)):
        reward = p.details.get("body", {}).get("reward")
        if isinstance(reward, int):
            return reward
    return cents(study.payment.base_usd)


def plan_approve(
    session: Session, study: StudyConfig, client: ProlificClient | SnapshotClient
) -> ReviewPlan:
    """The submissions awaiting review on Prolific whose participant here played the
    trials to the end. Reads Prolific's submissions; changes nothing."""
    reward = _reward(session, study)
    items, skipped = [], []
    for row, sub, p in categorise(session, study, client):
        if sub is None or sub.status != PROLIFIC.awaiting:
            continue
        if p is not None and review_rules.approvable(p.status):
            items.append(ReviewItem(sub.id, sub.prolific_study, sub.worker, p, None))
        else:
            skipped.append(row)
    return ReviewPlan("APPROVE", items, reward, skipped=skipped)


def plan_reject(
    session: Session,
    study: StudyConfig,
    client: ProlificClient | SnapshotClient,
    *,
    reason: str | None = None,
) -> ReviewPlan:
    """The submissions awaiting review that a ``[review] reject`` rule marks, with the
    message Prolific sends the participant. Refuses without a rule (none is applied by
    default) or with a message shorter than Prolific takes. Reads; changes nothing."""
    rules = list(study.review.reject)
    if not rules:
        raise Refused(
            "the study file's [review] reject names no rule, so nothing may be rejected "
            "(rejecting harms a participant's record): list the rules that apply, e.g. "
            'reject = ["unknown", "not_completed", "screened_out"]'
        )
    message = (reason if reason is not None else study.review.reason).strip()
    if len(message) < MIN_REJECT_MESSAGE:
        raise Refused(
            f"Prolific needs a rejection message of at least {MIN_REJECT_MESSAGE} characters "
            f"and this one has {len(message)}: write a longer [review] reason or --reason "
            "(say what was wrong and what the records show)"
        )
    items = []
    for _row, sub, p in categorise(session, study, client):
        if sub is None or sub.status != PROLIFIC.awaiting:
            continue
        marks = review_rules.reject_marks(p.status if p is not None else None, rules)
        if marks:
            items.append(ReviewItem(sub.id, sub.prolific_study, sub.worker, p, marks[0]))
    return ReviewPlan("REJECT", items, 0, message=message)


@dataclass
class ReviewResult:
    done: list[ReviewItem] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _move(session: Session, participant: Participant, to_status: str) -> str | None:
    """Advance ``participant`` to ``to_status`` (through ``submitted`` if it is only
    ``completed``); a note when its status does not allow it."""
    if participant.status == to_status or review_rules.record_decision(
        session, participant, to_status
    ):
        return None
    return f"participant {participant.id} stays {participant.status} here"


def _review(
    session: Session,
    client: ProlificClient,
    plan: ReviewPlan,
    *,
    progress: Callable[[str], None] | None = None,
) -> ReviewResult:
    result = ReviewResult()
    to_status = "approved" if plan.action == "APPROVE" else "rejected"
    for item in plan.items:
        category = REJECTION_CATEGORY.get(item.rule or "") if plan.action == "REJECT" else None
        client.transition_submission(
            item.submission, plan.action, message=plan.message, rejection_category=category
        )
        if item.participant is not None:
            p = session.get(Participant, item.participant.id)
            note = _move(session, p, to_status) if p is not None else None
            if note:
                result.notes.append(note)
        session.commit()
        result.done.append(item)
        if progress is not None:
            done = "approved" if plan.action == "APPROVE" else "rejected"
            progress(f"{done} {item.submission} ({item.worker})")
    return result


def approve(
    session: Session,
    client: ProlificClient,
    plan: ReviewPlan,
    *,
    progress: Callable[[str], None] | None = None,
) -> ReviewResult:
    """Approve each planned submission on Prolific, then its participant here
    (``completed`` -> ``submitted`` -> ``approved``), committing after each."""
    return _review(session, client, plan, progress=progress)


def reject(
    session: Session,
    client: ProlificClient,
    plan: ReviewPlan,
    *,
    progress: Callable[[str], None] | None = None,
) -> ReviewResult:
    """Reject each planned submission with the plan's message and the rule's
    category, then its participant here where the status allows it."""
    return _review(session, client, plan, progress=progress)
