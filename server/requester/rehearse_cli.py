"""``assistlab rehearse``: play a study through with bots on a real server and a fresh
database, then print its results per round, the expected wall time and the cost
(docs/rehearse.md, docs/cli.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from server.commands.options import (
    Parser,
    check_output,
    integer,
    positive,
    positive_float,
    study_option,
)
from server.engine.users import POPULATIONS
from server.requester.rehearse_options import (
    DEFAULT_BOTS_AT_ONCE,
    DEFAULT_OVERHEAD_MINUTES,
    DEFAULT_SECONDS_PER_KEY,
    DEFAULT_TIMEOUT_MINUTES,
    DEFAULT_TRAINER_POLL_SECONDS,
)


def _non_negative_float(name: str) -> Any:
    """An argparse type: a finite number >= 0."""

    def conv(v: str) -> float:
        try:
            x = float(v)
        except ValueError:
            x = float("nan")
        if not 0 <= x < float("inf"):
            raise argparse.ArgumentTypeError(f"{name} must be a number >= 0, got {v!r}")
        return x

    return conv


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "rehearse",
        help="play the study through with bots on a fresh database: results, time, cost",
        description="Start a real server on a fresh database with the trainer, play N bot "
        "participants of a population through the real protocol, and print the study's "
        "results per round and condition, the expected wall time of the real study and "
        "its cost on MTurk and Prolific (docs/rehearse.md).",
    )
    study_option(p)
    p.add_argument(
        "--participants",
        type=positive("--participants"),
        required=True,
        metavar="N",
        help="bot participants to play (and the study size the time and cost are for)",
    )
    p.add_argument(
        "--population",
        required=True,
        metavar="P",
        help=f"the bots' brains: {', '.join(POPULATIONS)}, or module:Class",
    )
    p.add_argument(
        "--bots-at-once",
        type=positive("--bots-at-once"),
        default=DEFAULT_BOTS_AT_ONCE,
        metavar="K",
        help="bots playing at once on this machine (default: %(default)s)",
    )
    p.add_argument(
        "--seed", type=integer("--seed", 0), default=0, help="the bots' seed (default: 0)"
    )
    p.add_argument(
        "--concurrency",
        type=positive("--concurrency"),
        metavar="C",
        help="participants playing at once in the real study, for the wall time "
        "(default: the study's [mturk] assignments)",
    )
    p.add_argument(
        "--seconds-per-key",
        type=positive_float("--seconds-per-key"),
        default=DEFAULT_SECONDS_PER_KEY,
        metavar="S",
        help="a person's time per key, for the wall time (default: %(default)s)",
    )
    p.add_argument(
        "--overhead-minutes",
        type=_non_negative_float("--overhead-minutes"),
        default=DEFAULT_OVERHEAD_MINUTES,
        metavar="M",
        help="a person's minutes outside the trials: consent, instructions, survey "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--platform",
        choices=("mturk", "prolific", "both"),
        default="both",
        help="the platform(s) to cost the study on (default: %(default)s)",
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the report as JSON")
    p.add_argument(
        "--database-url",
        metavar="URL",
        help="an empty database to rehearse in, e.g. PostgreSQL (default: a fresh SQLite "
        "file in a temporary directory; DATABASE_URL is never used)",
    )
    p.add_argument(
        "--keep-database",
        type=Path,
        metavar="PATH",
        help="make the fresh SQLite database at PATH (a new file) and keep it",
    )
    p.add_argument(
        "--timeout-minutes",
        type=positive_float("--timeout-minutes"),
        default=DEFAULT_TIMEOUT_MINUTES,
        metavar="M",
        help="the longest the whole run may take (default: %(default)s)",
    )
    p.add_argument(
        "--trainer-poll-seconds",
        type=positive_float("--trainer-poll-seconds"),
        default=DEFAULT_TRAINER_POLL_SECONDS,
        metavar="S",
        help="how often the rehearsal's trainer and model watcher look (default: %(default)s)",
    )
    return p


def run(args: argparse.Namespace, parser: Parser) -> int:
    from server.commands.simulate import dry_run
    from server.engine.maps import load_map
    from server.engine.users import resolve_population
    from server.engine.world import World
    from server.requester.rehearse import RehearsalError, rehearse
    from server.requester.rehearse_options import PLATFORMS, RehearsalOptions
    from server.requester.rehearse_report import format_rehearsal
    from server.study.config import StudyConfigError, demo_study, load_study

    check_output(args.json, "--json", parser)
    keep = args.keep_database
    if keep is not None:
        if args.database_url is not None:
            parser.error(
                "--keep-database names the SQLite file a rehearsal makes; a --database-url "
                "database is kept anyway: give one of them"
            )
        if keep.exists():
            parser.error(f"--keep-database: {str(keep)!r} exists; give a new file name")
        parent = keep.parent if str(keep.parent) else Path(".")
        if not parent.is_dir():
            parser.error(f"--keep-database: directory {str(parent)!r} does not exist")
    try:
        study = demo_study() if args.study is None else load_study(args.study)
    except StudyConfigError as exc:
        parser.error(str(exc))
    try:
        cls = resolve_population(args.population)
    except ValueError as exc:
        parser.error(str(exc).splitlines()[0])
    dry_run(cls, {}, World(load_map(study.maps[0])), parser, args.population)
    platforms = PLATFORMS if args.platform == "both" else (args.platform,)
    options = RehearsalOptions(
        participants=args.participants,
        population=args.population,
        bots_at_once=args.bots_at_once,
        seed=args.seed,
        concurrency=args.concurrency,
        seconds_per_key=args.seconds_per_key,
        overhead_minutes=args.overhead_minutes,
        platforms=platforms,
        database_url=args.database_url,
        keep_database=keep,
        timeout_s=args.timeout_minutes * 60,
        trainer_poll_s=args.trainer_poll_seconds,
    )

    def say(line: str) -> None:
        sys.stderr.write(f"rehearse: {line}\n")
        sys.stderr.flush()

    try:
        report = rehearse(study, options, say=say)
    except RehearsalError as exc:
        sys.stderr.write(f"{parser.prog}: error: {exc}\n")
        return exc.code
    sys.stdout.write(format_rehearsal(report))
    if args.json is not None:
        try:
            text = json.dumps(report, indent=1, allow_nan=False)
        except ValueError as exc:  # a NaN: a bug, but still one line
            parser.error(f"--json: the report is not valid JSON: {exc}")
        try:
            args.json.write_text(text + "\n")
        except OSError as exc:
            parser.error(f"--json: cannot write {str(args.json)!r}: {exc.strerror or exc}")
        sys.stdout.write(f"wrote {args.json}\n")
    return 0
