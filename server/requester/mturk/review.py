"""Approve and reject on MTurk (docs/requester.md, "Approve and reject"): the plan from
MTurk's assignments (the snapshot for a dry run, a fresh read otherwise) and the study's
``[review]`` rules (:mod:`server.requester.review_rules`), each decision sent and then
recorded here."""

from __future__ import annotations

from typing import Any

from server.requester import ledger, review_rules
from server.requester.cost import mturk_reward_fee_cents
from server.requester.mturk.client import MturkError
from server.requester.mturk.reconcile import MturkReconcile
from server.requester.mturk.records import Plan
from server.requester.review_rules import MTURK
from server.study.models.study import Participant

__all__ = ["MturkReview"]


class MturkReview(MturkReconcile):
    """Approve what finished here, reject only what the study's rules mark."""

    def _review_plan(self, verb: str, there: dict[str, dict[str, Any]]) -> Plan:
        plan = Plan(verb, self.environment)
        with self.sessions() as session:
            participants = {p.assignment_id: p for p in self._participants(session)}
            hits = {p.external_id: p.details for p in self._postings(session, "hit")}
        for aid, a in sorted(there.items()):
            if a["status"] != MTURK.awaiting:
                continue
            p = participants.get(aid)
            marks = self._reject_marks(p, a)
            reward = int(hits.get(a["hit_id"], {}).get("reward_cents", 0))
            n = int(hits.get(a["hit_id"], {}).get("assignments", 1))
            base = {
                "assignment_id": aid,
                "worker_id": a["worker_id"],
                "participant_id": p.id if p else None,
                "status_here": p.status if p else None,
            }
            if verb == "approve" and p is not None and review_rules.approvable(p.status):
                plan.actions.append({"action": "ApproveAssignment", **base})
                plan.moves_cents += reward + mturk_reward_fee_cents(reward, n)
            elif verb == "reject" and marks:
                plan.actions.append({"action": "RejectAssignment", **base, "rules": marks})
        return plan

    def approve(self, *, dry_run: bool, feedback: str | None = None) -> Plan:
        """Approve every submission MTurk awaits a decision on whose participant finished
        the trials here and that no ``[review]`` rule marks. Approving pays the reward the
        HIT committed (no new spending against the cap)."""
        there = self._snapshot_or_fetch(dry_run)
        plan = self._review_plan("approve", there)
        if dry_run:
            plan.notes.append(self._snapshot_note())
            return plan
        for action in plan.actions:
            params: dict[str, Any] = {"AssignmentId": action["assignment_id"]}
            if feedback:
                params["RequesterFeedback"] = feedback
            outcome = self._decide("approve_assignment", params, "Approved")
            self._record_decision(action["participant_id"], "approved")
            plan.done.append({**action, "outcome": outcome})
        return plan

    def reject(self, *, dry_run: bool, reason: str | None = None) -> Plan:
        """Reject the submissions the study's ``[review] reject`` rules mark (none when
        the study names no rule), with ``reason`` or ``[review] reason``."""
        if not self.study.review.reject:
            raise ledger.Refused(
                "the study file's [review] reject names no rule, so nothing may be "
                "rejected: rejecting harms a worker's record. Add the rules that apply "
                "(unknown, not_completed, screened_out) to [review] reject first"
            )
        there = self._snapshot_or_fetch(dry_run)
        plan = self._review_plan("reject", there)
        text = reason or self.study.review.reason
        if dry_run:
            plan.notes += [self._snapshot_note(), f"workers would read: {text!r}"]
            return plan
        for action in plan.actions:
            params = {"AssignmentId": action["assignment_id"], "RequesterFeedback": text}
            outcome = self._decide("reject_assignment", params, "Rejected")
            if action["participant_id"] is not None:
                self._record_decision(action["participant_id"], "rejected")
            plan.done.append({**action, "outcome": outcome})
        return plan

    def _snapshot_note(self) -> str:
        with self.sessions() as session:
            times = [
                str(p.details["reconciled_at"])
                for p in self._postings(session, "hit")
                if p.details.get("reconciled_at")
            ]
        if not times:
            return (
                "MTurk's assignments were never read here: run `assistlab mturk reconcile` "
                "first (a dry run sends no request)"
            )
        return (
            f"planned from MTurk's assignments as read at {min(times)} (`assistlab mturk "
            "reconcile` reads them afresh)"
        )

    def _snapshot_or_fetch(self, dry_run: bool) -> dict[str, dict[str, Any]]:
        if not dry_run:
            return self._fetch_assignments()
        with self.sessions() as session:
            return self._snapshot(session)

    def _decide(self, operation: str, params: dict[str, Any], target: str) -> str:
        """Approve or reject one assignment; if MTurk refuses because it is decided
        already (an auto-approval, an earlier run), say what it is now."""
        try:
            self._call(operation, **params)
            return target.lower()
        except MturkError:
            now = self._call("get_assignment", AssignmentId=params["AssignmentId"])
            status = now["Assignment"]["AssignmentStatus"]
            if status == target:
                return f"{target.lower()} already"
            raise

    def _record_decision(self, participant_id: str, status: str) -> None:
        with self.sessions() as session, session.begin():
            p = session.get(Participant, participant_id)
            if p is not None:
                review_rules.record_decision(session, p, status)
