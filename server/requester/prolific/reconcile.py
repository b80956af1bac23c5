"""Prolific's submissions against the participants here (docs/prolific.md, "Reconcile"):
reading them (and keeping them on each study's ``posting`` row, the snapshot dry runs
plan from: :class:`SnapshotClient`), sorting every submission and participant into a
category, and with ``--apply`` recording here what Prolific decided and who left. The
rules come from :mod:`server.requester.review_rules`."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session

from server.requester import review_rules
from server.requester.ledger import Refused
from server.requester.prolific.client import ProlificClient, normalise_status
from server.requester.prolific.records import created_ids, study_participants, study_postings
from server.requester.review_rules import FINISHED_STATUSES, PROLIFIC
from server.study import service
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.study import Participant

__all__ = [
    "CATEGORIES",
    "LEFT_CATEGORY",
    "ReconcileRow",
    "SnapshotClient",
    "Submission",
    "categorise",
    "reconcile",
    "summarise",
]


@dataclass(frozen=True)
class ReconcileRow:
    """One Prolific submission or one participant here, and what they say together."""

    category: str
    prolific_study: str | None
    submission: str | None
    prolific_status: str | None
    participant: str | None
    worker: str | None
    status_here: str | None
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {
            "category": self.category,
            "prolific_study": self.prolific_study,
            "submission": self.submission,
            "prolific_status": self.prolific_status,
            "participant": self.participant,
            "worker": self.worker,
            "status_here": self.status_here,
            "note": self.note,
        }


CATEGORIES = (
    "unknown",
    "not_joined",
    "not_completed",
    "screened_out",
    "not_submitted",
    "returned",
    "timed_out",
    "matched",
)


# The category of a submission Prolific shows ended unsubmitted, by its status
# (review_rules.PROLIFIC.left says what --apply records for each).
LEFT_CATEGORY = {"RETURNED": "returned", "TIMED OUT": "timed_out"}


def _key(worker: Any, session_id: Any) -> tuple[str, str]:
    # Prolific's ids are lower-case hex; participants' ids are stored lower-cased
    return (str(worker or "").strip().lower(), str(session_id or "").strip().lower())


@dataclass
class Submission:
    """One submission as Prolific listed it (``data``), of Prolific study
    ``prolific_study``."""

    prolific_study: str
    data: dict[str, Any]

    @property
    def id(self) -> str:
        return str(self.data.get("id", ""))

    @property
    def worker(self) -> str:
        return str(self.data.get("participant_id") or self.data.get("participant") or "")

    @property
    def status(self) -> str:
        return normalise_status(self.data.get("status"))


class SnapshotClient:
    """Prolific's submissions as the last real read stored them on each study's
    ``posting`` row (``details["snapshot"]``): what dry runs plan from, so that a dry run
    sends no request at all. Anything else it is asked is refused."""

    def __init__(self, session: Session, study_id: str) -> None:
        self.snapshots: dict[str, list[dict[str, Any]]] = {}
        self.taken_at: list[str] = []
        for posting in study_postings(session, study_id):
            if posting.external_id:
                self.snapshots[str(posting.external_id)] = list(posting.details.get("snapshot", []))
                if posting.details.get("snapshot_at"):
                    self.taken_at.append(str(posting.details["snapshot_at"]))

    @property
    def as_of(self) -> str | None:
        """When the oldest of the snapshots was taken (None: never)."""
        return min(self.taken_at) if self.taken_at else None

    def list_submissions(self, study_id: str) -> list[dict[str, Any]]:
        return self.snapshots.get(study_id, [])

    def __getattr__(self, name: str) -> Any:
        raise Refused(f"a dry run sends no request to Prolific (it was asked for {name})")


def _store_snapshot(
    session: Session, study_id: str, listed: dict[str, list[dict[str, Any]]]
) -> None:
    """Keep what Prolific listed on each study's posting, for later dry runs."""
    now = utcnow().isoformat().replace("+00:00", "Z")
    for posting in study_postings(session, study_id):
        if posting.external_id in listed:
            posting.details = {
                **posting.details,
                "snapshot": listed[str(posting.external_id)],
                "snapshot_at": now,
            }
    session.commit()


