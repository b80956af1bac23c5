"""Logs and metrics of an app process (docs/monitoring.md).

- **Logs.** :func:`logging_config` is the ``dictConfig`` that ``assistlab serve`` hands
  to uvicorn (every worker applies it): uvicorn's loggers and the app's own
  (``server.*``), as text (uvicorn's format) or one JSON object a line
  (``log_format``). :class:`AccessFilter` cuts the query string off every path uvicorn
  logs (MTurk's ``?workerId=...&assignmentId=...``) and adds the request's duration,
  which :class:`AccessTiming` (an ASGI middleware) measures; every formatter also
  hides the password of any URL and the secrets :func:`register_secret` was given.
- **Metrics.** Module-level Prometheus metrics in :data:`REGISTRY`, incremented on the
  hot path (a counter and a histogram per key: microseconds). With
  ``PROMETHEUS_MULTIPROC_DIR`` set (``assistlab serve --workers N`` sets it up) every
  process writes its values to files there and :func:`exposition` reads them all, so
  one scrape sees every process.

The health check, which needs the database, is server/health.py: nothing here imports
the app, the runtime or the admin side, so the writer and the game can count their
metrics without them.
"""

from __future__ import annotations

import atexit
import contextvars
import glob
import json
import logging
import os
import re
import time
from collections.abc import Awaitable, Callable, MutableMapping
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    multiprocess,
    values,
)
from sqlalchemy.engine import URL, make_url

if TYPE_CHECKING:
    from fastapi import FastAPI

    from server.config import Settings


__all__ = [
    "ACK_LATENCY",
    "GAME_SOCKETS",
    "KEYS_APPLIED",
    "MODEL_VERSION",
    "MULTIPROC_ENV",
    "REGISTRY",
    "TRAINER_RUNS",
    "WRITER_BATCH_ROWS",
    "WRITER_BATCH_SECONDS",
    "WRITER_FAILURES",
    "WRITER_ROWS",
    "AccessFilter",
    "AccessTiming",
    "JsonFormatter",
    "exposition",
    "hide_password",
    "install",
    "logging_config",
    "observe_acks",
    "prepare_metrics_dir",
    "register_secret",
    "scrub",
]

logger = logging.getLogger(__name__)

# --- secrets out of every log line ------------------------------------------------------

# user:password@ in any URL (postgresql://u:pw@host/db, a DSN in an exception's text)
_URL_CREDENTIALS = re.compile(r"(?P<head>[a-zA-Z][a-zA-Z0-9+.-]*://[^\s:/@\"']+:)[^\s@\"']+@")
_SECRETS: set[str] = set()
MIN_SECRET_LENGTH = 4  # shorter values would blank out ordinary words of every line


def hide_password(url: str | URL) -> str:
    """``url`` with its password shown as ``***`` (SQLAlchemy's own rendering); for a
    string that does not parse, the same done by pattern."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # an unparsable URL is still printed in errors: hide what we can
        return _URL_CREDENTIALS.sub(r"\g<head>***@", str(url))


def register_secret(value: str | None) -> None:
    """Have every log formatter write ``value`` as ``***`` (the database's password,
    the secret key); values shorter than :data:`MIN_SECRET_LENGTH` are left alone."""
    if value and len(value) >= MIN_SECRET_LENGTH:
        _SECRETS.add(value)


def scrub(text: str) -> str:
    """``text`` without URL passwords and registered secrets."""
    if "://" in text:
        text = _URL_CREDENTIALS.sub(r"\g<head>***@", text)
    for secret in _SECRETS:
        if secret in text:
            text = text.replace(secret, "***")
    return text


# --- the access log ---------------------------------------------------------------------

# When the request being answered began (perf_counter), set while its response starts:
# uvicorn logs the access line inside the ``send`` of ``http.response.start``.
_REQUEST_STARTED: contextvars.ContextVar[float | None] = contextvars.ContextVar(
    "assistlab_request_started", default=None
)
_ACCESS_MESSAGE = '%s - "%s %s HTTP/%s" %d'
Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]


class AccessTiming:
    """ASGI middleware: tells :class:`AccessFilter` how long a request took until its
    response started (a streamed export: until its first byte). Websockets pass through
    untouched (their frames are the hot path)."""

    def __init__(self, app: Callable[[Scope, Receive, Send], Awaitable[None]]) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()

        async def timed(message: Message) -> None:
            if message["type"] == "http.response.start":
                token = _REQUEST_STARTED.set(started)
                try:
                    await send(message)
                finally:
                    _REQUEST_STARTED.reset(token)
            else:
                await send(message)

        await self.app(scope, receive, timed)


def _path_only(target: object) -> str:
    return str(target).split("?", 1)[0]


class AccessFilter(logging.Filter):
    """On ``uvicorn.access``: the path without its query string, and the fields of
    the JSON log (method, path, status, duration_ms, client). On ``uvicorn.error``: the
    same cut for its ``"WebSocket /path"`` lines. Never drops a record."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if getattr(record, "assistlab_access", False) or not isinstance(args, tuple):
            return True
        if record.msg == _ACCESS_MESSAGE and len(args) == 5:
            client, method, target, version, status = args
            path = _path_only(target)
            record.args = (client, method, path, version, status)
            started = _REQUEST_STARTED.get()
            record.assistlab_access = True
            record.http_method = method
            record.http_path = path
            record.http_status = status
            record.http_version = version
            record.client = client
            record.duration_ms = (
                round((time.perf_counter() - started) * 1000.0, 3) if started is not None else None
            )
        elif isinstance(record.msg, str) and '"WebSocket %s"' in record.msg and len(args) >= 2:
            record.args = (args[0], _path_only(args[1]), *args[2:])
            record.assistlab_access = True
        return True


