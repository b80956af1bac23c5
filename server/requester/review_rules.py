"""The review rules and status groups both platforms' commands use (``assistlab mturk``
and ``assistlab prolific``: reconcile, approve, reject, bonus; the rehearsal's cost).

What a participant's status *here* says (``server.study.service.ALLOWED``), which
submissions ``approve`` approves and which ``[review] reject`` rule marks one, which of
the platform's statuses mean "submitted", "awaiting our decision" and "decided", and how
a decision made on the platform is recorded here. The two platforms differ only where
one has a status the other lacks; each such place is spelled out in
:data:`MTURK` and :data:`PROLIFIC` with its reason. ``tests/requester/test_review_rules.py``
fails when the two drift apart.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy.orm import Session

from server.study import service
from server.study.models.study import Participant

__all__ = [
    "BONUS_STATUSES",
    "DECISIONS",
    "FINISHED_STATUSES",
    "LEFT_STATUSES",
    "MTURK",
    "PAID_STATUSES",
    "PROLIFIC",
    "PlatformStatuses",
    "approvable",
    "record_decision",
    "reject_marks",
    "reject_rule",
]

# --- statuses here ---------------------------------------------------------------------

# A participant who played the trials to the end (the survey may or may not be done).
FINISHED_STATUSES = ("completed", "submitted", "approved", "rejected", "bonused")
# Finished and not rejected here: the submissions ``approve`` approves (one approved or
# bonused here that the platform still holds for review is approved there too, so the
# platform pays what we decided) and the participants a real study pays (the
# rehearsal's cost counts them).
PAID_STATUSES = ("completed", "submitted", "approved", "bonused")
# Ended here without finishing: left early, or failed the controls check.
LEFT_STATUSES = ("returned", "abandoned", "screened_out")
# Who may be paid a bonus: an approved submission (MTurk pays bonuses on approved work;
# the commands approve first).
BONUS_STATUSES = ("approved",)
# The statuses here a platform's decision on a submission moves a participant to.
DECISIONS = ("approved", "rejected")


def approvable(status_here: str | None) -> bool:
    """Whether ``approve`` approves a submission awaiting review whose participant here
    has ``status_here`` (None: no participant here has it)."""
    return status_here in PAID_STATUSES


def reject_rule(status_here: str | None) -> str | None:
    """The ``[review] reject`` rule (``server.study.config.REJECT_RULES``) that marks a
    submission whose participant here has ``status_here``: ``unknown`` (None: nobody here
    has it), ``screened_out`` (failed the controls check), ``not_completed`` (never played
    the trials to the end); None for a participant who finished."""
    if status_here is None:
        return "unknown"
    if status_here == "screened_out":
        return "screened_out"
    if status_here not in FINISHED_STATUSES:
        return "not_completed"
    return None


def reject_marks(status_here: str | None, rules: Sequence[str]) -> list[str]:
    """The study's ``rules`` that mark a submission awaiting review whose participant
    here has ``status_here`` (at most one)."""
    rule = reject_rule(status_here)
    return [rule] if rule is not None and rule in rules else []


def record_decision(
    session: Session, participant: Participant, decision: str, *, now: datetime | None = None
) -> bool:
    """Record here the platform's ``decision`` (``approved`` or ``rejected``) on the
    participant's submission: through ``submitted`` if it only got to ``completed``;
    left as it is where its status does not allow it (already decided, bonused, never
    finished). Whether the status changed; flushed, not committed."""
    if decision not in DECISIONS:
        raise ValueError(f"a decision is one of {DECISIONS}, not {decision!r}")
    if participant.status == decision:
        return False
    if participant.status == "completed":
        service.advance(session, participant, "submitted", now=now)
    if decision in service.ALLOWED.get(participant.status, ()):
        service.advance(session, participant, decision, now=now)
        return True
    return False


# --- the platforms' statuses -------------------------------------------------------------


@dataclass(frozen=True)
class PlatformStatuses:
    """A platform's submission statuses, as the commands read them."""

    platform: str
    submitted: tuple[str, ...]  # the participant submitted (awaiting review or decided)
    awaiting: str  # submitted, and waiting for our decision: what approve and reject act on
    decisions: Mapping[str, str]  # decided there -> the status reconcile --apply records here
    left: Mapping[str, str]  # the platform says the attempt ended unsubmitted -> status here
    # What reconcile --apply records for an unfinished attempt the platform lists nowhere
    # once the assignment's deadline has passed (None: the platform says so itself).
    unlisted_past_deadline: str | None


# MTurk's assignment statuses (ListAssignmentsForHIT's AssignmentStatuses): Submitted,
# Approved, Rejected. MTurk keeps no record of an assignment a worker returned or let
# expire (it reopens it), so ``left`` is empty and reconcile infers ``returned`` from
# the deadline instead; it does so only for attempts that did not finish here, since a
# finished one missing on MTurk is more likely a form that has not reached MTurk yet.
MTURK = PlatformStatuses(
    platform="mturk",
    submitted=("Submitted", "Approved", "Rejected"),
    awaiting="Submitted",
    decisions={"Approved": "approved", "Rejected": "rejected"},
    left={},
    unlisted_past_deadline="returned",
)

# Prolific's submission statuses (https://docs.prolific.com/api-reference/submissions/
# submission-object), compared after normalising case, "_" and "-" to spaces
# ("TIMED-OUT" -> "TIMED OUT"). Prolific-only, on purpose:
# - RETURNED and TIMED OUT: Prolific says the attempt ended unsubmitted, and which way;
# - PARTIALLY APPROVED is submitted, but not a decision recorded here: the researcher
#   chose a part of the reward by hand on Prolific, and nothing here says whether the
#   participant is owed a bonus;
# - SCREENED OUT (Prolific's screen-out completion code) is neither: the study registers
#   no screen-out code, and our own controls check is the status ``screened_out`` here.
PROLIFIC = PlatformStatuses(
    platform="prolific",
    submitted=("AWAITING REVIEW", "APPROVED", "REJECTED", "PARTIALLY APPROVED"),
    awaiting="AWAITING REVIEW",
    decisions={"APPROVED": "approved", "REJECTED": "rejected"},
    left={"RETURNED": "returned", "TIMED OUT": "abandoned"},
    unlisted_past_deadline=None,
)
