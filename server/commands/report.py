"""``assistlab report``: Markdown tables from ``simulate --json`` files."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from server.commands.options import (
    Parser,
)

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "report",
        help="summarise simulate --json files as Markdown tables",
        description="Read JSON files written by `assistlab simulate --json` and print "
        "Markdown: a summary of the last round per run, then each run's learning curve.",
    )
    p.add_argument("files", nargs="+", type=Path, metavar="JSON")
    return p


def run(args: argparse.Namespace, parser: Parser) -> int:
    from server.report import markdown_report, validate_result

    results = []
    for path in args.files:
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            parser.error(f"cannot read {path}: {exc}")
        problem = validate_result(data)
        if problem:
            parser.error(f"{path} is not a file written by `assistlab simulate --json`: {problem}")
        results.append((path, data))
    sys.stdout.write(markdown_report(results))
    return 0