def install_log_filters() -> None:
    """The access filter on uvicorn's two loggers, once (kept by later dictConfigs: they
    replace a logger's handlers, not its filters)."""
    for name in ("uvicorn.access", "uvicorn.error"):
        target = logging.getLogger(name)
        if not any(isinstance(f, AccessFilter) for f in target.filters):
            target.addFilter(AccessFilter())


# --- formatters -------------------------------------------------------------------------


def _uvicorn_formatters() -> tuple[type[logging.Formatter], type[logging.Formatter]]:
    from uvicorn.logging import AccessFormatter, DefaultFormatter

    return DefaultFormatter, AccessFormatter


class TextFormatter(logging.Formatter):
    """A plain ``logging.Formatter`` that scrubs what it writes."""

    def __init__(self, fmt: str | None = None, datefmt: str | None = None, **_: Any) -> None:
        super().__init__(fmt=fmt, datefmt=datefmt)

    def format(self, record: logging.LogRecord) -> str:
        return scrub(super().format(record))


def _make_uvicorn_text_formatters() -> tuple[type[logging.Formatter], type[logging.Formatter]]:
    default, access = _uvicorn_formatters()

    class UvicornText(default):  # type: ignore[valid-type,misc]
        def format(self, record: logging.LogRecord) -> str:
            return scrub(super().format(record))

    class UvicornAccess(access):  # type: ignore[valid-type,misc]
        def formatMessage(self, record: logging.LogRecord) -> str:  # noqa: N802
            line = super().formatMessage(record)
            ms = getattr(record, "duration_ms", None)
            return line if ms is None else f"{line} {ms:.1f}ms"

        def format(self, record: logging.LogRecord) -> str:
            return scrub(super().format(record))

    return UvicornText, UvicornAccess


def uvicorn_text_formatter(**kwargs: Any) -> logging.Formatter:
    """uvicorn's ``DefaultFormatter``, scrubbed (a dictConfig ``()`` factory)."""
    return _make_uvicorn_text_formatters()[0](**kwargs)


def uvicorn_access_formatter(**kwargs: Any) -> logging.Formatter:
    """uvicorn's ``AccessFormatter`` plus the duration, scrubbed."""
    return _make_uvicorn_text_formatters()[1](**kwargs)