def categorise(
    session: Session, study: StudyConfig, client: ProlificClient | SnapshotClient
) -> list[tuple[ReconcileRow, Submission | None, Participant | None]]:
    ids = created_ids(session, study.id)
    participants = study_participants(session, study.id)
    session.commit()  # no transaction open while Prolific answers
    fetched = {pid: client.list_submissions(pid) for pid in ids}
    if not isinstance(client, SnapshotClient):
        _store_snapshot(session, study.id, fetched)
    subs = [Submission(pid, s) for pid in ids for s in fetched[pid]]
    by_key: dict[tuple[str, str], Participant] = {}
    for each in participants:
        by_key.setdefault(
            _key(each.worker_id, each.external_session_id or each.assignment_id), each
        )
    seen: set[str] = set()
    out: list[tuple[ReconcileRow, Submission | None, Participant | None]] = []
    for sub in subs:
        p = by_key.get(_key(sub.worker, sub.id))
        if p is not None:
            seen.add(p.id)
        status = sub.status
        note = ""
        if p is None:
            if status in PROLIFIC.submitted:
                category = "unknown"
                note = "submitted on Prolific, but no participant here has this session"
            else:
                category = LEFT_CATEGORY.get(status, "not_joined")
                note = "no participant here (the link never reached the join page)"
        elif status in LEFT_CATEGORY:
            category = LEFT_CATEGORY[status]
        elif status in PROLIFIC.submitted and p.status == "screened_out":
            category = "screened_out"
        elif status in PROLIFIC.submitted and p.status not in FINISHED_STATUSES:
            category = "not_completed"
            note = "submitted on Prolific before the trials were played to the end here"
        elif p.status in FINISHED_STATUSES and status not in PROLIFIC.submitted:
            category = "not_submitted"
            note = f"finished here, {status.lower() or 'no status'} on Prolific"
        else:
            category = "matched"
        row = ReconcileRow(
            category=category,
            prolific_study=sub.prolific_study,
            submission=sub.id,
            prolific_status=status or None,
            participant=p.id if p else None,
            worker=sub.worker or None,
            status_here=p.status if p else None,
            note=note,
        )
        out.append((row, sub, p))
    listed = {i.lower() for i in ids}
    for p in participants:
        if p.id in seen or (p.hit_id or "").lower() not in listed:
            continue
        if p.status in FINISHED_STATUSES:
            category, note = "not_submitted", "finished here, no submission on Prolific"
        else:
            category, note = "matched", "no submission on Prolific (yet)"
        row = ReconcileRow(
            category=category,
            prolific_study=p.hit_id,
            submission=None,
            prolific_status=None,
            participant=p.id,
            worker=p.worker_id,
            status_here=p.status,
            note=note,
        )
        out.append((row, None, p))
    return out


def reconcile(
    session: Session, study: StudyConfig, client: ProlificClient, *, apply: bool = False
) -> list[ReconcileRow]:
    """Prolific's submissions of every created study against the participants here
    (by ``PROLIFIC_PID`` = ``worker_id`` and ``SESSION_ID`` = the session id). With
    ``apply``, a participant whose submission Prolific shows returned (timed out) is
    marked ``returned`` (``abandoned``) here if its status allows it, and one Prolific
    approved or rejected (its auto-approval, a decision on Prolific's dashboard) is
    marked so here, as MTurk's reconcile does (:func:`review_rules.record_decision`);
    committed."""
    rows = categorise(session, study, client)
    out = []
    for row, sub, p in rows:
        target = PROLIFIC.left.get(sub.status) if sub is not None else None
        decision = PROLIFIC.decisions.get(sub.status) if sub is not None else None
        if apply and p is not None and decision is not None:
            current = session.get(Participant, p.id)
            if current is not None and review_rules.record_decision(session, current, decision):
                row = ReconcileRow(**{**row.as_dict(), "note": f"marked {decision} here"})
        elif apply and p is not None and target:
            current = session.get(Participant, p.id)
            if current is not None and target in service.ALLOWED.get(current.status, ()):
                try:
                    service.advance(session, current, target)
                    row = ReconcileRow(**{**row.as_dict(), "note": f"marked {target} here"})
                except service.BadTransition as exc:
                    row = ReconcileRow(**{**row.as_dict(), "note": str(exc)})
            elif current is not None and current.status != target:
                row = ReconcileRow(
                    **{**row.as_dict(), "note": f"left {current.status} (final here)"}
                )
        out.append(row)
    session.commit()
    return out


def summarise(rows: Iterable[ReconcileRow]) -> dict[str, int]:
    counts = dict.fromkeys(CATEGORIES, 0)
    for r in rows:
        counts[r.category] = counts.get(r.category, 0) + 1
    return counts
