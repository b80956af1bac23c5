"""``assistlab bots``: headless workers that play the whole study against a running
server on this machine (docs/bots.md)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from server.commands.options import (
    Parser,
    add_timing_options,
    integer,
    positive,
    positive_float,
    timing_from,
)
from server.engine.users import POPULATIONS

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "bots",
        help="headless bot users that play the whole study over HTTP and websockets",
        description="Play the whole flow (preview, join, consent, trials, survey, submit) "
        "as N simulated workers against a running server on this machine, and print a "
        "JSON summary (docs/bots.md).",
    )
    p.add_argument(
        "--url",
        required=True,
        help="the server, e.g. http://127.0.0.1:8000 (loopback addresses only)",
    )
    p.add_argument("--n", type=positive("--n"), default=20, help="bots (default: 20)")
    p.add_argument(
        "--population",
        default="boltzmann",
        help=f"their brains: {', '.join(POPULATIONS)}, or module:Class (default: %(default)s)",
    )
    p.add_argument(
        "--concurrency",
        type=positive("--concurrency"),
        default=10,
        help="bots playing at once (default: 10)",
    )
    p.add_argument(
        "--drop-every",
        type=integer("--drop-every", 0),
        default=0,
        metavar="K",
        help="drop the connection after every K keys and reconnect (default: 0)",
    )
    p.add_argument(
        "--platform",
        choices=("mturk", "bot"),
        default="mturk",
        help="join as MTurk workers (the sandbox submit is checked) or as platform 'bot', "
        "which `assistlab models fit-prior` leaves out (default: %(default)s)",
    )
    p.add_argument("--seed", type=integer("--seed", 0), default=0, help="random seed (default: 0)")
    p.add_argument(
        "--outage-seconds",
        type=positive_float("--outage-seconds"),
        default=30.0,
        metavar="S",
        help="how long each bot retries a server that cannot answer (refused or lost "
        "connections, HTTP 5xx, failed writes) before it gives up (default: 30)",
    )
    p.add_argument(
        "--timeout-seconds",
        type=positive_float("--timeout-seconds"),
        default=None,
        metavar="S",
        help="the wall-clock limit of one bot (default: 120, or 900 for bots in time)",
    )
    add_timing_options(p)
    return p


def run(args: argparse.Namespace, parser: Parser) -> int:
    from server.bots import run_bots

    timing = timing_from(args, parser)
    if timing is not None and args.drop_every:
        parser.error("--drop-every needs untimed bots (no --rtt-ms and no timing option)")
    timeout = args.timeout_seconds or (900.0 if timing is not None else 120.0)
    try:
        summary = run_bots(
            args.url,
            args.n,
            args.population,
            concurrency=args.concurrency,
            drop_every=args.drop_every,
            seed=args.seed,
            platform=args.platform,
            outage_s=args.outage_seconds,
            timeout_s=timeout,
            timing=timing,
        )
    except ValueError as exc:
        parser.error(str(exc).splitlines()[0])
    sys.stdout.write(json.dumps(summary) + "\n")
    return 0 if summary["ok"] else 1
