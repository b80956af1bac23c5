"""The study's MTurk rows in the database, and the plan every operation makes from them:
its HITs and qualification (table ``posting``), the participants who came through one of
its HITs, MTurk's assignments as the last reconcile stored them, and the spend cap.

Every operation first makes a *plan* (:class:`Plan`) from the database alone, which
``--dry-run`` prints and stops at (no request at all), and which the spend cap checks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.requester import ledger
from server.requester.mturk.client import MturkClient
from server.study.models.payment import Posting
from server.study.models.study import Participant

__all__ = ["MturkRecords", "Plan"]


@dataclass
class Plan:
    """What a command will do (or did): one line per action and the money it moves."""

    verb: str
    environment: str
    actions: list[dict[str, Any]] = field(default_factory=list)
    spend_cents: int = 0  # new money committed against the cap
    moves_cents: int = 0  # money paid out by it (approvals pay committed rewards)
    notes: list[str] = field(default_factory=list)
    done: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "verb": self.verb,
            "environment": self.environment,
            "actions": self.actions,
            "spend_usd": self.spend_cents / 100,
            "pays_usd": self.moves_cents / 100,
            "notes": self.notes,
            "done": self.done,
        }


class MturkRecords(MturkClient):
    """The study's MTurk rows in this environment."""

    def _check(self, session: Session, plan: Plan, what: str) -> None:
        """The spend cap on ``plan``'s new spending; the refusal carries the plan."""
        try:
            ledger.check_spend(
                session,
                self.study,
                platform="mturk",
                environment=self.environment,
                new_cents=plan.spend_cents,
                what=what,
            )
        except ledger.SpendCapExceeded as exc:
            exc.plan = plan  # type: ignore[attr-defined]
            raise

    def _postings(self, session: Session, kind: str) -> list[Posting]:
        return list(
            session.scalars(
                sa.select(Posting)
                .where(
                    Posting.study_id == self.study.id,
                    Posting.platform == "mturk",
                    Posting.environment == self.environment,
                    Posting.kind == kind,
                )
                .order_by(Posting.id)
            )
        )

    def _hit_ids(self, session: Session) -> list[str]:
        ids = [p.external_id for p in self._postings(session, "hit") if p.external_id]
        return list(dict.fromkeys([*ids, *self.extra_hits]))

    def _participants(self, session: Session) -> list[Participant]:
        """The study's MTurk participants who came through one of this environment's
        HITs (by the ``hitId`` of their link)."""
        hits = self._hit_ids(session)
        if not hits:
            return []
        return list(
            session.scalars(
                sa.select(Participant)
                .where(
                    Participant.study_id == self.study.id,
                    Participant.platform == "mturk",
                    Participant.hit_id.in_(hits),
                )
                .order_by(Participant.created_at, Participant.id)
            )
        )

    def _snapshot(self, session: Session) -> dict[str, dict[str, Any]]:
        """MTurk's assignments as the last reconcile stored them, by assignment id."""
        out: dict[str, dict[str, Any]] = {}
        for p in self._postings(session, "hit"):
            out.update(p.details.get("snapshot", {}))
        return out
