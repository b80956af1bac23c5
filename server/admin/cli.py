"""`assistlab admin`: API tokens and console accounts (docs/cli.md, docs/api.md).

    assistlab admin create-token --name NAME --scope read|write
    assistlab admin list-tokens | revoke-token ID
    assistlab admin create-user USERNAME [--scope read|write] [--password-stdin]
    assistlab admin list-users | disable-user USERNAME
    assistlab admin recovery-code --worker ID --assignment ID [--study ID]

Each works on an existing database migrated to head (``--database-url``); every error
is one line and exit status 2.
"""

from __future__ import annotations

import argparse
import getpass
import sys
from collections.abc import Callable, Sequence
from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from server.commands.options import database_url_option, positive, require_migrated, settings_from

__all__ = ["add_parser", "run"]

Handler = Callable[[Session, argparse.Namespace, argparse.ArgumentParser], None]


def add_parser(sub: Any) -> argparse.ArgumentParser:
    admin: argparse.ArgumentParser = sub.add_parser(
        "admin",
        help="API tokens and console accounts of the researchers",
        description="Create, list and revoke the admin API's bearer tokens, and create, "
        "list and disable the console's researcher accounts (docs/api.md).",
    )
    actions = admin.add_subparsers(
        dest="admin_action", metavar="ACTION", parser_class=type(admin), required=True
    )

    def action(name: str, handler: Handler, help: str) -> argparse.ArgumentParser:
        description = help[0].upper() + help[1:] + "."
        p: argparse.ArgumentParser = actions.add_parser(name, help=help, description=description)
        database_url_option(p)
        p.set_defaults(admin_handler=handler, admin_parser=p)
        return p

    token = action("create-token", _create_token, "make an API token and print it once")
    token.add_argument("--name", required=True, help="what the token is for (1 to 100 chars)")
    token.add_argument(
        "--scope",
        required=True,
        choices=("read", "write"),
        help="read: the read routes; write: every route (POST /admin/api/train, ...)",
    )
    action("list-tokens", _list_tokens, "list every API token (never the tokens themselves)")
    revoke = action("revoke-token", _revoke_token, "revoke an API token: it stops working")
    revoke.add_argument("token_id", type=positive("ID"), metavar="ID", help="from list-tokens")
    user = action("create-user", _create_user, "make a researcher account of the console")
    user.add_argument("username", metavar="USERNAME")
    user.add_argument(
        "--scope", choices=("read", "write"), default="write", help="default: %(default)s"
    )
    user.add_argument(
        "--password-stdin",
        action="store_true",
        help="read the password from the first line of stdin instead of prompting",
    )
    action("list-users", _list_users, "list the researcher accounts")
    disable = action("disable-user", _disable_user, "disable a researcher account")
    disable.add_argument("username", metavar="USERNAME")
    recovery = action(
        "recovery-code",
        _recovery_code,
        "print a new resume key for a worker who changed browsers (docs/participants.md)",
    )
    recovery.add_argument("--worker", required=True, help="the worker id (as on the platform)")
    recovery.add_argument("--assignment", required=True, help="the assignment (or session) id")
    recovery.add_argument("--study", help="the study id (needed if the attempt is in several)")
    return admin


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from server.db import Database

    own: argparse.ArgumentParser = args.admin_parser
    url = settings_from(args, own, database_url=args.database_url).database_url
    require_migrated(url, own)
    db = Database(url)
    try:
        with db.write() as session:  # the app's unit of work
            args.admin_handler(session, args, own)
    except SQLAlchemyError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        from server.observability import hide_password, scrub

        own.error(f"database error on {hide_password(url)}: {type(exc).__name__}: {scrub(first)}")
    finally:
        db.dispose()
    return 0


def _when(value: datetime | None) -> str:
    return "-" if value is None else value.strftime("%Y-%m-%dT%H:%M:%SZ")


