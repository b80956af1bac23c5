"""The health check of an app process: is its database there, and does it take writes?

:class:`HealthCheck` runs a read (``SELECT 1``) and a real write (an INSERT into
``study``, rolled back, through the process's write lock on SQLite) and caches the
result for :data:`HEALTH_CACHE_SECONDS`, so a flood of ``/healthz`` costs at most one
write check per that. ``GET /healthz`` itself (server/app.py) answers with
:func:`health_body`; docs/monitoring.md says what each field means.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

import sqlalchemy as sa
from pydantic import BaseModel

from server.db import Database
from server.observability import hide_password, scrub
from server.study.models.base import utcnow
from server.study.models.study import Study

__all__ = ["CheckResult", "Health", "HealthCheck", "HealthResult", "health_body"]

logger = logging.getLogger(__name__)

HEALTH_CACHE_SECONDS = 2.0  # a flood of /healthz is at most one write check per this
HEALTH_STALE_SECONDS = 10.0  # a check running this long (a database that hangs): unavailable
HEALTH_FIRST_WAIT_SECONDS = 5.0


@dataclass
class CheckResult:
    ok: bool
    ms: float
    error: str | None = None
    lock_wait_ms: float | None = None  # SQLite: waiting for the process's write lock
    lock_held_ms: float | None = None  # SQLite: holding it (the INSERT and the rollback)


@dataclass
class HealthResult:
    at: float  # monotonic
    checked_at: datetime
    read: CheckResult
    write: CheckResult
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.read.ok and self.write.ok


def _error(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return scrub(f"{type(exc).__name__}: {text[0] if text else ''}")[:300]


class HealthCheck:
    """The database checks of one process, cached: at most one run at a time, and at
    most one every :data:`HEALTH_CACHE_SECONDS`; requests meanwhile get the last result
    (unavailable once it is older than :data:`HEALTH_STALE_SECONDS`)."""

    def __init__(self, cache_seconds: float = HEALTH_CACHE_SECONDS) -> None:
        self.cache_seconds = cache_seconds
        self._lock = threading.Lock()
        self._result: HealthResult | None = None
        self.runs = 0

    def invalidate(self) -> None:
        self._result = None

    def result(self, db: Database | None, *, playing: bool) -> HealthResult:
        """The last result, or a new one: ``db`` is the process's open database (None:
        not open), ``playing`` whether the process started the game (it did not when
        the database was not migrated at start-up)."""
        last = self._result
        if last is not None and time.monotonic() - last.at < self.cache_seconds:
            return last
        if last is None:
            got = self._lock.acquire(timeout=HEALTH_FIRST_WAIT_SECONDS)
        else:
            got = self._lock.acquire(blocking=False)
        if not got:  # another request is running the check
            age = time.monotonic() - last.at if last is not None else None
            if last is not None and age is not None and age < HEALTH_STALE_SECONDS:
                return last
            why = "the database check has not finished" + (
                f" in {age:.0f} s" if age is not None else ""
            )
            stuck = CheckResult(False, 0.0, why)
            return HealthResult(time.monotonic(), datetime.now(UTC), stuck, stuck)
        try:
            last = self._result
            if last is not None and time.monotonic() - last.at < self.cache_seconds:
                return last
            result = self._run(db, playing)
            if not result.ok and (self._result is None or self._result.ok):
                logger.warning(
                    "health check: unavailable (read: %s; write: %s)",
                    result.read.error or "ok",
                    result.write.error or "ok",
                )
            self._result = result
            self.runs += 1
            return result
        finally:
            self._lock.release()

    def _run(self, db: Database | None, playing: bool) -> HealthResult:
        now = datetime.now(UTC)
        if db is None:
            gone = CheckResult(False, 0.0, "the database is not open")
            return HealthResult(time.monotonic(), now, gone, gone)
        read = _read_check(db.read_engine)
        write = _write_check(db)
        if not playing and write.ok:
            # migrations missing at start-up: the study cannot be played
            write = CheckResult(False, write.ms, "the app did not start the game (migrated?)")
        return HealthResult(time.monotonic(), now, read, write)


def _read_check(engine: sa.Engine) -> CheckResult:
    t0 = time.perf_counter()
    try:
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
    except Exception as exc:
        return CheckResult(False, (time.perf_counter() - t0) * 1000.0, _error(exc))
    return CheckResult(True, (time.perf_counter() - t0) * 1000.0)


def _write_check(db: Database) -> CheckResult:
    """A real write: a row of ``study`` (no foreign keys, no sequence, a random key)
    inserted and rolled back, through the app's write engine and, on SQLite, its write
    lock (not urgent: the keypress writer goes first)."""
    table = Study.__table__
    row = {
        "id": f"_healthz_{secrets.token_hex(8)}",
        "name": "health check (rolled back)",
        "config": {},
        "created_at": utcnow(),
    }
    t0 = t1 = time.perf_counter()
    held = None
    sqlite = db.is_sqlite
    try:
        with db.write_turn():
            t1 = time.perf_counter()
            try:
                with db.engine.connect() as conn:
                    transaction = conn.begin()
                    try:
                        conn.execute(sa.insert(table), row)  # type: ignore[arg-type]
                    finally:
                        transaction.rollback()
            finally:
                held = (time.perf_counter() - t1) * 1000.0
        error: str | None = None
    except Exception as exc:
        error = _error(exc)
    return CheckResult(
        error is None,
        (time.perf_counter() - t0) * 1000.0,
        error,
        lock_wait_ms=(t1 - t0) * 1000.0 if sqlite else None,
        lock_held_ms=held if sqlite else None,
    )


class Health(BaseModel):
    """``/healthz``: ``status`` alone without credentials; the rest with an admin
    credential (docs/monitoring.md)."""

    status: Literal["ok", "unavailable"]
    study: str | None = None
    version: str | None = None
    # backend, url (password hidden), checks: read and write with their timing
    database: dict[str, Any] | None = None
    # The model versions this process hands to new episodes (server/training/hotswap.py);
    # null before its first look at the database.
    models: dict[str, int | None] | None = None


def _check_json(check: CheckResult) -> dict[str, Any]:
    out: dict[str, Any] = {"ok": check.ok, "ms": round(check.ms, 3), "error": check.error}
    if check.lock_wait_ms is not None:
        out["lock_wait_ms"] = round(check.lock_wait_ms, 3)
    if check.lock_held_ms is not None:
        out["lock_held_ms"] = round(check.lock_held_ms, 3)
    return out


def health_body(
    result: HealthResult,
    *,
    study_id: str,
    version: str,
    db: Database | None,
    database_url: str,
    models: dict[str, int | None] | None,
) -> Health:
    """``/healthz``'s answer to an admin: the study, the version, the database (its URL
    without the password, each check's result and timing) and the served models."""
    status: Literal["ok", "unavailable"] = "ok" if result.ok else "unavailable"
    return Health(
        status=status,
        study=study_id,
        version=version,
        database={
            "backend": db.engine.dialect.name if db is not None else None,
            "url": hide_password(database_url),
            "checked_at": result.checked_at.isoformat(timespec="milliseconds"),
            "age_seconds": round(max(0.0, time.monotonic() - result.at), 3),
            "read": _check_json(result.read),
            "write": _check_json(result.write),
        },
        models=models,
    )
