"""``assistlab export``: every exported table of the study, its codebook and a manifest,
written to a directory (docs/export.md, docs/cli.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from server.commands.options import (
    Parser,
    ProgressBar,
    database_url_option,
    positive_float,
    study_database,
    study_option,
)

TOKEN_ENV = "ASSISTLAB_ADMIN_TOKEN"


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "export",
        help="write the study's tables, codebook and manifest to a directory",
        description="Export every table of the study (one file each, CSV, JSONL or "
        "Parquet), the codebook and manifest.json to DIR, from one consistent snapshot "
        "that never blocks the running game. Worker ids are pseudonymised unless "
        "--raw-worker-ids (docs/export.md).",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="the directory")
    p.add_argument(
        "--format",
        choices=("csv", "jsonl", "parquet"),
        default="csv",
        help="file format (default: %(default)s; parquet needs pyarrow)",
    )
    p.add_argument(
        "--raw-worker-ids",
        action="store_true",
        help="export the platform's raw worker, assignment, HIT and session ids "
        "(needs --token naming a write-scope API token)",
    )
    p.add_argument(
        "--token",
        metavar="TOKEN",
        help=f"a write-scope API token for --raw-worker-ids (default: {TOKEN_ENV})",
    )
    p.add_argument(
        "--max-rtt-ms",
        type=positive_float("--max-rtt-ms"),
        metavar="R",
        help="leave out the participants whose median round trip (key sent to its step "
        "received, on their page) is above R ms, with all their rows; those with none "
        "measured are kept (docs/export.md)",
    )
    p.add_argument("--force", action="store_true", help="write into a non-empty DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    database_url_option(p)
    study_option(p)
    return p


def _check_out(out: Path, force: bool, parser: Parser) -> None:
    if out.exists() and not out.is_dir():
        parser.error(f"--out {str(out)!r} is a file; give a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        parser.error(
            f"--out {str(out)!r} is not empty: give a new or empty directory, or --force "
            "to overwrite the export's files in it"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        parser.error(f"--out: cannot create {str(out)!r}: {exc.strerror or exc}")


def _check_write_token(url: str, token: str | None, parser: Parser) -> str:
    """The label of the write-scope API token ``token``, else exit 2 with one line."""
    from server.admin.tokens import TokenRefused, principal_from_bearer
    from server.db import Database

    if not token:
        parser.error(
            f"--raw-worker-ids needs a write-scope API token: --token TOKEN or {TOKEN_ENV} "
            "(assistlab admin create-token)"
        )
    db = Database(url)
    try:
        with db.write() as session:  # records the token's use
            principal = principal_from_bearer(session, f"Bearer {token}")
    except TokenRefused as exc:
        parser.error(f"--raw-worker-ids: {exc}")
    finally:
        db.dispose()
    if principal is None:  # not reached: a non-empty header gives a principal or raises
        parser.error("--raw-worker-ids: the token was not accepted")
    if not principal.can_write:
        parser.error(
            f"--raw-worker-ids: {principal.label} has scope read; raw ids need a write-scope token"
        )
    return principal.label


def run(args: argparse.Namespace, parser: Parser) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from server.admin.export_files import write_export
    from server.admin.timing import left_out_text
    from server.config import PLACEHOLDER_SECRET
    from server.db import make_engine

    if args.format == "parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            parser.error(
                "--format parquet needs pyarrow: pip install 'assistlab[parquet]' "
                "(or use --format csv or jsonl)"
            )
    settings, study = study_database(args, parser)
    secret_key: str | None = settings.secret_key
    if args.raw_worker_ids:
        configured = settings.admin_token.get_secret_value() if settings.admin_token else None
        label = _check_write_token(settings.database_url, args.token or configured, parser)
        sys.stderr.write(f"assistlab export: raw worker ids, authorised by {label}\n")
        secret_key = None
    elif settings.secret_key == PLACEHOLDER_SECRET:
        sys.stderr.write(
            "assistlab export: warning: ASSISTLAB_SECRET_KEY is the placeholder, so the "
            "pseudonyms can be reversed by hashing guessed ids; export with the server's key\n"
        )
    _check_out(args.out, args.force, parser)
    engine = make_engine(settings.database_url, readonly=True)
    progress = None if args.no_progress else ProgressBar()
    try:
        manifest = write_export(
            engine,
            args.out,
            study,
            fmt=args.format,
            secret_key=secret_key,
            progress=progress,
            max_rtt_ms=args.max_rtt_ms,
        )
    except (SQLAlchemyError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        parser.error(f"export failed: {type(exc).__name__}: {first}")
    finally:
        engine.dispose()
    tables = [f for f in manifest["files"] if f["table"] is not None]
    rows = sum(f["rows"] for f in tables)
    sys.stdout.write(
        f"exported {len(tables)} tables ({rows} rows, {args.format}) of study {study.id} "
        f"to {args.out}; manifest {args.out / 'manifest.json'}\n"
    )
    if manifest["left_out"] is not None:
        sys.stdout.write(left_out_text(manifest["left_out"]) + "\n")
    return 0
