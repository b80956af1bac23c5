"""What one app process holds while it runs, typed: :class:`Runtime` and :class:`Database`.

``create_app`` builds a Runtime and stores it as ``app.state.runtime``; the lifespan
opens its database and starts its background jobs. Request handlers, the game socket and
the CLI reach the database the same way, through :meth:`Database.write` (one unit of
work: one transaction, committed when the block ends, rolled back on an exception) or
:meth:`Database.read` (a read that never takes SQLite's write lock).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import ConnectionPoolEntry

from server.config import Settings
from server.db import make_engine, session_factory
from server.study.config import StudyConfig

if TYPE_CHECKING:
    from server.study.game import Game
    from server.study.play import EngineCache
    from server.training.hotswap import ActiveModels
    from server.training.trainer import Trainer

__all__ = ["Database", "Runtime", "WriteLock"]


class WriteLock:
    """SQLite's one writer at a time, within the process, with the keypress writer first.

    A plain lock is not fair: under a burst of joins (each a unit of work of a few
    milliseconds, forty request threads queued) the keypress writer, which stores every
    socket's keys at once, waited up to a second for each batch while one request after
    another took the lock. Here an ``urgent`` holder (the writer) waits at most for the
    unit of work holding the lock. Units of work are not starved either: after an urgent
    holder, a waiting unit goes before the next urgent one, so under load they take
    turns (a batch, a unit, a batch...). Waiters are woken one at a time (no thundering
    herd of request threads on each release).
    """

    def __init__(self) -> None:
        self._mutex = threading.Lock()
        self._urgent_turn = threading.Condition(self._mutex)
        self._turn = threading.Condition(self._mutex)
        self._held = False
        self._urgent = 0  # urgent holders waiting
        self._waiting = 0  # other holders waiting
        self._their_turn = False  # an urgent holder just left: a waiting unit goes next

    @contextmanager
    def hold(self, *, urgent: bool = False) -> Iterator[None]:
        with self._mutex:
            if urgent:
                self._urgent += 1
                try:
                    while self._held or self._their_turn:
                        self._urgent_turn.wait()
                finally:
                    self._urgent -= 1
            else:
                self._waiting += 1
                try:
                    while self._held or (self._urgent and not self._their_turn):
                        self._turn.wait()
                finally:
                    self._waiting -= 1
                self._their_turn = False
            self._held = True
        try:
            yield
        finally:
            with self._mutex:
                self._held = False
                self._their_turn = urgent and self._waiting > 0
                if self._urgent and not self._their_turn:
                    self._urgent_turn.notify()
                else:
                    self._turn.notify()


class Database:
    """A database's two engines: one for units of work that write (on SQLite their
    transactions begin IMMEDIATE: writers queue for the lock instead of failing), one for
    reads (DEFERRED on SQLite: a WAL snapshot that never waits for a writer; read-only
    sessions on PostgreSQL)."""

    def __init__(self, url: str, *, synchronous: str = "normal") -> None:
        self.url = url
        self.engine: sa.Engine = make_engine(url, synchronous=synchronous)
        self.read_engine: sa.Engine = make_engine(url, readonly=True)
        self.sessions: sessionmaker[Session] = session_factory(self.engine)
        self.read_sessions: sessionmaker[Session] = session_factory(self.read_engine)
        # SQLite has one writer at a time, and a connection waiting for its lock sleeps
        # in SQLite's busy handler (up to 100 ms a try), so under load a unit of work
        # could lose to the keypress writer for seconds. Writers of this process queue
        # here instead and get the lock as soon as it is free.
        self._write_lock = WriteLock() if self.is_sqlite else None
        # Set by dispose(): from then on a connection is closed as it is given back.
        self._disposed = False
        for engine in (self.engine, self.read_engine):
            # on the engine: the listener moves to the pool each dispose() recreates
            sa.event.listen(engine, "checkin", self._close_once_disposed)

    @property
    def is_sqlite(self) -> bool:
        return self.engine.dialect.name == "sqlite"

    @contextmanager
    def write(self, *, urgent: bool = False) -> Iterator[Session]:
        """One unit of work: committed when the block ends, rolled back if it raises.
        ``urgent`` (the keypress writer's batches): first in the queue for SQLite's lock."""
        with self.write_turn(urgent=urgent), self.sessions.begin() as session:
            yield session

    @contextmanager
    def write_turn(self, *, urgent: bool = False) -> Iterator[None]:
        """The process's turn to write (SQLite; nothing to wait for on PostgreSQL), for
        a writer with a connection of its own (the keypress writer)."""
        if self._write_lock is None:
            yield
            return
        with self._write_lock.hold(urgent=urgent):
            yield

    @contextmanager
    def read(self) -> Iterator[Session]:
        """A read-only session; whatever it did is rolled back when the block ends."""
        with self.read_sessions() as session:
            yield session

    def dispose(self) -> None:
        """Close the pools' connections, and from now on every connection as it is given
        back: one checked out at this moment (a unit of work still running, the thread of
        a background job that outlived its join) or taken afterwards (the pools
        ``Engine.dispose`` recreates: a read of what the app stored, after it stopped).

        ``Engine.dispose`` alone closes only the connections in its pool: the others went
        back to the old pool, or stayed in the new one, open until the garbage collector
        found it (psycopg's "Connection ... was deleted while still open" ResourceWarning,
        in whichever later test that happened to be)."""
        self._disposed = True
        self.engine.dispose()
        self.read_engine.dispose()

    def _close_once_disposed(self, _dbapi_connection: object, entry: ConnectionPoolEntry) -> None:
        if self._disposed:
            entry.close()  # the entry stays in its pool, without a connection


@dataclass
class Runtime:
    """One app process: its settings and study, its database (after start-up), its
    per-process engine objects, the game service and the background jobs."""

    settings: Settings
    study: StudyConfig
    engines: EngineCache
    db: Database | None = None
    game: Game | None = None
    models: ActiveModels | None = None
    trainer: Trainer | None = None
    extras: dict[str, object] = field(default_factory=dict)

    def database(self) -> Database:
        """The open database; RuntimeError before start-up (or after shutdown)."""
        if self.db is None:
            raise RuntimeError("the app has not started: its database is not open")
        return self.db
