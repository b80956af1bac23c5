"""Plain-text tables of the requester commands, shared by the MTurk and Prolific CLIs:
the payment ledger (:func:`format_ledger`, :func:`format_summary`, :func:`ledger_json`)
and any list of rows (:func:`format_table`). Pure functions: no database, no I/O."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime
from typing import Any

from server.requester.cost import dollars
from server.study.models.payment import Payment

__all__ = ["format_ledger", "format_summary", "format_table", "ledger_json", "short"]

LEDGER_COLUMNS = (
    "id",
    "participant",
    "worker",
    "assignment",
    "where",
    "amount",
    "fee",
    "status",
    "tries",
    "token",
    "created",
    "sent",
    "paid",
    "external id",
    "error",
)


def short(value: str | None, n: int = 12) -> str:
    """``value`` cut to ``n`` characters (an ellipsis marks the cut); "-" for none."""
    if not value:
        return "-"
    return value if len(value) <= n else value[: n - 1] + "\u2026"


def _time(value: datetime | None) -> str:
    return value.strftime("%Y-%m-%d %H:%M:%S") if value else "-"


def format_table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """Columns padded to their widest cell, a rule under the header; "" for no rows."""
    body = [["-" if c is None or c == "" else str(c) for c in row] for row in rows]
    if not body:
        return ""
    widths = [max(len(h), *(len(r[i]) for r in body)) for i, h in enumerate(headers)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in body]
    return "\n".join(lines) + "\n"


def format_ledger(rows: Sequence[Payment]) -> str:
    """The ledger as a table, one payment a line, amounts in dollars: what ``assistlab
    mturk|prolific ledger`` print."""
    if not rows:
        return "no payments in the ledger\n"
    return format_table(
        LEDGER_COLUMNS,
        (
            (
                r.id,
                short(r.participant_id, 10),
                r.worker_id,
                short(r.assignment_id, 16),
                f"{r.platform}/{r.environment}",
                f"${dollars(r.amount_cents)}",
                f"${dollars(r.fee_cents)}",
                r.status,
                r.attempts,
                short(r.token, 18),
                _time(r.created_at),
                _time(r.sent_at),
                _time(r.paid_at),
                short(r.external_id, 16),
                short(r.error, 40),
            )
            for r in rows
        ),
    )


def format_summary(summary: Mapping[str, Mapping[str, Mapping[str, int]]]) -> str:
    """:func:`ledger.ledger_summary`'s counts as lines: per platform/environment and
    status, the rows and their amounts and fees in dollars."""
    if not summary:
        return ""
    rows = []
    for where, by_status in summary.items():
        for status, s in by_status.items():
            total = s["amount_cents"] + s["fee_cents"]
            rows.append(
                (
                    where,
                    status,
                    s["rows"],
                    f"${dollars(s['amount_cents'])}",
                    f"${dollars(s['fee_cents'])}",
                    f"${dollars(total)}",
                )
            )
    return format_table(("where", "status", "rows", "amount", "fees", "total"), rows)


def ledger_json(rows: Sequence[Payment], summary: Mapping[str, Any]) -> dict[str, Any]:
    """The ledger as JSON-ready values (``--json``): every column of each row, and the
    summary."""

    def iso(value: datetime | None) -> str | None:
        return value.isoformat() if value else None

    return {
        "rows": [
            {
                "id": r.id,
                "study_id": r.study_id,
                "participant_id": r.participant_id,
                "platform": r.platform,
                "environment": r.environment,
                "kind": r.kind,
                "worker_id": r.worker_id,
                "assignment_id": r.assignment_id,
                "amount_cents": r.amount_cents,
                "fee_cents": r.fee_cents,
                "token": r.token,
                "status": r.status,
                "attempts": r.attempts,
                "reason": r.reason,
                "rule": r.rule,
                "external_id": r.external_id,
                "error": r.error,
                "created_at": iso(r.created_at),
                "sent_at": iso(r.sent_at),
                "paid_at": iso(r.paid_at),
            }
            for r in rows
        ],
        "summary": dict(summary),
    }
