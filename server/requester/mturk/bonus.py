"""Bonuses on MTurk (docs/requester.md, "Bonuses and the ledger"): who is owed one, and
paying each through the ledger (:mod:`server.requester.ledger`) with its request token,
looked up with ListBonusPayments where a resend could otherwise pay twice."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from server.requester import ledger
from server.requester.cost import cents, dollars
from server.requester.mturk.client import client_errors, error_code
from server.requester.mturk.records import MturkRecords, Plan
from server.requester.review_rules import BONUS_STATUSES
from server.study.models.payment import Payment
from server.study.models.study import Participant

__all__ = ["MturkBonus"]


class MturkBonus(MturkRecords):
    """The study's MTurk bonuses."""

    def bonus_plan(self) -> tuple[Plan, list[ledger.BonusDue], list[Payment]]:
        """Who is owed a bonus: approved participants with a bonus above 0 and no row in
        the ledger yet (new), and the ledger's pending rows (retried)."""
        plan = Plan("bonus", self.environment)
        with self.sessions() as session:
            new: list[ledger.BonusDue] = []
            for p in self._participants(session):
                if p.status not in BONUS_STATUSES:
                    continue
                if ledger.payment_for(session, p.id, self.environment) is not None:
                    continue
                due = ledger.bonus_due(session, self.study, p, platform="mturk")
                if due.amount_cents > 0:
                    new.append(due)
            pending = [
                r
                for r in ledger.ledger_rows(
                    session, self.study.id, platform="mturk", environment=self.environment
                )
                if r.status == "pending"
            ]
            for r in pending:
                session.expunge(r)
        for r in pending:
            plan.actions.append(
                {
                    "action": "SendBonus (retry)",
                    "payment_id": r.id,
                    "worker_id": r.worker_id,
                    "assignment_id": r.assignment_id,
                    "bonus_usd": dollars(r.amount_cents),
                    "fee_usd": dollars(r.fee_cents),
                    "token": r.token,
                }
            )
            plan.moves_cents += r.amount_cents + r.fee_cents
        for due in new:
            plan.actions.append(
                {
                    "action": "SendBonus",
                    "participant_id": due.participant.id,
                    "worker_id": due.participant.worker_id,
                    "assignment_id": due.participant.assignment_id,
                    "bonus_usd": dollars(due.amount_cents),
                    "fee_usd": dollars(due.fee_cents),
                }
            )
            plan.spend_cents += due.amount_cents + due.fee_cents
            plan.moves_cents += due.amount_cents + due.fee_cents
        return plan, new, pending

    def bonus(self, *, dry_run: bool, stale_after: timedelta = timedelta(hours=12)) -> Plan:
        """Pay every bonus owed (:meth:`bonus_plan`) through the ledger.

        New bonuses are written ``pending`` (all of them, in one transaction, after the
        spend cap check) before any is sent. Each request carries the row's token and is
        counted (``attempts``, ``sent_at``) before it goes out; the answer marks the row
        ``paid``. A pending row is sent again with the same token, which MTurk refuses to
        pay twice: that refusal, confirmed by ListBonusPayments, marks it paid. MTurk
        keeps a token 24 hours, so a row never sent from this ledger, or last sent more
        than ``stale_after`` ago, is first looked up with ListBonusPayments and only sent
        if MTurk has no such bonus for the assignment."""
        plan, new, _ = self.bonus_plan()
        with self.sessions() as session:
            self._check(session, plan, f"{len(new)} new bonus(es)")
        if dry_run:
            return plan
        self._check_balance(plan.moves_cents)
        reason = self.study.review.bonus_reason
        with self.sessions() as session, session.begin():
            self._check(session, plan, f"{len(new)} new bonus(es)")
            for due in new:
                p = session.get_one(Participant, due.participant.id)
                fresh = ledger.bonus_due(session, self.study, p, platform="mturk")
                ledger.pending_payment(
                    session,
                    self.study,
                    fresh,
                    platform="mturk",
                    environment=self.environment,
                    reason=reason,
                )
        with self.sessions() as session:
            ids = [
                r.id
                for r in ledger.ledger_rows(
                    session, self.study.id, platform="mturk", environment=self.environment
                )
                if r.status == "pending"
            ]
        for payment_id in ids:
            plan.done.append(self._pay(payment_id, stale_after))
        return plan

    def _pay(self, payment_id: int, stale_after: timedelta) -> dict[str, Any]:
        with self.sessions() as session:
            row = session.get_one(Payment, payment_id)
            session.expunge(row)
        result = {
            "payment_id": row.id,
            "worker_id": row.worker_id,
            "assignment_id": row.assignment_id,
            "bonus_usd": dollars(row.amount_cents),
            "token": row.token,
        }
        # The token protects a resend for 24 hours. A row never sent from this ledger may
        # still have been paid (a database restored from an older backup, a bonus paid by
        # hand), and one sent long ago is past its token's life: for both, MTurk's own
        # list of the assignment's bonuses is asked first.
        if row.sent_at is None or self.now() - row.sent_at > stale_after:
            if self._bonus_on_mturk(row):
                self._mark(payment_id, paid=True, note=None)
                return {**result, "outcome": "paid already (found by ListBonusPayments)"}
        with self.sessions() as session, session.begin():
            live = session.get_one(Payment, payment_id)
            live.attempts += 1
            live.sent_at = self.now()
        try:
            self.client.send_bonus(
                WorkerId=row.worker_id,
                BonusAmount=dollars(row.amount_cents),
                AssignmentId=row.assignment_id,
                Reason=row.reason,
                UniqueRequestToken=row.token,
            )
        except client_errors() as exc:
            code, message = error_code(exc)
            if row.sent_at is not None:
                # a resend: MTurk refuses a token it has paid under; make sure it is that
                if self._bonus_on_mturk(row):
                    self._mark(payment_id, paid=True, note=None)
                    return {**result, "outcome": "paid already (MTurk knew the token)"}
            self._mark(payment_id, paid=False, note=f"{code}: {message}")
            return {**result, "outcome": f"not paid: {code}: {message}"}
        self._mark(payment_id, paid=True, note=None)
        return {**result, "outcome": "paid"}

    def _bonus_on_mturk(self, row: Payment) -> bool:
        for b in self._pages(
            "list_bonus_payments", "BonusPayments", AssignmentId=row.assignment_id, MaxResults=100
        ):
            if b.get("WorkerId") == row.worker_id and cents(b.get("BonusAmount", "0")) == (
                row.amount_cents
            ):
                return True
        return False

    def _mark(self, payment_id: int, *, paid: bool, note: str | None) -> None:
        with self.sessions() as session, session.begin():
            row = session.get_one(Payment, payment_id)
            if paid:
                ledger.mark_paid(session, row, now=self.now())
            else:
                row.error = note