class JsonFormatter(logging.Formatter):
    """One JSON object a line: ``time`` (UTC, ISO 8601, ms), ``level``, ``logger``,
    ``message``; access lines add ``method``, ``path``, ``status``, ``duration_ms``,
    ``client`` and ``http_version``; ``exc_info`` holds a traceback."""

    def __init__(
        self, fmt: str | None = None, datefmt: str | None = None, **_: Any
    ) -> None:  # uvicorn may pass use_colors: ignored
        super().__init__()

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z"),
            "level": record.levelname,
            "logger": record.name,
            "message": scrub(record.getMessage()),
        }
        if getattr(record, "http_path", None) is not None:
            out["method"] = record.http_method  # type: ignore[attr-defined]
            out["path"] = record.http_path  # type: ignore[attr-defined]
            out["status"] = record.http_status  # type: ignore[attr-defined]
            out["duration_ms"] = getattr(record, "duration_ms", None)
            out["client"] = record.client  # type: ignore[attr-defined]
            out["http_version"] = record.http_version  # type: ignore[attr-defined]
        if record.exc_info:
            out["exc_info"] = scrub(self.formatException(record.exc_info))
        if record.stack_info:
            out["stack_info"] = scrub(self.formatStack(record.stack_info))
        return json.dumps(out, default=str)


LogFormat = Literal["text", "json"]


def logging_config(log_format: LogFormat = "text") -> dict[str, Any]:
    """The ``dictConfig`` of ``assistlab serve`` (handed to uvicorn, applied by every
    worker): uvicorn's loggers, the app's (``server.*``) at INFO and everything else at
    WARNING, on stderr (uvicorn's access lines on stdout, as uvicorn has them), as text
    or JSON; with the access filter on uvicorn's loggers."""
    import copy

    from uvicorn.config import LOGGING_CONFIG

    config: dict[str, Any] = copy.deepcopy(LOGGING_CONFIG)
    here = __name__
    if log_format == "json":
        json_formatter = {"()": f"{here}.JsonFormatter"}
        config["formatters"] = {
            "default": dict(json_formatter),
            "access": dict(json_formatter),
            "app": dict(json_formatter),
        }
    else:
        config["formatters"]["default"]["()"] = f"{here}.uvicorn_text_formatter"
        config["formatters"]["access"]["()"] = f"{here}.uvicorn_access_formatter"
        config["formatters"]["app"] = {
            "()": f"{here}.TextFormatter",
            "fmt": "%(asctime)s %(levelname)s %(name)s: %(message)s",
        }
    config["filters"] = {"access": {"()": f"{here}.AccessFilter"}}
    for name in ("uvicorn.access", "uvicorn.error"):
        config["loggers"].setdefault(name, {})["filters"] = ["access"]
    config["handlers"]["app"] = {
        "formatter": "app",
        "class": "logging.StreamHandler",
        "stream": "ext://sys.stderr",
    }
    config["loggers"]["server"] = {"handlers": ["app"], "level": "INFO", "propagate": False}
    config["root"] = {"handlers": ["app"], "level": "WARNING"}
    return config


def configure_logging(log_format: LogFormat = "text") -> None:
    """Apply :func:`logging_config` in a process uvicorn does not configure
    (``assistlab trainer``)."""
    import logging.config

    logging.config.dictConfig(logging_config(log_format))


# --- metrics ----------------------------------------------------------------------------

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
# Chosen by prometheus-client when it was imported: values in files (the variable was
# set) or in memory.
MULTIPROCESS = values.ValueClass is not values.MutexValue
REGISTRY = CollectorRegistry(auto_describe=True)

KEYS_APPLIED = Counter(
    "assistlab_keys_applied",
    "Keys applied to an episode by this process's game sockets (a key re-sent after a "
    "failed write counts again).",
    registry=REGISTRY,
)
ACK_LATENCY = Histogram(
    "assistlab_ack_latency_seconds",
    "From a key frame's arrival at the server to the sending of the ack that covers it "
    "(the key is stored by then).",
    buckets=(0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1)
    + (0.25, 0.5, 1.0, 2.5, 5.0),
    registry=REGISTRY,
)
GAME_SOCKETS = Gauge(
    "assistlab_game_sockets",
    "Game websockets open now.",
    multiprocess_mode="livesum",
    registry=REGISTRY,
)
WRITER_BATCH_ROWS = Histogram(
    "assistlab_writer_batch_rows",
    "Rows (steps, events, keydowns) per committed transaction of the keypress writer.",
    buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024),
    registry=REGISTRY,
)
WRITER_BATCH_SECONDS = Histogram(
    "assistlab_writer_batch_seconds",
    "Time to store one batch taken from the writer's queue: its transaction (a retry "
    "included) and the wait for SQLite's write lock, failed batches too.",
    buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5),
    registry=REGISTRY,
)
WRITER_ROWS = Counter(
    "assistlab_writer_rows",
    "Rows the keypress writer committed, by table.",
    labelnames=("table",),
    registry=REGISTRY,
)
WRITER_FAILURES = Counter(
    "assistlab_writer_batches_failed",
    "Writer transactions that failed (nothing of them stored or acknowledged).",
    registry=REGISTRY,
)
TRAINER_RUNS = Counter(
    "assistlab_trainer_runs",
    "Runs of the embedded trainer that ended, by outcome (the run's status).",
    labelnames=("outcome",),
    registry=REGISTRY,
)
MODEL_VERSION = Gauge(
    "assistlab_model_version",
    "The model version this process hands to new episodes, by kind (-1: none).",
    labelnames=("kind",),
    multiprocess_mode="liveall",
    registry=REGISTRY,
)
STEP_ROWS = WRITER_ROWS.labels(table="step")
EVENT_ROWS = WRITER_ROWS.labels(table="event")
KEYDOWN_ROWS = WRITER_ROWS.labels(table="keydown")