def _print_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    cells = [list(headers)] + [[str(c) for c in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    for row in cells:
        sys.stdout.write("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
        sys.stdout.write("\n")


def _create_token(session: Session, args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    from server.admin.tokens import create_token

    try:
        row, token = create_token(session, args.name, args.scope)
    except ValueError as exc:
        p.error(str(exc))
    sys.stdout.write(token + "\n")
    sys.stderr.write(
        f"API token {row.id} {row.name!r} (scope {row.scope}): store it now, it is shown "
        "only this once (the database keeps its SHA-256, not the token)\n"
    )


def _list_tokens(session: Session, args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    from server.admin.tokens import list_tokens

    rows = [
        (t.id, t.name, t.scope, t.prefix, _when(t.created_at), _when(t.last_used_at),
         _when(t.revoked_at))
        for t in list_tokens(session)
    ]  # fmt: skip
    _print_table(("id", "name", "scope", "prefix", "created", "last used", "revoked"), rows)


def _revoke_token(session: Session, args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    from server.admin.tokens import revoke_token

    try:
        row = revoke_token(session, args.token_id)
    except LookupError as exc:
        p.error(f"{exc}: see `assistlab admin list-tokens`")
    sys.stdout.write(f"API token {row.id} {row.name!r} revoked at {_when(row.revoked_at)}\n")


def _read_password(args: argparse.Namespace, p: argparse.ArgumentParser) -> str:
    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
        if not password:
            p.error("--password-stdin: no password on the first line of stdin")
        return password
    if not sys.stdin.isatty():
        p.error("no terminal to ask for the password on: pipe it in with --password-stdin")
    try:
        password = getpass.getpass(f"password for {args.username}: ")
        again = getpass.getpass("the same password again: ")
    except (EOFError, KeyboardInterrupt):
        p.error("no password given: nothing was created")
    if again != password:
        p.error("the two passwords differ: nothing was created")
    return password


def _create_user(session: Session, args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    from server.admin.users import create_user

    password = _read_password(args, p)
    try:
        user = create_user(session, args.username, password, scope=args.scope)
    except ValueError as exc:
        p.error(str(exc))
    sys.stdout.write(f"researcher {user.username!r} created (scope {user.scope})\n")


def _list_users(session: Session, args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    from server.admin.users import list_users

    rows = [
        (u.id, u.username, u.scope, _when(u.created_at), _when(u.last_login_at),
         _when(u.disabled_at))
        for u in list_users(session)
    ]  # fmt: skip
    _print_table(("id", "username", "scope", "created", "last login", "disabled"), rows)


def _disable_user(session: Session, args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    from server.admin.users import disable_user

    try:
        user = disable_user(session, args.username)
    except LookupError as exc:
        p.error(f"{exc}: see `assistlab admin list-users`")
    sys.stdout.write(f"researcher {user.username!r} disabled at {_when(user.disabled_at)}\n")


def _recovery_code(session: Session, args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    import sqlalchemy as sa

    from server.study import identity
    from server.study.models.study import Participant
    from server.study.repository import ENDED_EARLY

    def spellings(value: str) -> set[str]:
        v = value.strip()
        return {v, v.upper(), v.lower()}

    query = sa.select(Participant).where(
        Participant.worker_id.in_(spellings(args.worker)),
        Participant.assignment_id.in_(spellings(args.assignment)),
    )
    if args.study:
        query = query.where(Participant.study_id == args.study)
    found = []
    for row in session.scalars(query):
        try:
            same = (
                identity.normalise(row.platform, "worker id", args.worker) == row.worker_id
                and identity.normalise(row.platform, "assignment id", args.assignment)
                == row.assignment_id
            )
        except identity.IdError as exc:
            p.error(str(exc))
        if same:
            found.append(row)
    if not found:
        p.error(
            f"no participant with worker {args.worker!r} and assignment {args.assignment!r}"
            + (f" in study {args.study!r}" if args.study else "")
        )
    if len(found) > 1:
        studies = ", ".join(sorted(r.study_id for r in found))
        p.error(f"that attempt is in several studies ({studies}): say which with --study")
    participant = found[0]
    if participant.status in ENDED_EARLY:
        p.error(f"participant {participant.id} has left the study ({participant.status})")
    key = identity.new_resume_key()
    participant.resume_hash = identity.key_hash(key)
    sys.stdout.write(key + "\n")
    sys.stderr.write(
        f"recovery code for participant {participant.id} of study {participant.study_id!r}"
        f" ({participant.status}): send it to the worker, who enters it on the page; "
        "earlier keys no longer work\n"
    )
