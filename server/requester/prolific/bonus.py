"""Bonuses on Prolific (docs/prolific.md, "Bonuses"): who is owed one, and paying each
through the ledger (:mod:`server.requester.ledger`), one participant per bulk bonus.

Prolific's pay call is **not idempotent**: the same bulk bonus paid twice pays twice,
and nothing like MTurk's UniqueRequestToken protects it, so the ledger marks a row
``sent_at`` before the pay request and a rerun never pays a sent, unconfirmed row again
(it is "uncertain" until the researcher checks Prolific's dashboard: ``bonus
--confirm-paid`` or ``--resend``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime

from sqlalchemy.orm import Session

from server.requester import ledger
from server.requester.cost import dollars
from server.requester.ledger import Refused
from server.requester.prolific.client import ENVIRONMENT, PLATFORM, ProlificClient, ProlificError
from server.requester.prolific.records import study_participants
from server.requester.review_rules import BONUS_STATUSES
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.payment import Payment
from server.study.models.study import Participant

__all__ = [
    "BonusPlan",
    "BonusResult",
    "bonus",
    "confirm_paid",
    "plan_bonus",
    "plan_resend",
    "resend",
]


@dataclass(frozen=True)
class BonusPlan:
    """What ``bonus`` would do: new rows to write, rows to finish, rows left alone."""

    new: list[ledger.BonusDue]
    resume: list[Payment]  # pending rows to set up and/or pay (nothing was sent to pay)
    uncertain: list[Payment]  # pay was sent, no answer recorded: never paid again here
    no_bonus: list[Participant]  # approved, but the rule gives them nothing
    no_study: list[Participant]  # approved, but without a Prolific STUDY_ID to pay under
    new_cents: int  # amounts and fees of the new rows
    total_after_cents: int

    @property
    def total_cents(self) -> int:
        """What this run would pay, fees included: the new rows and the resumed ones."""
        return self.new_cents + sum(r.amount_cents + r.fee_cents for r in self.resume)


def _rows(session: Session, study_id: str) -> Sequence[Payment]:
    return ledger.ledger_rows(session, study_id, platform=PLATFORM, environment=ENVIRONMENT)


def plan_bonus(session: Session, study: StudyConfig) -> BonusPlan:
    """Approved participants' bonuses from the ``[payment]`` rule, checked against the
    spend cap (:class:`ledger.SpendCapExceeded`). Sends nothing, writes nothing."""
    rows = _rows(session, study.id)
    paid_for = {r.participant_id for r in rows}
    pending = [r for r in rows if r.status == "pending"]
    uncertain = [r for r in pending if r.sent_at is not None and r.paid_at is None]
    resume = [r for r in pending if r.sent_at is None]
    new, none, no_study = [], [], []
    for p in study_participants(session, study.id):
        if p.status not in BONUS_STATUSES or p.id in paid_for:
            continue
        if not p.hit_id:
            no_study.append(p)
            continue
        due = ledger.bonus_due(session, study, p, platform=PLATFORM)
        if due.amount_cents <= 0:
            none.append(p)
        else:
            new.append(due)
    new_cents = sum(d.amount_cents + d.fee_cents for d in new)
    total = ledger.check_spend(
        session,
        study,
        platform=PLATFORM,
        environment=ENVIRONMENT,
        new_cents=new_cents,
        what=f"bonuses for {len(new)} participant{'s' if len(new) != 1 else ''}",
    )
    return BonusPlan(new, resume, uncertain, none, no_study, new_cents, total)


@dataclass
class BonusResult:
    paid: list[Payment] = field(default_factory=list)
    uncertain: list[Payment] = field(default_factory=list)
    failed: list[tuple[Payment, str]] = field(default_factory=list)


def _bonus_csv(row: Payment) -> str:
    # "<submission_id>,<amount>\n", the amount in the study's currency as a decimal
    # (1.50 is 1.50, not 150 cents): https://docs.prolific.com/api-reference/bonuses/create-bonus-payments
    return f"{row.assignment_id},{dollars(row.amount_cents)}\n"


def _prolific_study_of(session: Session, row: Payment) -> str:
    p = session.get(Participant, row.participant_id)
    if p is None or not p.hit_id:
        raise Refused(
            f"payment {row.id}: participant {row.participant_id} has no Prolific STUDY_ID "
            "(hit_id): cannot set the bonus up"
        )
    return str(p.hit_id)


def _pay(
    session: Session,
    client: ProlificClient,
    row: Payment,
    *,
    now: Callable[[], datetime] = utcnow,
) -> None:
    """Set the bonus up (unless it was: ``external_id``) and pay it, with the ledger
    written and committed before each call: the set-up's id, then ``sent_at`` and
    ``attempts`` before the pay request (which is not idempotent), ``paid`` after."""
    if not row.external_id:
        prolific_study = _prolific_study_of(session, row)
        session.commit()
        # A set-up pays nothing: one whose answer was lost is never paid, so setting up
        # again after a crash here is safe.
        try:
            answer = client.create_bonus(prolific_study, _bonus_csv(row))
        except ProlificError as exc:
            row.error = str(exc)  # nothing was set up that could pay: a rerun tries again
            session.commit()
            raise
        if not answer.get("id"):
            raise ProlificError(f"Prolific set the bonus up but gave no id: {answer}")
        row.external_id = str(answer["id"])
        row.rule = {**row.rule, "prolific_total_amount": answer.get("total_amount")}
        session.commit()
    row.sent_at = now()
    row.attempts = (row.attempts or 0) + 1
    row.error = None
    session.commit()  # from here on, a crash leaves the row "uncertain", never re-paid
    try:
        client.pay_bonus(str(row.external_id))
    except ProlificError as exc:
        row.error = str(exc)
        # Prolific said no (4xx), or the request never left: certainly not paid, so a
        # rerun may pay it. A 5xx or a lost answer may have paid: it stays uncertain.
        if not exc.sent or (exc.status is not None and 400 <= exc.status < 500):
            row.sent_at = None
        session.commit()
        raise
    ledger.mark_paid(session, row, external_id=str(row.external_id))
    session.commit()


def bonus(
    session: Session,
    study: StudyConfig,
    client: ProlificClient,
    plan: BonusPlan,
    *,
    progress: Callable[[str], None] | None = None,
) -> BonusResult:
    """Write each new bonus ``pending`` and commit, then set up and pay each row, one
    participant per bulk bonus (each ledger row has its own Prolific id and its own
    crash state, so a lost answer makes one payment uncertain, not a batch). Stops at
    the first error (:class:`ProlificError`, after recording it on the row)."""
    result = BonusResult(uncertain=list(plan.uncertain))
    rows: list[Payment] = []
    for due in plan.new:
        rows.append(
            ledger.pending_payment(
                session,
                study,
                due,
                platform=PLATFORM,
                environment=ENVIRONMENT,
                reason=study.review.bonus_reason,
            )
        )
    session.commit()
    for row in [*plan.resume, *rows]:
        current = session.get(Payment, row.id)
        if current is None or current.status != "pending" or current.sent_at is not None:
            continue
        _pay(session, client, current)
        result.paid.append(current)
        if progress is not None:
            progress(
                f"paid ${dollars(current.amount_cents)} to {current.worker_id} "
                f"(payment {current.id}, Prolific {current.external_id})"
            )
    return result


def _uncertain_row(session: Session, study: StudyConfig, payment_id: int) -> Payment:
    row = session.get(Payment, payment_id)
    if row is None or row.study_id != study.id or row.platform != PLATFORM:
        raise Refused(f"no Prolific payment {payment_id} in study {study.id!r}")
    if row.status != "pending":
        raise Refused(f"payment {payment_id} is {row.status}, not pending: nothing to resolve")
    if row.sent_at is None:
        raise Refused(
            f"payment {payment_id} was never sent to be paid: `bonus` pays it (no "
            "--confirm-paid or --resend needed)"
        )
    return row


def confirm_paid(session: Session, study: StudyConfig, payment_id: int) -> Payment:
    """The researcher saw on Prolific that uncertain payment ``payment_id`` was paid:
    mark it paid (its participant ``bonused``) and commit. Sends nothing."""
    row = _uncertain_row(session, study, payment_id)
    ledger.mark_paid(session, row)
    session.commit()
    return row


def plan_resend(session: Session, study: StudyConfig, payment_id: int) -> Payment:
    """The uncertain row ``--resend`` would pay again (refuses any other)."""
    row = _uncertain_row(session, study, payment_id)
    session.commit()
    return row


def resend(session: Session, client: ProlificClient, row: Payment) -> Payment:
    """Pay uncertain ``row`` again, after the researcher checked on Prolific that the
    first request did not pay: its bulk bonus again (a new one if it had none)."""
    _pay(session, client, row)
    return row