def observe_acks(arrivals: list[float]) -> None:
    """The acks of keys that arrived at ``arrivals`` (perf_counter) were just sent."""
    now = time.perf_counter()
    observe = ACK_LATENCY.observe
    for at in arrivals:
        observe(now - at)
    arrivals.clear()


def set_model_versions(served: dict[str, int | None]) -> None:
    for kind, version in served.items():
        MODEL_VERSION.labels(kind=kind).set(-1 if version is None else version)


def _pid_of(path: str) -> int | None:
    stem = Path(path).stem  # counter_123, gauge_livesum_123
    tail = stem.rsplit("_", 1)[-1]
    return int(tail) if tail.isdigit() else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _forget_dead_processes(directory: str) -> None:
    """Live gauges (open sockets, model versions) of processes that died without
    saying so (killed): their files go, as ``mark_process_dead`` would have done."""
    for path in glob.glob(os.path.join(directory, "gauge_live*_*.db")):
        pid = _pid_of(path)
        if pid is not None and not _alive(pid):
            multiprocess.mark_process_dead(pid, directory)  # type: ignore[no-untyped-call]


def exposition() -> tuple[bytes, str]:
    """The metrics in Prometheus' text format, and its content type: every process's
    (multiprocess mode) or this one's."""
    directory = os.environ.get(MULTIPROC_ENV)
    if MULTIPROCESS and directory:
        _forget_dead_processes(directory)
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry, path=directory)  # type: ignore[no-untyped-call]
        return generate_latest(registry), CONTENT_TYPE_LATEST
    return generate_latest(REGISTRY), CONTENT_TYPE_LATEST


def prepare_metrics_dir(workers: int) -> str | None:
    """For ``assistlab serve``, before the workers start: the directory of multiprocess
    mode. ``PROMETHEUS_MULTIPROC_DIR`` if set (emptied of other processes' files: a
    previous run's counts must not add up), else with several workers a new temporary
    one (removed at exit); None with one worker and no variable (values in memory)."""
    import shutil
    import tempfile

    directory = os.environ.get(MULTIPROC_ENV)
    if directory:
        Path(directory).mkdir(parents=True, exist_ok=True)
        for path in glob.glob(os.path.join(directory, "*.db")):
            if _pid_of(path) != os.getpid():  # this process's files are open: keep them
                os.remove(path)
        return directory
    if workers <= 1:
        return None
    directory = tempfile.mkdtemp(prefix="assistlab-metrics-")
    os.environ[MULTIPROC_ENV] = directory
    atexit.register(shutil.rmtree, directory, ignore_errors=True)
    return directory


if MULTIPROCESS:  # a process that ends cleanly takes its live gauges with it
    atexit.register(multiprocess.mark_process_dead, os.getpid())


# --- wiring -----------------------------------------------------------------------------


def install(app: FastAPI, settings: Settings) -> None:
    """What one app needs of this module: the access timing, the access filter, the
    database password and secret key out of the logs."""
    from server.config import PLACEHOLDER_SECRET

    app.add_middleware(AccessTiming)
    install_log_filters()
    try:
        register_secret(make_url(settings.database_url).password)
    except Exception:  # the URL was validated; a password-less one has nothing to hide
        pass
    if settings.secret_key != PLACEHOLDER_SECRET:
        register_secret(settings.secret_key)
