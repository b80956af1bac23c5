"""``assistlab prolific``: Prolific's requester commands (docs/prolific.md, docs/cli.md).

    assistlab prolific create-study --url URL [--places N] [--publish] [--dry-run] [--yes]
    assistlab prolific list
    assistlab prolific reconcile [--json PATH] [--apply]
    assistlab prolific approve [--dry-run] [--yes]
    assistlab prolific reject [--reason TEXT] [--dry-run] [--yes]
    assistlab prolific bonus [--dry-run] [--yes] [--confirm-paid ID | --resend ID | --cancel ID]
    assistlab prolific ledger [--json PATH]

Each works on the study's existing database (``--database-url``, ``--study``) and
Prolific's API (``--api-url``, token in ``PROLIFIC_API_TOKEN``). A command that would
change something on Prolific prints what it would do first, and asks; ``--dry-run``
stops there, ``--yes`` answers for a script. A refusal is one line and exit status 2;
an error from Prolific is one line and exit status 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from server.commands.options import (
    Parser,
    check_output,
    database_url_option,
    positive,
    study_database,
    study_option,
)

__all__ = ["add_parser", "http_client", "run"]

TIMEOUT_S = 30.0


def http_client() -> Any:
    """The HTTP client the commands use (tests replace it with one on a mock transport)."""
    import httpx2

    return httpx2.Client(timeout=TIMEOUT_S, follow_redirects=False)


def add_parser(sub: Any) -> Parser:
    from server.requester.prolific.client import API_URL, TOKEN_ENV

    p: Parser = sub.add_parser(
        "prolific",
        help="Prolific: create the study, reconcile, approve, reject, pay bonuses",
        description="Create the Prolific study from the study file, reconcile Prolific's "
        "submissions with the participants here, approve, reject and pay bonuses behind "
        f"the payment ledger (docs/prolific.md). The API token comes from {TOKEN_ENV}.",
    )
    actions = p.add_subparsers(
        dest="prolific_action", metavar="ACTION", parser_class=type(p), required=True
    )

    def action(name: str, help: str, *, api: bool = True) -> Parser:
        description = help[0].upper() + help[1:] + "."
        v: Parser = actions.add_parser(name, help=help, description=description)
        database_url_option(v)
        study_option(v)
        if api:
            v.add_argument(
                "--api-url",
                default=API_URL,
                metavar="URL",
                help="Prolific's API (default: %(default)s)",
            )
        v.set_defaults(prolific_parser=v)
        return v

    def writes(v: Parser) -> None:
        v.add_argument(
            "--dry-run",
            action="store_true",
            help="print what it would do and the total; send nothing",
        )
        v.add_argument("--yes", action="store_true", help="do it without asking (for scripts)")

    create = action("create-study", "create the Prolific study (a draft) from the study file")
    create.add_argument(
        "--url", required=True, metavar="URL", help="the study's public address (the join page)"
    )
    create.add_argument(
        "--places",
        type=positive("--places"),
        metavar="N",
        help="participants it takes (default: [prolific] places)",
    )
    create.add_argument("--publish", action="store_true", help="publish it too (recruiting starts)")
    writes(create)
    action("list", "list the study's Prolific studies with their status and places")
    rec = action("reconcile", "compare Prolific's submissions with the participants here")
    rec.add_argument("--json", type=Path, metavar="PATH", help="also write the rows as JSON")
    rec.add_argument(
        "--apply",
        action="store_true",
        help="mark participants whose submission was returned (timed out) returned (abandoned)",
    )
    writes(action("approve", "approve the submissions of participants who finished"))
    rej = action("reject", "reject the submissions the study file's [review] reject rules mark")
    rej.add_argument(
        "--reason", metavar="TEXT", help="the message participants read (default: [review] reason)"
    )
    writes(rej)
    bon = action("bonus", "pay approved participants their bonus from the [payment] rule")
    writes(bon)
    which = bon.add_mutually_exclusive_group()
    which.add_argument(
        "--confirm-paid",
        type=positive("--confirm-paid"),
        metavar="PAYMENT_ID",
        help="mark an uncertain payment paid (after seeing it paid on Prolific)",
    )
    which.add_argument(
        "--resend",
        type=positive("--resend"),
        metavar="PAYMENT_ID",
        help="pay an uncertain payment again (after seeing on Prolific that it was not paid)",
    )
    which.add_argument(
        "--cancel",
        type=positive("--cancel"),
        metavar="PAYMENT_ID",
        help="cancel a pending bonus that was never sent to be paid; no later run pays it",
    )
    led = action("ledger", "print the study's Prolific payments and their totals", api=False)
    led.add_argument("--json", type=Path, metavar="PATH", help="also write the ledger as JSON")
    return p


def _say(text: str = "") -> None:
    sys.stdout.write(text + ("\n" if not text.endswith("\n") else ""))
    sys.stdout.flush()


def _confirm(args: argparse.Namespace, parser: Parser, question: str, study_id: str) -> bool:
    """True to go on: ``--yes``, or the study id typed at the prompt (as ``assistlab
    mturk --live`` asks: :func:`server.requester.common.confirm`). In a shell that cannot
    answer (stdin is not a terminal) without ``--yes``: exit 2."""
    from server.requester.common import confirm

    refused = confirm(question.rstrip("?"), study_id=study_id, yes=args.yes)
    if refused is None:
        return True
    if not sys.stdin.isatty():
        parser.error(refused)
    return False


@contextmanager
def _database(args: argparse.Namespace, parser: Parser) -> Iterator[tuple[Any, Any]]:
    from server.db import make_engine, session_factory

    settings, study = study_database(args, parser)
    engine = make_engine(settings.database_url)
    try:
        with session_factory(engine)() as session:
            yield session, study
    finally:
        engine.dispose()


@contextmanager
def _client(args: argparse.Namespace) -> Iterator[Any]:
    from server.config import Settings
    from server.requester.prolific.client import ProlificClient

    secret = Settings().prolific_api_token  # the settings' one place for it
    token = secret.get_secret_value() if secret is not None else ""
    http = http_client()
    try:
        yield ProlificClient(http, token=token, base_url=args.api_url)
    finally:
        http.close()


def _write_json(path: Path | None, data: Any, parser: Parser) -> None:
    if path is None:
        return
    try:
        path.write_text(json.dumps(data, indent=1, default=str) + "\n")
    except OSError as exc:
        parser.error(f"--json: cannot write {str(path)!r}: {exc.strerror or exc}")
    _say(f"wrote {path}")


def run(args: argparse.Namespace, parser: Parser) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from server.requester.ledger import Refused
    from server.requester.prolific.client import ProlificError

    verb: Parser = args.prolific_parser
    handler = {
        "create-study": _create_study,
        "list": _list,
        "reconcile": _reconcile,
        "approve": _approve,
        "reject": _reject,
        "bonus": _bonus,
        "ledger": _ledger,
    }[args.prolific_action]
    check_output(getattr(args, "json", None), "--json", verb)
    try:
        return handler(args, verb)
    except ProlificError as exc:
        sys.stderr.write(f"{verb.prog}: error: {exc}\n")
        return 1
    except Refused as exc:
        verb.error(str(exc))
    except SQLAlchemyError as exc:
        sys.stderr.write(
            f"{verb.prog}: database error: {type(exc).__name__}: {str(exc).splitlines()[0]}\n"
        )
        return 1


def _usd(amount_cents: int) -> str:
    from server.requester.cost import dollars

    return f"${dollars(amount_cents)}"


# --- the verbs ---------------------------------------------------------------------------


def _create_study(args: argparse.Namespace, parser: Parser) -> int:
    from server.requester.prolific import posting

    with _database(args, parser) as (session, study):
        plan = posting.plan_create_study(session, study, url=args.url, places=args.places)
        session.commit()
        body = plan.body
        _say(
            f"Prolific study {body.get('name')!r} "
            f"(a draft{', then published' if args.publish else ''})"
        )
        _say(f"  link: {body.get('external_study_url')}")
        _say(
            f"  {plan.places} places at {_usd(plan.reward_cents)}, "
            f"{body.get('estimated_completion_time')} min, devices "
            f"{', '.join(body.get('device_compatibility', []))}; completion code "
            f"{body['completion_codes'][0]['code'] if body.get('completion_codes') else '-'}"
        )
        _say(
            f"  commits {_usd(plan.committed_cents)} "
            f"(rewards {_usd(plan.reward_cents * plan.places)}"
            f" + Prolific's fee {_usd(plan.fee_cents)}); the study's Prolific spend "
            f"becomes {_usd(plan.total_after_cents)}"
        )
        for w in plan.warnings:
            _say(f"  note: {w}")
        if args.dry_run:
            _say("dry run: nothing sent, nothing written")
            return 0
        what = "Publish" if args.publish else "Create"
        if not _confirm(
            args,
            parser,
            f"{what} it on Prolific, committing {_usd(plan.committed_cents)}?",
            study.id,
        ):
            _say("nothing done")
            return 1
        with _client(args) as client:
            result = posting.create_study(session, study, client, plan, publish=args.publish)
        how = "found the draft an earlier run created" if result.recovered else "created"
        _say(f"{how}: Prolific study {result.prolific_id} (posting {result.posting.id})")
        if result.published:
            _say("published: recruiting has started")
        else:
            _say("a draft: check it on Prolific, then publish it there (or run with --publish)")
    return 0


def _list(args: argparse.Namespace, parser: Parser) -> int:
    from server.requester.prolific import posting
    from server.requester.report import format_table

    with _database(args, parser) as (session, study), _client(args) as client:
        items = posting.list_studies(session, study, client)
    if not items:
        _say("no Prolific study yet: `assistlab prolific create-study --url ...`")
        return 0
    rows = [
        (
            i["posting"],
            i["prolific_id"],
            i["status_here"],
            i["status"],
            i["name"],
            f"{i['places_taken'] if i['places_taken'] is not None else '?'}/{i['places']}",
            _usd(int(i["reward_cents"] or 0)),
            _usd(i["committed_cents"]),
            i["created_at"][:19],
        )
        for i in items
    ]
    headers = ("posting", "prolific id", "here", "on prolific", "name", "taken", "reward")
    sys.stdout.write(format_table((*headers, "committed", "created"), rows))
    return 0


def _reconcile(args: argparse.Namespace, parser: Parser) -> int:
    from server.requester.prolific import reconcile
    from server.requester.report import format_table

    with _database(args, parser) as (session, study), _client(args) as client:
        rows = reconcile.reconcile(session, study, client, apply=args.apply)
    counts = reconcile.summarise(rows)
    if rows:
        sys.stdout.write(
            format_table(
                ("category", "submission", "on prolific", "participant", "worker", "here", "note"),
                (
                    (
                        r.category,
                        r.submission,
                        r.prolific_status,
                        r.participant,
                        r.worker,
                        r.status_here,
                        r.note,
                    )
                    for r in rows
                ),
            )
        )
    else:
        _say("no submissions on Prolific and no Prolific participants here")
    _say(", ".join(f"{k} {v}" for k, v in counts.items()))
    _write_json(args.json, {"rows": [r.as_dict() for r in rows], "counts": counts}, parser)
    return 0


def _review(args: argparse.Namespace, parser: Parser, action: str) -> int:
    from server.requester.prolific import reconcile, review

    if args.dry_run:
        # plan from what the last reconcile (or approve, reject) read: no request at all
        with _database(args, parser) as (session, study):
            snapshot = reconcile.SnapshotClient(session, study.id)
            if action == "approve":
                plan = review.plan_approve(session, study, snapshot)
            else:
                plan = review.plan_reject(session, study, snapshot, reason=args.reason)
            as_of = snapshot.as_of
            _say(
                f"dry run: Prolific's submissions as read at {as_of} (run `assistlab prolific "
                "reconcile` for a fresh read)"
                if as_of
                else "dry run: Prolific's submissions were never read here: run `assistlab "
                "prolific reconcile` first (a dry run sends no request)"
            )
            return _show_review(plan, action, dry_run=True)
    with _database(args, parser) as (session, study), _client(args) as client:
        if action == "approve":
            plan = review.plan_approve(session, study, client)
        else:
            plan = review.plan_reject(session, study, client, reason=args.reason)
        verb = action.rstrip("e")
        if not plan.items:
            _say(f"nothing to {action}")
            return 0
        _show_review(plan, action, dry_run=False)
        n = len(plan.items)
        if not _confirm(
            args,
            parser,
            f"{action.capitalize()} {n} submission{'s' if n != 1 else ''} on Prolific?",
            study.id,
        ):
            _say("nothing done")
            return 1
        result = (review.approve if action == "approve" else review.reject)(
            session, client, plan, progress=_say
        )
        for note in result.notes:
            _say(f"note: {note}")
        _say(f"{verb}ed {len(result.done)} submission{'s' if len(result.done) != 1 else ''}")
    return 0


def _show_review(plan: Any, action: str, *, dry_run: bool) -> int:
    """Print a review plan (the submissions, the money or the message); 0."""
    from server.requester.report import format_table

    if not plan.items:
        _say(f"nothing to {action}")
        return 0
    sys.stdout.write(
        format_table(
            ("submission", "worker", "participant", "here", "rule"),
            (
                (
                    i.submission,
                    i.worker,
                    i.participant.id if i.participant else None,
                    i.participant.status if i.participant else None,
                    i.rule,
                )
                for i in plan.items
            ),
        )
    )
    n = len(plan.items)
    if action == "approve":
        _say(
            f"approving {n} submission{'s' if n != 1 else ''} pays "
            f"{_usd(n * plan.reward_cents)} in rewards (committed when the study was "
            "created, so already counted against the spend cap)"
        )
    else:
        _say(f"message to each participant: {plan.message}")
    if dry_run:
        _say("dry run: nothing sent, nothing written")
    return 0


def _approve(args: argparse.Namespace, parser: Parser) -> int:
    return _review(args, parser, "approve")


def _reject(args: argparse.Namespace, parser: Parser) -> int:
    return _review(args, parser, "reject")


def _bonus(args: argparse.Namespace, parser: Parser) -> int:
    from server.requester.prolific import bonus
    from server.requester.report import format_table

    with _database(args, parser) as (session, study):
        if args.cancel is not None:
            from server.requester import ledger

            row = ledger.cancel(session, study.id, "prolific", args.cancel)
            if args.dry_run:
                session.rollback()
                _say(f"dry run: would cancel payment {row.id} ({_usd(row.amount_cents)})")
                return 0
            session.commit()
            _say(f"payment {row.id} cancelled ({_usd(row.amount_cents)} to {row.worker_id})")
            return 0
        if args.confirm_paid is not None:
            if args.dry_run:
                row = bonus.plan_resend(session, study, args.confirm_paid)
                _say(f"dry run: would mark payment {row.id} ({_usd(row.amount_cents)}) paid")
                return 0
            row = bonus.confirm_paid(session, study, args.confirm_paid)
            _say(f"payment {row.id} marked paid ({_usd(row.amount_cents)} to {row.worker_id})")
            return 0
        if args.resend is not None:
            row = bonus.plan_resend(session, study, args.resend)
            _say(
                f"payment {row.id}: {_usd(row.amount_cents)} to {row.worker_id}, sent "
                f"{row.sent_at:%Y-%m-%d %H:%M:%S} UTC ({row.attempts} attempt"
                f"{'s' if row.attempts != 1 else ''}), never confirmed"
            )
            if args.dry_run:
                _say("dry run: nothing sent")
                return 0
            if not _confirm(
                args,
                parser,
                "Pay it again? Only if Prolific's dashboard shows it was NOT paid, "
                "or it is paid twice",
                study.id,
            ):
                _say("nothing done")
                return 1
            with _client(args) as client:
                bonus.resend(session, client, row)
            _say(f"payment {row.id} paid")
            return 0
        plan = bonus.plan_bonus(session, study)
        session.commit()
        lines = [
            (
                "new",
                d.participant.id,
                d.participant.worker_id,
                _usd(d.amount_cents),
                _usd(d.fee_cents),
            )
            for d in plan.new
        ] + [
            ("resume", r.participant_id, r.worker_id, _usd(r.amount_cents), _usd(r.fee_cents))
            for r in plan.resume
        ]
        if lines:
            sys.stdout.write(format_table(("", "participant", "worker", "bonus", "fee"), lines))
        if plan.no_bonus:
            _say(f"{len(plan.no_bonus)} approved participant(s) earned no bonus")
        for p in plan.no_study:
            _say(
                f"skipped: participant {p.id} ({p.worker_id}) has no Prolific STUDY_ID here, "
                "so no bonus can be set up for it"
            )
        for r in plan.uncertain:
            _say(
                f"uncertain: payment {r.id} ({_usd(r.amount_cents)} to {r.worker_id}, Prolific "
                f"bulk bonus {r.external_id}) was sent to be paid at {r.sent_at:%Y-%m-%d %H:%M:%S} "
                "UTC and never confirmed: check Prolific's dashboard, then run `bonus "
                f"--confirm-paid {r.id}` if it was paid or `bonus --resend {r.id}` if not. It is "
                "not paid again until then."
            )
        if not lines:
            _say("no bonus to pay")
            return 1 if plan.uncertain else 0
        _say(
            f"total {_usd(plan.total_cents)} (fees included); the study's Prolific spend "
            f"becomes {_usd(plan.total_after_cents)}"
        )
        if args.dry_run:
            _say("dry run: nothing sent, nothing written")
            return 0
        if not _confirm(
            args,
            parser,
            f"Pay {len(lines)} bonus(es) on Prolific, {_usd(plan.total_cents)}?",
            study.id,
        ):
            _say("nothing done")
            return 1
        with _client(args) as client:
            result = bonus.bonus(session, study, client, plan, progress=_say)
        _say(f"paid {len(result.paid)} bonus(es)")
        return 1 if result.uncertain else 0


def _ledger(args: argparse.Namespace, parser: Parser) -> int:
    from server.db import readonly_session
    from server.requester.ledger import ledger_rows, ledger_summary
    from server.requester.prolific.client import PLATFORM
    from server.requester.report import format_ledger, format_summary, ledger_json

    settings, study = study_database(args, parser)
    with readonly_session(settings.database_url) as session:
        rows = ledger_rows(session, study.id, platform=PLATFORM)
        summary = ledger_summary(rows)
    sys.stdout.write(format_ledger(rows))
    if rows:
        _say("")
        sys.stdout.write(format_summary(summary))
    _write_json(args.json, ledger_json(rows, summary), parser)
    return 0
