"""The requester's tables: the payment ledger and what a study posted on a platform
(docs/requester.md)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    CheckConstraint,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import Mapped, mapped_column

from .base import BIG_ID, EXTERNAL_ID, Base, UTCDateTime, in_values, utcnow

__all__ = [
    "ENVIRONMENTS",
    "PAYMENT_KINDS",
    "PAYMENT_STATUSES",
    "PAY_PLATFORMS",
    "POSTING_KINDS",
    "POSTING_STATUSES",
    "Payment",
    "Posting",
]

# The requester side (docs/requester.md): where money is spent, and in which
# environment of the platform (MTurk's sandbox spends nothing; Prolific has only ``live``).
PAY_PLATFORMS = ("mturk", "prolific")
ENVIRONMENTS = ("sandbox", "live")
# A ledger row is written ``pending`` before the platform is asked to pay, and becomes
# ``paid`` from its answer; ``cancelled`` only by a researcher, for a row that never paid.
PAYMENT_KINDS = ("bonus",)
PAYMENT_STATUSES = ("pending", "paid", "cancelled")
# What a study posted on a platform: an MTurk HIT, the MTurk qualification that marks the
# study's workers, or a Prolific study.
POSTING_KINDS = ("hit", "qualification", "study")
POSTING_STATUSES = ("pending", "created", "expired")


class Payment(Base):
    """The payment ledger: one row per bonus, written ``pending`` with its request token
    before the platform is asked to pay, and marked ``paid`` from the answer, so a crash
    at any point is retried with the same token and nothing is paid twice
    (docs/requester.md)."""

    __tablename__ = "payment"
    __table_args__ = (
        UniqueConstraint("participant_id", "kind", "environment"),
        CheckConstraint(in_values("platform", PAY_PLATFORMS), name="platform"),
        CheckConstraint(in_values("environment", ENVIRONMENTS), name="environment"),
        CheckConstraint(in_values("kind", PAYMENT_KINDS), name="kind"),
        CheckConstraint(in_values("status", PAYMENT_STATUSES), name="status"),
        CheckConstraint("amount_cents > 0 AND fee_cents >= 0", name="amount"),
        Index(None, "study_id", "status"),
    )

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True, doc="row id")
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), doc="the study")
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participant.id"), doc="the participant paid"
    )
    platform: Mapped[str] = mapped_column(String(16), doc="`mturk` or `prolific`")
    environment: Mapped[str] = mapped_column(
        String(8), doc="`sandbox` (MTurk's sandbox: no real money) or `live`"
    )
    kind: Mapped[str] = mapped_column(String(16), default="bonus", doc="`bonus`")
    worker_id: Mapped[str] = mapped_column(EXTERNAL_ID, doc="the platform's worker id paid")
    assignment_id: Mapped[str] = mapped_column(
        EXTERNAL_ID, doc="the assignment (MTurk) or submission (Prolific) paid for"
    )
    amount_cents: Mapped[int] = mapped_column(
        Integer, doc="what the worker gets", info={"unit": "US cents"}
    )
    fee_cents: Mapped[int] = mapped_column(
        Integer,
        doc="the platform's fee on it, as estimated when written",
        info={"unit": "US cents"},
    )
    token: Mapped[str] = mapped_column(
        String(64),
        unique=True,
        doc="the request token sent with every attempt (MTurk's UniqueRequestToken): the "
        "platform refuses a second payment under it",
    )
    status: Mapped[str] = mapped_column(
        String(16), default="pending", doc="`pending`, `paid` or `cancelled`"
    )
    attempts: Mapped[int] = mapped_column(
        Integer, default=0, doc="requests sent to the platform for it so far"
    )
    reason: Mapped[str] = mapped_column(Text, doc="the message the worker reads with it")
    rule: Mapped[dict[str, Any]] = mapped_column(
        JSON,
        doc="how the amount was computed: the `[payment]` rule's figures and the "
        "participant's scored cost",
    )
    external_id: Mapped[str | None] = mapped_column(
        EXTERNAL_ID, doc="the platform's id of the payment, where it gives one (Prolific)"
    )
    error: Mapped[str | None] = mapped_column(Text, doc="the last failed attempt's error")
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the row was written"
    )
    sent_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when the last request was about to be sent"
    )
    paid_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when the platform's answer confirmed it"
    )


class Posting(Base):
    """What a study posted on a platform: an MTurk HIT, the MTurk qualification that marks
    its workers, or a Prolific study. A HIT or Prolific study commits its rewards (and
    fees) against the spend cap; the row is written ``pending`` with its token first."""

    __tablename__ = "posting"
    __table_args__ = (
        UniqueConstraint("platform", "environment", "external_id"),
        CheckConstraint(in_values("platform", PAY_PLATFORMS), name="platform"),
        CheckConstraint(in_values("environment", ENVIRONMENTS), name="environment"),
        CheckConstraint(in_values("kind", POSTING_KINDS), name="kind"),
        CheckConstraint(in_values("status", POSTING_STATUSES), name="status"),
        Index(None, "study_id", "platform", "environment"),
    )

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True, doc="row id")
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), doc="the study")
    platform: Mapped[str] = mapped_column(String(16), doc="`mturk` or `prolific`")
    environment: Mapped[str] = mapped_column(String(8), doc="`sandbox` or `live`")
    kind: Mapped[str] = mapped_column(
        String(16), doc="`hit`, `qualification` (MTurk) or `study` (Prolific)"
    )
    external_id: Mapped[str | None] = mapped_column(
        EXTERNAL_ID, doc="the platform's id (HITId, QualificationTypeId, Prolific study id)"
    )
    token: Mapped[str | None] = mapped_column(
        String(64), unique=True, doc="the request token of its creation"
    )
    status: Mapped[str] = mapped_column(
        String(16), default="pending", doc="`pending` (asked for), `created` or `expired`"
    )
    committed_cents: Mapped[int] = mapped_column(
        Integer,
        default=0,
        doc="rewards and fees it can cost at most (0 for a qualification)",
        info={"unit": "US cents"},
    )
    details: Mapped[dict[str, Any]] = mapped_column(
        JSON, doc="what was asked for: reward, places, title, lifetime, URL"
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the row was written"
    )
    expires_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when the platform stops offering it"
    )
