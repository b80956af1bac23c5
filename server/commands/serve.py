"""``assistlab serve``: the study server under uvicorn, one process or several
(docs/settings.md, docs/operations.md). The app itself is composed in server/app.py and
server/runtime.py; this command migrates the database, applies the connection limits
and hands every setting to the worker processes."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from server.commands.options import (
    Parser,
    database_url_option,
    integer,
    migrate,
    settings_from,
    study_option,
)

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "serve",
        help="run the study server (SQLite by default; migrations applied at start)",
        description="Run the study server. With no options it uses an embedded SQLite "
        "file and the bundled demo study; DATABASE_URL or --database-url points it at "
        "PostgreSQL. Settings come from the environment (docs/settings.md).",
    )
    p.add_argument("--host", help="address to listen on (default: ASSISTLAB_HOST or 127.0.0.1)")
    p.add_argument("--port", type=integer("--port", 1), help="port (default: 8000)")
    database_url_option(p)
    study_option(p)
    p.add_argument(
        "--workers",
        type=integer("--workers", 1),
        help="app processes (default: 1; more need PostgreSQL)",
    )
    return p


def run(args: argparse.Namespace, parser: Parser) -> int:
    import uvicorn

    from server.app import create_app
    from server.config import PLACEHOLDER_SECRET
    from server.observability import hide_password, prepare_metrics_dir
    from server.study.config import StudyConfigError

    settings = settings_from(
        args,
        parser,
        host=args.host,
        port=args.port,
        database_url=args.database_url,
        study_file=args.study,
        workers=args.workers,
    )
    try:  # the study first: a bad file should not leave a new database behind
        app = create_app(settings)
    except StudyConfigError as exc:
        parser.error(str(exc))
    logging_config = _logging_config(settings.log_format)
    migrate(settings.database_url, parser)
    if settings.secret_key == PLACEHOLDER_SECRET:
        sys.stderr.write(
            f"assistlab: warning: the secret key is the placeholder {PLACEHOLDER_SECRET!r}: "
            "anyone who knows it can forge session tokens; set ASSISTLAB_SECRET_KEY (it is "
            "refused in production)\n"
        )
    sys.stderr.write(
        f"assistlab: study {app.state.runtime.study.id} on {hide_password(settings.database_url)}, "
        f"http://{settings.host}:{settings.port}/\n"
    )
    # Several processes: metrics in files of one directory, so that a scrape of any of
    # them sees all (prometheus-client's multiprocess mode; docs/monitoring.md).
    prepare_metrics_dir(settings.workers)
    # The websocket layer's own frame cap (4x the protocol's, so a frame just above
    # max_frame_bytes still gets the documented too_large error) and no per-message
    # compression: a 15 KB compressed frame must not inflate to 15 MiB in memory.
    websocket_options: dict[str, Any] = {
        "ws_max_size": 4 * settings.max_frame_bytes,
        "ws_per_message_deflate": False,
        **_limits(settings),
    }
    if settings.workers > 1:
        # Several processes import the app themselves: hand them every setting, as this
        # process resolved it (environment and options), through their environment.
        os.environ.update(settings.environ())
        uvicorn.run(
            "server.app:create_app",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=settings.workers,
            # uvicorn's supervisor restarts a worker that does not answer its health
            # check within this; its default (5 s) is shorter than a worker's start-up
            # (importing the app: about 7 s on a loaded 2-core machine), so workers were
            # killed while they started and two took up to 35 s to serve
            timeout_worker_healthcheck=WORKER_HEALTHCHECK_S,
            log_level="info",
            log_config=logging_config,
            **websocket_options,
        )
    else:
        uvicorn.run(
            app,
            host=settings.host,
            port=settings.port,
            log_level="info",
            log_config=logging_config,
            **websocket_options,
        )
    return 0


WORKER_HEALTHCHECK_S = 30


def _limits(settings: Any) -> dict[str, Any]:
    """uvicorn's options for the limits in ``settings`` (docs/settings.md, "Limits"):
    the guarded HTTP protocol (a deadline and a cap for request heads), the keep-alive
    timeout and the concurrency cap; the open-file limit raised to its hard limit so
    that the cap, not the file table, is what a flood of connections meets."""
    import resource

    from server.security import GuardedHttpTools

    GuardedHttpTools.configure(settings.header_timeout_seconds, settings.max_header_bytes)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = hard if hard != resource.RLIM_INFINITY else max(soft, 65536)
    if soft != resource.RLIM_INFINITY and soft < want:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError):
            pass
    if soft != resource.RLIM_INFINITY and settings.limit_concurrency > soft - 64:
        sys.stderr.write(
            f"assistlab: warning: limit_concurrency {settings.limit_concurrency} is above "
            f"the open-file limit {soft} less a margin: raise `ulimit -n`\n"
        )
    return {
        "http": GuardedHttpTools,
        "timeout_keep_alive": settings.keep_alive_seconds,
        "limit_concurrency": settings.limit_concurrency,
        "server_header": False,  # no `server: uvicorn` to tell a scanner what runs here
    }


def _logging_config(log_format: str = "text") -> dict[str, Any]:
    """uvicorn's logging, plus the app's own loggers (``server.*``: the trainer, the
    model watcher) on the same stderr handler, at INFO; as text or JSON, paths without
    their query strings, passwords hidden (server/observability.py)."""
    from server.observability import logging_config

    return logging_config("json" if log_format == "json" else "text")
