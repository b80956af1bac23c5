"""The payment ledger and the spend cap, shared by the MTurk and Prolific commands.

Every bonus is computed here from the study's ``[payment]`` rule and the participant's
stored trials, and written as a ``pending`` row of table ``payment`` with a request
token *before* the platform is asked to pay. The caller commits that row, sends the
request with the token, and marks the row ``paid`` from the answer (:func:`mark_paid`),
committing again. A crash between the two commits leaves a pending row whose retry
sends the same token, which the platform refuses to pay twice (docs/requester.md, "The
ledger").

What a study may spend is counted per (platform, environment): the rewards and fees
every posting (HIT, Prolific study) commits plus every bonus not cancelled, fees
included. :func:`check_spend` refuses what would pass ``[payment] spend_cap_usd``.

Functions over a SQLAlchemy ``Session``; none of them commits.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.requester.cost import cents, dollars, fee_cents
from server.study import service
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.payment import Payment, Posting
from server.study.models.study import Participant
from server.study.repository import Repository

__all__ = [
    "BonusDue",
    "Refused",
    "SpendCapExceeded",
    "bonus_due",
    "cancel",
    "check_spend",
    "environment_spend_cents",
    "ledger_rows",
    "ledger_summary",
    "mark_paid",
    "payment_for",
    "pending_payment",
    "request_token",
]


class Refused(RuntimeError):
    """A requester command that must not go on; the message says why and what to do."""


class SpendCapExceeded(Refused):
    """What was asked would take the study past ``[payment] spend_cap_usd``."""


def request_token(*parts: str) -> str:
    """A request token for a platform (MTurk's UniqueRequestToken: at most 64
    characters): the same for the same ``parts`` on every run and machine, so a retry
    after a crash that lost even the ledger row's id still sends the same token."""
    digest = hashlib.sha256("\x1f".join(parts).encode()).hexdigest()[:48]
    return f"assistlab-{digest}"


def environment_spend_cents(
    session: Session, study_id: str, platform: str, environment: str
) -> int:
    """What the study has committed on ``platform`` in ``environment``: every posting's
    rewards and fees, and every bonus not cancelled, with its fee."""
    posted = sa.select(sa.func.coalesce(sa.func.sum(Posting.committed_cents), 0)).where(
        Posting.study_id == study_id,
        Posting.platform == platform,
        Posting.environment == environment,
    )
    bonuses = sa.select(
        sa.func.coalesce(sa.func.sum(Payment.amount_cents + Payment.fee_cents), 0)
    ).where(
        Payment.study_id == study_id,
        Payment.platform == platform,
        Payment.environment == environment,
        Payment.status != "cancelled",
    )
    return int(session.scalar(posted) or 0) + int(session.scalar(bonuses) or 0)


def check_spend(
    session: Session,
    study: StudyConfig,
    *,
    platform: str,
    environment: str,
    new_cents: int,
    what: str,
) -> int:
    """Refuse (:class:`SpendCapExceeded`) ``what``, which commits ``new_cents`` more on
    ``platform`` in ``environment``, if the total would pass the study's spend cap; live
    spending without a cap is refused too. The total committed after it."""
    spent = environment_spend_cents(session, study.id, platform, environment)
    cap = study.payment.spend_cap_usd
    if cap is None:
        if environment == "live" and new_cents > 0:
            raise SpendCapExceeded(
                f"{what} would spend real money, and the study file sets no spend cap: set "
                f"[payment] spend_cap_usd (the most the study may spend on {platform}, fees "
                "included) and run it again"
            )
        return spent + new_cents
    cap_cents = cents(cap)
    if spent + new_cents > cap_cents:
        raise SpendCapExceeded(
            f"{what} would commit ${dollars(new_cents)}; the study has committed "
            f"${dollars(spent)} on {platform} ({environment}) and its spend cap is "
            f"${dollars(cap_cents)} ([payment] spend_cap_usd): "
            f"${dollars(max(0, cap_cents - spent))} is left. Nothing was sent."
        )
    return spent + new_cents


@dataclass(frozen=True)
class BonusDue:
    """A participant's bonus as the study's rule gives it."""

    participant: Participant
    amount_cents: int
    fee_cents: int
    rule: dict[str, Any]


