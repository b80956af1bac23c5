"""MTurk's submitted assignments against the participant table (docs/requester.md,
"Reconcile"): reading them (and keeping them on each HIT's ``posting`` row, the snapshot
dry runs plan from), sorting every assignment and participant into a category, and with
``--apply`` recording here what MTurk decided and who left. The rules come from
:mod:`server.requester.review_rules`."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from server.requester import review_rules
from server.requester.mturk.client import iso
from server.requester.mturk.records import MturkRecords
from server.requester.review_rules import FINISHED_STATUSES, LEFT_STATUSES, MTURK
from server.study import service
from server.study.models.study import Participant

__all__ = ["MturkReconcile"]


class MturkReconcile(MturkRecords):
    """Reconcile: what MTurk knows about the study's assignments, against the
    participants here."""

    def _fetch_assignments(self) -> dict[str, dict[str, Any]]:
        """MTurk's submitted assignments of every HIT of the study, by assignment id, and
        stored on each HIT's posting as the snapshot dry runs plan from."""
        with self.sessions() as session:
            hits = self._hit_ids(session)
        found: dict[str, dict[str, Any]] = {}
        per_hit: dict[str, dict[str, dict[str, Any]]] = {}
        for hit in hits:
            per_hit[hit] = {}
            for a in self._pages(
                "list_assignments_for_hit",
                "Assignments",
                HITId=hit,
                MaxResults=100,
                AssignmentStatuses=list(MTURK.submitted),
            ):
                row = {
                    "assignment_id": a["AssignmentId"],
                    "worker_id": a["WorkerId"],
                    "hit_id": a["HITId"],
                    "status": a["AssignmentStatus"],
                    "submitted_at": iso(a.get("SubmitTime")),
                }
                per_hit[hit][a["AssignmentId"]] = row
                found[a["AssignmentId"]] = row
        with self.sessions() as session, session.begin():
            for p in self._postings(session, "hit"):
                if p.external_id in per_hit:
                    p.details = {
                        **p.details,
                        "snapshot": per_hit[p.external_id],
                        "reconciled_at": iso(self.now()),
                    }
        return found

    def _reject_marks(
        self, participant: Participant | None, there: dict[str, Any] | None
    ) -> list[str]:
        """The ``[review] reject`` rules that mark this submission (none if MTurk does
        not list it as submitted and awaiting review)."""
        if there is None or there["status"] != MTURK.awaiting:
            return []
        status = participant.status if participant is not None else None
        return review_rules.reject_marks(status, self.study.review.reject)

    def reconcile(self, *, apply: bool) -> dict[str, Any]:
        """MTurk's submitted assignments against the participant table (docs/requester.md
        "Reconcile"). With ``apply``, statuses here follow MTurk's decisions (approved,
        rejected) and attempts whose assignment deadline passed unsubmitted are marked
        ``returned``."""
        there = self._fetch_assignments()
        now = self.now()
        rows: list[dict[str, Any]] = []
        changed: list[dict[str, Any]] = []
        with self.sessions() as session, session.begin():
            details = {p.external_id: p.details for p in self._postings(session, "hit")}
            participants = self._participants(session)
            by_assignment = {p.assignment_id: p for p in participants}
            for aid, a in sorted(there.items()):
                p = by_assignment.get(aid)
                if p is None:
                    category = "unknown_here"
                elif p.status in FINISHED_STATUSES:
                    category = "matched"
                else:
                    category = "not_completed_here"
                rows.append(self._row(category, p, a))
            for p in participants:
                if p.assignment_id in there:
                    continue
                duration = details.get(p.hit_id, {}).get("duration_s", 0)
                deadline = p.created_at + timedelta(seconds=int(duration or 0))
                if p.status in FINISHED_STATUSES:
                    category = "submitted_here_not_there"
                elif p.status in LEFT_STATUSES:
                    category = p.status
                elif duration and now > deadline:
                    category = "returned_or_abandoned"
                    left = MTURK.unlisted_past_deadline
                    if apply and left is not None:
                        was = p.status
                        service.advance(session, p, left, now=now)
                        changed.append({"participant_id": p.id, "from": was, "to": left})
                else:
                    category = "in_progress"
                rows.append(self._row(category, p, None))
            if apply:
                for row in rows:
                    p = by_assignment.get(row["assignment_id"])
                    target = MTURK.decisions.get(row["mturk_status"] or "")
                    if p is None or target is None:
                        continue
                    was = p.status
                    if review_rules.record_decision(session, p, target, now=now):
                        changed.append({"participant_id": p.id, "from": was, "to": target})
        counts: dict[str, int] = {}
        for row in rows:
            counts[row["category"]] = counts.get(row["category"], 0) + 1
        return {
            "study": self.study.id,
            "environment": self.environment,
            "reconciled_at": iso(now),
            "counts": counts,
            "rows": rows,
            "changed": changed,
        }

    def _row(
        self, category: str, p: Participant | None, a: dict[str, Any] | None
    ) -> dict[str, Any]:
        return {
            "category": category,
            "worker_id": a["worker_id"] if a else p.worker_id if p else None,
            "assignment_id": a["assignment_id"] if a else p.assignment_id if p else None,
            "hit_id": a["hit_id"] if a else p.hit_id if p else None,
            "mturk_status": a["status"] if a else None,
            "submitted_at": a["submitted_at"] if a else None,
            "participant_id": p.id if p else None,
            "status_here": p.status if p else None,
            "reject_rules": self._reject_marks(p, a),
        }
