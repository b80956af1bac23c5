"""``assistlab results``: the live study's user cost per DAgger round and condition
(docs/results-live.md, docs/cli.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from server.commands.options import (
    Parser,
    check_output,
    database_url_option,
    positive_float,
    study_database,
    study_option,
)


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "results",
        help="the live study's results per DAgger round and condition",
        description="Print the live study's user cost, fights, inputs, time and success "
        "per DAgger round and condition, with 95% intervals and (within-subject) the "
        "paired difference to direct (docs/results-live.md).",
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the results as JSON")
    p.add_argument(
        "--include-bots",
        action="store_true",
        help="count participants of platform 'bot' too (default: left out)",
    )
    p.add_argument(
        "--max-rtt-ms",
        type=positive_float("--max-rtt-ms"),
        metavar="R",
        help="leave out the participants whose median round trip (key sent to its step "
        "received, on their page) is above R ms; those with none measured are kept",
    )
    database_url_option(p)
    study_option(p)
    return p


def run(args: argparse.Namespace, parser: Parser) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from server.admin.results import format_results, study_results
    from server.db import readonly_session

    check_output(args.json, "--json", parser)
    settings, study = study_database(args, parser)
    try:
        with readonly_session(settings.database_url) as session:
            results = study_results(
                session, study, include_bots=args.include_bots, max_rtt_ms=args.max_rtt_ms
            )
    except SQLAlchemyError as exc:
        parser.error(f"cannot read the results: {type(exc).__name__}: {str(exc).splitlines()[0]}")
    sys.stdout.write(format_results(results))
    if args.json is not None:
        try:
            args.json.write_text(json.dumps(results, indent=1, allow_nan=False) + "\n")
        except OSError as exc:
            parser.error(f"--json: cannot write {str(args.json)!r}: {exc.strerror or exc}")
        sys.stdout.write(f"wrote {args.json}\n")
    return 0