def bonus_due(
    session: Session, study: StudyConfig, participant: Participant, *, platform: str
) -> BonusDue:
    """The bonus ``participant`` earned: ``[payment]``'s rule over the user cost of their
    stored, ended, scored trials (``Repository.scored_cost``), in cents, with the
    platform's fee on it."""
    cost = Repository(session).scored_cost(participant.id)
    pay = study.payment
    amount = cents(pay.bonus_usd(cost))
    fee = fee_cents(
        "prolific" if platform == "prolific" else "mturk",
        amount,
        kind="bonus",
        prolific_fee_rate=study.prolific.fee_rate,
    )
    rule = {
        "scored_cost": cost,
        "reference_cost": pay.reference_cost,
        "bonus_per_point_usd": pay.bonus_per_point_usd,
        "bonus_cap_usd": pay.bonus_cap_usd,
        "bonus_usd": amount / 100,
    }
    return BonusDue(participant, amount, fee, rule)


def payment_for(
    session: Session, participant_id: str, environment: str, kind: str = "bonus"
) -> Payment | None:
    """The participant's ledger row of ``kind`` in ``environment``, if any."""
    return session.scalar(
        sa.select(Payment).where(
            Payment.participant_id == participant_id,
            Payment.kind == kind,
            Payment.environment == environment,
        )
    )


def pending_payment(
    session: Session,
    study: StudyConfig,
    due: BonusDue,
    *,
    platform: str,
    environment: str,
    reason: str,
) -> Payment:
    """The participant's bonus row in the ledger: the one there is (whatever its status),
    or a new ``pending`` one with its token, flushed. Call :func:`check_spend` first."""
    existing = payment_for(session, due.participant.id, environment)
    if existing is not None:
        return existing
    p = due.participant
    row = Payment(
        study_id=study.id,
        participant_id=p.id,
        platform=platform,
        environment=environment,
        kind="bonus",
        worker_id=p.worker_id,
        assignment_id=p.assignment_id,
        amount_cents=due.amount_cents,
        fee_cents=due.fee_cents,
        token=request_token(study.id, p.id, "bonus", environment),
        status="pending",
        attempts=0,
        reason=reason,
        rule=due.rule,
    )
    session.add(row)
    session.flush()
    return row


def mark_paid(
    session: Session,
    row: Payment,
    *,
    external_id: str | None = None,
    now: datetime | None = None,
) -> None:
    """Record the platform's confirmation of ``row`` and move its participant from
    ``approved`` to ``bonused`` (left as it is from any other status)."""
    row.status = "paid"
    row.paid_at = now or utcnow()
    row.error = None
    if external_id is not None:
        row.external_id = external_id
    participant = session.get(Participant, row.participant_id)
    if participant is not None and "bonused" in service.ALLOWED.get(participant.status, ()):
        service.advance(session, participant, "bonused", now=row.paid_at)


def ledger_rows(
    session: Session,
    study_id: str,
    *,
    platform: str | None = None,
    environment: str | None = None,
) -> Sequence[Payment]:
    """The study's ledger, oldest first."""
    query = sa.select(Payment).where(Payment.study_id == study_id).order_by(Payment.id)
    if platform is not None:
        query = query.where(Payment.platform == platform)
    if environment is not None:
        query = query.where(Payment.environment == environment)
    return session.scalars(query).all()


def ledger_summary(rows: Sequence[Payment]) -> dict[str, Any]:
    """Counts and sums of ledger rows by (platform, environment, status), in cents."""
    out: dict[str, Any] = {}
    for r in rows:
        key = f"{r.platform}/{r.environment}"
        by = out.setdefault(key, {})
        s = by.setdefault(r.status, {"rows": 0, "amount_cents": 0, "fee_cents": 0})
        s["rows"] += 1
        s["amount_cents"] += r.amount_cents
        s["fee_cents"] += r.fee_cents
    return out


def cancel(session: Session, study_id: str, platform: str, payment_id: int) -> Payment:
    """Mark ledger row ``payment_id`` ``cancelled`` (flushed, not committed): a bonus the
    researcher decided not to pay. Only a ``pending`` row that was never sent to be paid
    (``sent_at`` unset) may be: one that was sent may have been paid, and the platform's
    own records must settle that first. A cancelled row stays (its participant's one bonus
    row), so no later run writes or sends that bonus again."""
    row = session.get(Payment, payment_id)
    if row is None or row.study_id != study_id or row.platform != platform:
        raise Refused(f"no {platform} payment {payment_id} in study {study_id!r}")
    if row.status != "pending":
        raise Refused(f"payment {payment_id} is {row.status}: only a pending one can be cancelled")
    if row.sent_at is not None:
        raise Refused(
            f"payment {payment_id} was sent to be paid ({row.attempts} attempt(s)) and may have "
            "been paid: it cannot be cancelled. Run the bonus command again to settle it"
        )
    row.status = "cancelled"
    session.flush()
    return row
