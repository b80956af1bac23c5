"""``assistlab trainer``: the live trainer as a process of its own (docs/trainer.md).

For deployments with several app processes (docker-compose runs one trainer and the app
processes with ``ASSISTLAB_TRAINER=off``). ``--once`` fits now and prints the run.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> Any:
    from server.commands.options import database_url_option, study_option

    p = sub.add_parser(
        "trainer",
        help="run the live DAgger trainer on its own (one fit at a time across processes)",
        description="Fit new user models on the study's database when the study file's "
        "[training] says a fit is due (or a researcher asks), and store them as model "
        "versions that every app process picks up within seconds (docs/trainer.md).",
    )
    database_url_option(p)
    study_option(p)
    p.add_argument(
        "--once",
        action="store_true",
        help="fit now (a manual request), print the run as JSON and exit",
    )
    return p


def _run_json(run: Any) -> dict[str, Any]:
    fields = (
        "id",
        "trigger",
        "status",
        "model_version",
        "prior_version",
        "n_steps",
        "n_episodes",
        "fit_seconds",
        "reason",
    )
    return {name: getattr(run, name) for name in fields}


def run(args: argparse.Namespace, parser: Any) -> int:
    from server.commands.options import study_database
    from server.observability import configure_logging, hide_password
    from server.runtime import Runtime

    settings, study = study_database(args, parser)
    configure_logging(settings.log_format)  # the trainer's runs, as `serve` logs them
    with Runtime.opened(settings, study, "trainer") as runtime:
        trainer = runtime.trainer
        assert trainer is not None  # jobs="trainer" makes it
        if args.once:
            result = trainer.run_now(requested_by="cli:trainer --once")
            if result is None:
                parser.error("another trainer holds the lease (a fit is running): try again later")
            assert result is not None
            sys.stdout.write(json.dumps(_run_json(result), indent=2) + "\n")
            return 0 if result.status in ("accepted", "rejected", "skipped") else 1
        done = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: done.set())
        sys.stderr.write(
            f"assistlab trainer: study {study.id} on {hide_password(settings.database_url)}, "
            f"looking every {settings.trainer_poll_seconds:g} s as {trainer.holder}\n"
        )
        trainer.start()
        done.wait()
        return 0
