"""``assistlab mturk``: post, reconcile, approve, reject, pay and expire on MTurk
(docs/requester.md, docs/cli.md).

    assistlab mturk create-hit --url URL [--reward USD] [--assignments N] ...
    assistlab mturk block | list | reconcile [--apply] | ledger
    assistlab mturk approve | reject [--reason TEXT] | bonus | expire [--hit ID]

The sandbox by default; ``--live`` for real money, which asks for the study id unless
``--yes`` (and refuses in a shell that cannot ask). Every command that changes anything
takes ``--dry-run``: it prints the plan and the money and sends no request at all.
Every error is one line and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from server.commands.options import (
    Parser,
    check_output,
    database_url_option,
    integer,
    positive,
    positive_float,
    study_database,
    study_option,
)

__all__ = ["add_parser", "run"]

WRITES = ("create-hit", "block", "approve", "reject", "bonus", "expire")


def add_parser(sub: Any) -> Parser:
    mturk: Parser = sub.add_parser(
        "mturk",
        help="post HITs, reconcile, approve, reject, pay bonuses and expire on MTurk",
        description="The study's requester side on Amazon Mechanical Turk, through boto3: "
        "the sandbox unless --live (docs/requester.md).",
    )
    verbs = mturk.add_subparsers(
        dest="mturk_verb", metavar="VERB", parser_class=Parser, required=True
    )

    def verb(name: str, help: str) -> Parser:
        p: Parser = verbs.add_parser(name, help=help, description=help[0].upper() + help[1:] + ".")
        study_option(p)
        database_url_option(p)
        p.add_argument(
            "--live",
            action="store_true",
            help="the live marketplace: real workers, real money (default: the sandbox)",
        )
        p.add_argument(
            "--profile", metavar="NAME", help="an AWS profile of ~/.aws/credentials to use"
        )
        p.add_argument(
            "--hit",
            action="append",
            default=[],
            metavar="HITID",
            help="also count this HIT as the study's (one made outside assistlab); repeatable",
        )
        p.add_argument("--json", type=Path, metavar="PATH", help="also write the result as JSON")
        if name in WRITES:
            p.add_argument(
                "--dry-run",
                action="store_true",
                help="print what would be done and what it costs; send no request at all",
            )
            p.add_argument("--yes", action="store_true", help="with --live: go on without asking")
        p.set_defaults(mturk_parser=p)
        return p

    create = verb("create-hit", "post a HIT whose page is the study (an ExternalQuestion)")
    create.add_argument("--url", required=True, help="the study's public https:// address")
    create.add_argument(
        "--reward",
        type=positive_float("--reward"),
        metavar="USD",
        help="pay per assignment (default: [payment] base_usd)",
    )
    create.add_argument(
        "--assignments",
        type=positive("--assignments"),
        metavar="N",
        help="assignments of the HIT (default: [mturk] assignments)",
    )
    create.add_argument(
        "--lifetime-hours",
        type=positive_float("--lifetime-hours"),
        metavar="H",
        help="how long it can be accepted (default: [mturk] lifetime_hours)",
    )
    create.add_argument(
        "--duration-minutes",
        type=positive("--duration-minutes"),
        metavar="M",
        help="time from accepting to submitting (default: [mturk] duration_minutes)",
    )
    create.add_argument(
        "--auto-approve-days",
        type=positive_float("--auto-approve-days"),
        metavar="D",
        help="MTurk approves by itself after this (default: [mturk] auto_approve_days)",
    )
    create.add_argument(
        "--keywords", metavar="A,B", help="comma-separated (default: [mturk] keywords)"
    )
    create.add_argument(
        "--min-approval-rate",
        type=integer("--min-approval-rate", 0),
        metavar="PCT",
        help="workers' approval rate at least (default: [mturk] min_approval_rate)",
    )
    create.add_argument(
        "--min-approved-hits",
        type=integer("--min-approved-hits", 0),
        metavar="N",
        help="workers' approved HITs at least (default: [mturk] min_approved_hits)",
    )
    create.add_argument(
        "--locales",
        metavar="US,CA",
        help="countries workers must be in, comma-separated (default: [mturk] locales)",
    )
    verb("block", "give the study's qualification to every worker who took part")
    verb("list", "the study's HITs as MTurk reports them")
    rec = verb("reconcile", "MTurk's assignments against the participant table")
    rec.add_argument(
        "--apply",
        action="store_true",
        help="make statuses here follow MTurk's decisions and mark attempts past their "
        "deadline returned",
    )
    verb("ledger", "the study's payment ledger (this environment)")
    verb("balance", "the requester account's available balance")
    approve = verb("approve", "approve the submissions of participants who finished")
    approve.add_argument("--feedback", metavar="TEXT", help="a message the workers read")
    reject = verb("reject", "reject the submissions the study's [review] rules mark")
    reject.add_argument(
        "--reason", metavar="TEXT", help="what workers read (default: [review] reason)"
    )
    bonus = verb("bonus", "pay every approved participant's bonus through the ledger")
    bonus.add_argument(
        "--cancel",
        type=positive("--cancel"),
        metavar="PAYMENT_ID",
        help="instead: cancel a pending bonus that was never sent (from `ledger`); no later "
        "run pays it",
    )
    verb("expire", "stop offering the study's HITs (all, or those named by --hit)")
    return mturk


def run(args: argparse.Namespace, parser: Parser) -> int:
    from server.db import make_engine, session_factory
    from server.requester import ledger
    from server.requester.common import confirm, plan_text, write_json
    from server.requester.mturk.client import MturkError
    from server.requester.mturk.operations import Mturk

    p: Parser = args.mturk_parser
    verb: str = args.mturk_verb
    check_output(args.json, "--json", p)
    settings, study = study_database(args, p)
    environment = "live" if args.live else "sandbox"
    dry_run = bool(getattr(args, "dry_run", False))
    engine = make_engine(settings.database_url)
    sessions = session_factory(engine)
    extra = [h.strip().upper() for h in args.hit]

    def attempt(turk: Mturk, dry: bool) -> dict[str, Any]:
        try:
            return _dispatch(turk, verb, args, study, dry)
        except ledger.SpendCapExceeded as exc:
            plan = getattr(exc, "plan", None)
            if plan is not None:
                sys.stdout.write(plan_text(plan.as_dict(), dry_run=True))
            p.error(str(exc))
        except (MturkError, ledger.Refused) as exc:
            p.error(str(exc))

    try:
        if verb in WRITES and args.live and not dry_run:
            if not args.yes and sys.stdin.isatty():
                # show the plan (made from the database alone: no request) before asking
                preview = attempt(Mturk(None, sessions, study, environment, extra_hits=extra), True)
                preview.pop("_text", None)
                sys.stdout.write(plan_text(preview, dry_run=False))
            refused = confirm(
                f"`assistlab mturk {verb} --live` acts on the live marketplace (real "
                "workers, real money)",
                study_id=study.id,
                yes=args.yes,
            )
            if refused is not None:
                p.error(refused)
        try:
            client = None if dry_run or verb == "ledger" else _client(environment, args.profile)
        except Exception as exc:  # botocore: no credentials, a profile that does not exist
            p.error(f"cannot make the MTurk client: {type(exc).__name__}: {exc}")
        result = attempt(Mturk(client, sessions, study, environment, extra_hits=extra), dry_run)
    finally:
        engine.dispose()
    text = result.pop("_text", None)
    if text is None:
        text = plan_text(result, dry_run=dry_run)
    sys.stdout.write(text)
    if args.json is not None:
        try:
            write_json(args.json, result)
        except OSError as exc:
            p.error(f"--json: cannot write {str(args.json)!r}: {exc.strerror or exc}")
        sys.stdout.write(f"wrote {args.json}\n")
    return 0


def _client(environment: str, profile: str | None) -> Any:
    from server.requester.mturk.client import make_client

    return make_client(environment, profile=profile)


def _split(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


def _dispatch(
    turk: Any, verb: str, args: argparse.Namespace, study: Any, dry_run: bool
) -> dict[str, Any]:
    from server.requester import ledger
    from server.requester.cost import dollars
    from server.requester.mturk.posting import hit_spec
    from server.requester.report import format_ledger, format_summary, ledger_json

    if verb == "create-hit":
        spec = hit_spec(
            study,
            args.url,
            reward_usd=args.reward,
            assignments=args.assignments,
            lifetime_hours=args.lifetime_hours,
            duration_minutes=args.duration_minutes,
            auto_approve_days=args.auto_approve_days,
            keywords=_split(args.keywords),
            min_approval_rate=args.min_approval_rate,
            min_approved_hits=args.min_approved_hits,
            locales=_split(args.locales),
        )
        return dict(turk.create_hit(spec, dry_run=dry_run).as_dict())
    if verb == "block":
        return dict(turk.block(dry_run=dry_run).as_dict())
    if verb == "list":
        hits = turk.list_hits()
        return {"hits": hits, "_text": _format_hits(hits, turk.environment)}
    if verb == "reconcile":
        rec = turk.reconcile(apply=args.apply)
        return {**rec, "_text": _format_reconcile(rec)}
    if verb == "ledger":
        with turk.sessions() as session:
            rows = ledger.ledger_rows(
                session, study.id, platform="mturk", environment=turk.environment
            )
            summary = ledger.ledger_summary(rows)
            text = format_ledger(rows) + format_summary(summary)
            return {**ledger_json(rows, summary), "_text": text}
    if verb == "balance":
        b = turk.balance()
        text = f"MTurk {b['environment']}: ${b['available_usd']} available"
        if b["on_hold_usd"]:
            text += f", ${b['on_hold_usd']} on hold"
        return {**b, "_text": text + "\n"}
    if verb == "approve":
        return dict(turk.approve(dry_run=dry_run, feedback=args.feedback).as_dict())
    if verb == "reject":
        return dict(turk.reject(dry_run=dry_run, reason=args.reason).as_dict())
    if verb == "bonus" and args.cancel is not None:
        with turk.sessions() as session:
            row = ledger.cancel(session, study.id, "mturk", args.cancel)
            if row.environment != turk.environment:
                raise ledger.Refused(
                    f"payment {row.id} is in the {row.environment}, not the {turk.environment}"
                    f"{'' if row.environment == 'sandbox' else ': add --live'}"
                )
            if dry_run:
                session.rollback()
            else:
                session.commit()
            text = (
                f"{'dry run: would cancel' if dry_run else 'cancelled'} payment {row.id}: "
                f"${dollars(row.amount_cents)} to {row.worker_id}\n"
            )
        return {"cancelled": row.id, "dry_run": dry_run, "_text": text}
    if verb == "bonus":
        return dict(turk.bonus(dry_run=dry_run).as_dict())
    if verb == "expire":
        hits = [h.strip().upper() for h in args.hit] or None
        return dict(turk.expire(hits, dry_run=dry_run).as_dict())
    raise AssertionError(verb)


def _format_hits(hits: list[dict[str, Any]], environment: str) -> str:
    from server.report import text_table

    if not hits:
        return f"no HITs of this study in the {environment} yet (`assistlab mturk create-hit`)\n"
    cols = (
        "hit",
        "status",
        "reward",
        "assignments",
        "available",
        "pending",
        "completed",
        "expires",
    )
    rows = [
        [
            str(h[k] if h[k] is not None else "")
            for k in (
                "hit_id",
                "status",
                "reward_usd",
                "assignments",
                "available",
                "pending",
                "completed",
                "expires",
            )
        ]
        for h in hits
    ]
    return "\n".join(text_table(cols, rows)) + "\n"


def _format_reconcile(rec: dict[str, Any]) -> str:
    from server.report import text_table

    counts = ", ".join(f"{k} {v}" for k, v in sorted(rec["counts"].items())) or "nothing yet"
    head = f"reconcile {rec['study']} ({rec['environment']}) at {rec['reconciled_at']}: {counts}\n"
    cols = (
        "category",
        "worker",
        "assignment",
        "hit",
        "mturk",
        "here",
        "participant",
        "reject rules",
    )
    keys = (
        "category",
        "worker_id",
        "assignment_id",
        "hit_id",
        "mturk_status",
        "status_here",
        "participant_id",
        "reject_rules",
    )
    rows = []
    for r in sorted(rec["rows"], key=lambda r: (r["category"], r["assignment_id"] or "")):
        rows.append(
            [
                ",".join(v) if isinstance(v := r[k], list) else ("" if v is None else str(v))
                for k in keys
            ]
        )
    text = head + ("\n".join(text_table(cols, rows)) + "\n" if rows else "")
    for c in rec["changed"]:
        text += f"changed {c['participant_id']}: {c['from']} -> {c['to']}\n"
    return text
