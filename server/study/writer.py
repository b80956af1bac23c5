"""The keypress writer: group commit of every socket's step rows, fenced by the claim.

One per app process, on a thread of its own. Sockets hand it rows (:meth:`submit`); it
stores everything pending in one transaction every ``write_batch_ms``, as soon as
``write_batch_rows`` rows are pending, or at once for a key that ends a trial. Then it
tells each socket what is durable (:class:`Stored`), and only then does the socket send
its ``ack``. Inside the transaction it locks the rows of the participants concerned and
keeps only the rows of sockets that still hold their participant's claim with the token
they authenticated with (the fencing check): a socket superseded by a newer one in any
process, or whose token a re-join retired, stores nothing more (:class:`Fenced`).

A failed transaction stores nothing and acknowledges nothing: each socket concerned is
marked ``broken`` (its next keys are refused until it is rebuilt) and told
(:class:`Failed`); it rebuilds its state from the database and the client re-sends.
``(episode_id, seq)`` is unique, so a row that is somehow stored already is reported as a
failure of its socket too, never stored twice.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine.interfaces import DBAPICursor

from server.study.models import Episode, Event, Participant, Step, utcnow

if TYPE_CHECKING:
    from server.runtime import Database
    from server.study.game import Conn

Row = dict[str, object]  # column -> value, as the table's types take them

__all__ = ["Failed", "Fenced", "PendingEvent", "PendingStep", "StepWriter", "Stored"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class PendingStep:
    conn: Conn
    epoch: int  # the socket's epoch when the key was applied
    episode_id: str
    seq: int
    row: Row  # the step row, episode_id and client_time_ms included
    ends: Row | None  # if this key ended the episode: outcome and totals
    opens: Episode | None = None  # with it, the next trial's episode to insert


@dataclass(frozen=True, slots=True)
class PendingEvent:
    row: Row  # participant_id, episode_id, kind, payload, client_time_ms


@dataclass(frozen=True, slots=True)
class Stored:
    """``episode_id``'s keys up to ``seq`` are durable (``opened``: and the next trial's
    episode that came with the key that ended it)."""

    episode_id: str
    seq: int
    opened: bool = False


@dataclass(frozen=True, slots=True)
class Failed:
    """Keys of the socket were not stored: rebuild from the database."""

    reason: str


@dataclass(frozen=True, slots=True)
class Fenced:
    """The socket lost its claim (``superseded``) or its token (``retired``)."""

    reason: str


# the columns a trial's last key sets on its episode (with ended_at, the writer's clock)
_END_COLUMNS = (
    "outcome",
    "ended_at",
    "n_steps",
    "n_inputs",
    "user_cost",
    "total_time",
    "n_switches",
    "n_fights",
)

_FLUSH = object()  # wakes the writer to store what is pending at once
_STOP = object()


class StepWriter:
    """Group commit on a thread of its own (start/stop with the app's lifespan)."""

    def __init__(
        self,
        db: Database,
        *,
        batch_ms: float = 5.0,
        batch_rows: int = 256,
        before_commit: Callable[[sa.orm.Session], None] | None = None,
    ) -> None:
        self.db = db
        self.batch_s = batch_ms / 1000.0
        self.batch_rows = batch_rows
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        # a test's fault injection: runs inside each batch's transaction, before commit
        self.before_commit = before_commit
        self.batches = 0
        self.rows = 0
        self.failures = 0
        self.busy_seconds = 0.0  # inside _store: what a saturated writer spends
        self._reported = (time.monotonic(), 0, 0, 0.0)
        # Core statements on the tables (not the ORM's bulk path: a third of the cost)
        insert = postgresql.insert if db.engine.dialect.name == "postgresql" else sqlite.insert
        step = cast(sa.Table, Step.__table__)
        self._insert_steps = (
            insert(step)
            .on_conflict_do_nothing(index_elements=["episode_id", "seq"])
            .returning(step.c.episode_id, step.c.seq)
        )
        dialect = db.engine.dialect
        names = [c.name for c in step.columns if c.name != "id"]
        self._columns = [
            (c.name, c.type.dialect_impl(dialect).bind_processor(dialect))
            for c in step.columns
            if c.name != "id"
        ]
        mark = "%s" if dialect.name == "postgresql" else "?"
        self._insert_sql = (
            f"INSERT INTO step ({', '.join(names)}) VALUES ({', '.join([mark] * len(names))}) "
            "ON CONFLICT (episode_id, seq) DO NOTHING"
        )
        self._insert_events = cast(sa.Table, Event.__table__).insert()
        episode = cast(sa.Table, Episode.__table__)
        self._insert_episode = insert(episode).on_conflict_do_nothing().returning(episode.c.id)
        self._episode_columns = [(c.name, c.key) for c in episode.columns]
        # The fence and the trial ends in the driver's own SQL, like the step rows: through
        # SQLAlchemy's statement cache and bind processing they were a third of the
        # writer's time. The bind processors are the columns' own (datetimes on SQLite).
        self._mark = mark
        people = cast(sa.Table, Participant.__table__)
        self._fence_sql = (
            f"SELECT {people.c.id.name}, {people.c.live_socket.name}, "
            f"{people.c.token_hash.name} FROM {people.name} WHERE {people.c.id.name} IN "
        )
        # the same row lock a hello takes: a claim commits wholly before or after a batch
        self._fence_lock = (
            f" ORDER BY {people.c.id.name} FOR NO KEY UPDATE"
            if dialect.name == "postgresql"
            else ""
        )
        self._end_columns = [
            (name, episode.c[name].type.dialect_impl(dialect).bind_processor(dialect))
            for name in _END_COLUMNS
        ]
        self._end_sql = (
            f"UPDATE {episode.name} SET {', '.join(f'{n} = {mark}' for n in _END_COLUMNS)} "
            f"WHERE id = {mark} AND outcome = 'running'"
        )

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="step-writer", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Store what is pending, then end the thread."""
        if self._thread is None:
            return
        self._queue.put(_STOP)
        self._thread.join(timeout)
        self._thread = None

    def submit(self, item: PendingStep | PendingEvent) -> None:
        """Queue a row (thread-safe, never blocks); a trial's last key is stored at once."""
        self._queue.put(item)
        if isinstance(item, PendingStep) and item.ends is not None:
            self._queue.put(_FLUSH)

    def flush(self) -> None:
        self._queue.put(_FLUSH)

    # --- the thread -------------------------------------------------------------------

    def _run(self) -> None:
        stopping = False
        while not stopping:
            first = self._queue.get()
            if first is _STOP:
                break
            batch: list[PendingStep | PendingEvent] = []
            if isinstance(first, PendingStep | PendingEvent):
                batch.append(first)
            deadline = time.monotonic() + self.batch_s
            while len(batch) < self.batch_rows:
                wait = deadline - time.monotonic()
                try:
                    item = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is _STOP:
                    stopping = True
                    break
                if item is _FLUSH:
                    # store without waiting any longer, but with what is queued already:
                    # under a backlog, breaking here cut every batch at each trial's end
                    deadline = 0.0
                    continue
                assert isinstance(item, PendingStep | PendingEvent)
                batch.append(item)
            if batch:
                started = time.perf_counter()
                self._store(batch)
                self.busy_seconds += time.perf_counter() - started
                self._report()

    def _report(self, every: float = 10.0) -> None:
        """Every ``every`` seconds of activity: batches, rows and busy share, logged."""
        at, batches, rows, busy = self._reported
        now = time.monotonic()
        if now - at < every:
            return
        self._reported = (now, self.batches, self.rows, self.busy_seconds)
        n = self.batches - batches
        logger.info(
            "keypress writer: %d batches, %d rows (%.1f rows a batch), busy %.0f%% of %.0f s",
            n,
            self.rows - rows,
            (self.rows - rows) / max(n, 1),
            100 * (self.busy_seconds - busy) / (now - at),
            now - at,
        )

    def _insert_fast(self, s: sa.orm.Session, rows: list[Row]) -> bool:
        """Insert step rows through the driver's own ``executemany`` (SQLAlchemy's
        per-row work was most of the writer's time); True if every row was new. On a
        conflict the transaction must be rolled back and the slow path tells which."""
        params = [
            tuple(proc(row.get(name)) if proc else row.get(name) for name, proc in self._columns)
            for row in rows
        ]
        with _cursor(s) as cursor:
            cursor.executemany(self._insert_sql, params)
            inserted = cursor.rowcount
        return bool(inserted == len(rows))

    def _end_trials(self, s: sa.orm.Session, ends: list[tuple[str, dict[str, object]]]) -> None:
        """Each ended episode's outcome and totals (``ended_at`` now), if still running."""
        now = utcnow()
        params = []
        for episode_id, values in ends:
            values = values | {"ended_at": now}
            row = [proc(values[n]) if proc else values[n] for n, proc in self._end_columns]
            params.append((*row, episode_id))
        with _cursor(s) as cursor:
            cursor.executemany(self._end_sql, params)

    def _store(self, batch: list[PendingStep | PendingEvent], fast: bool = True) -> None:
        steps = [
            b
            for b in batch
            if isinstance(b, PendingStep) and b.epoch == b.conn.epoch and not b.conn.broken
        ]
        events = [b.row for b in batch if isinstance(b, PendingEvent)]
        conns = {id(p.conn): p.conn for p in steps}
        fenced: dict[int, str] = {}
        try:
            with self.db.write(urgent=True) as s:
                fenced = self._fence(s, list(conns.values()))
                rows = [p.row for p in steps if id(p.conn) not in fenced]
                stored: set[tuple[str, int]] = set()
                if rows and fast:
                    for row in rows:
                        row.setdefault("received_at", utcnow())
                    if not self._insert_fast(s, rows):
                        raise _Slow()
                    stored = {(p.episode_id, p.seq) for p in steps if id(p.conn) not in fenced}
                elif rows:
                    stored = {(e, q) for e, q in s.execute(self._insert_steps, rows)}
                bad = {
                    id(p.conn)
                    for p in steps
                    if id(p.conn) not in fenced and (p.episode_id, p.seq) not in stored
                }
                if bad:
                    raise _Clash(bad)
                ends = [
                    (p.episode_id, p.ends)
                    for p in steps
                    if p.ends is not None and id(p.conn) not in fenced
                ]
                if ends:
                    self._end_trials(s, ends)
                opened = self._open_episodes(
                    s, [p for p in steps if p.opens is not None and id(p.conn) not in fenced]
                )
                if events:
                    s.execute(self._insert_events, events)
                if self.before_commit is not None:
                    self.before_commit(s)
        except _Slow:
            self._store(batch, fast=False)  # rolled back: find the rows stored already
            return
        except _Clash as exc:
            # A row stored already (the socket ran behind the database): rebuild those
            # sockets; store the rest of the batch again without them.
            for key in exc.conns:
                self._fail(conns[key], "a key was stored already")
            rest = [
                b for b in batch if not (isinstance(b, PendingStep) and id(b.conn) in exc.conns)
            ]
            if rest:
                self._store(rest)
            return
        except Exception as exc:
            self.failures += 1
            logger.exception("a batch of %d keys and %d events failed", len(steps), len(events))
            for conn in conns.values():
                self._fail(conn, f"{type(exc).__name__}")
            return
        self.batches += 1
        self.rows += len(steps) - sum(1 for p in steps if id(p.conn) in fenced)
        highest: dict[int, tuple[Conn, str, int]] = {}
        for p in steps:
            if id(p.conn) in fenced:
                continue
            highest[id(p.conn)] = (p.conn, p.episode_id, p.seq)  # in submission order
        signals: list[tuple[Conn, object]] = [
            (conn, Stored(episode_id, seq, opened=key in opened))
            for key, (conn, episode_id, seq) in highest.items()
        ]
        signals += [(conns[key], Fenced(reason)) for key, reason in fenced.items()]
        _tell(signals)

    def _open_episodes(self, s: sa.orm.Session, steps: list[PendingStep]) -> set[int]:
        """Insert the next trials' episodes that came with trial-ending keys; the sockets
        whose episode is now stored. One that exists already (a trial opened by another
        way) is skipped: that socket opens its next trial by a unit of work instead."""
        opened: set[int] = set()
        for p in steps:
            assert p.opens is not None
            row = {
                name: value
                for name, key in self._episode_columns
                if (value := getattr(p.opens, key)) is not None  # the rest: column defaults
            }
            if s.execute(self._insert_episode, row).first() is not None:  # not skipped
                opened.add(id(p.conn))
        return opened

    def _fence(self, s: sa.orm.Session, conns: list[Conn]) -> dict[int, str]:
        """Lock the participants of ``conns`` and say which sockets lost their claim."""
        ids = sorted({c.participant_id for c in conns if c.participant_id is not None})
        if not ids:
            return {}
        sql = f"{self._fence_sql}({', '.join([self._mark] * len(ids))}){self._fence_lock}"
        with _cursor(s) as cursor:
            cursor.execute(sql, ids)
            rows = {pid: (sock, tok) for pid, sock, tok in cursor.fetchall()}
        fenced: dict[int, str] = {}
        for c in conns:
            sock, tok = rows.get(c.participant_id or "", (None, None))
            if tok != c.token_hash:
                fenced[id(c)] = "retired"
            elif sock != c.socket_id:
                fenced[id(c)] = "superseded"
        return fenced

    @staticmethod
    def _fail(conn: Conn, reason: str) -> None:
        conn.broken = True
        conn.post(Failed(reason))


@contextmanager
def _cursor(s: sa.orm.Session) -> Iterator[DBAPICursor]:
    """A cursor of the driver's connection that ``s``'s transaction holds."""
    cursor = s.connection().connection.dbapi_connection.cursor()  # type: ignore[union-attr]
    try:
        yield cursor
    finally:
        cursor.close()


def _tell(signals: list[tuple[Conn, object]]) -> None:
    """Deliver a batch's signals: one callback per event loop for all of its sockets,
    not a wake-up per socket (:meth:`Conn.post`'s). A socket without a loop gets none."""
    by_loop: dict[int, tuple[asyncio.AbstractEventLoop, list[tuple[Conn, object]]]] = {}
    for conn, signal in signals:
        if conn.loop is not None:
            by_loop.setdefault(id(conn.loop), (conn.loop, []))[1].append((conn, signal))
    for loop, items in by_loop.values():
        try:
            loop.call_soon_threadsafe(_deliver, items)
        except RuntimeError:  # the loop is closed: the app is shutting down
            logger.debug("acks of %d sockets not delivered: their loop is closed", len(items))


def _deliver(items: list[tuple[Conn, object]]) -> None:
    for conn, signal in items:
        conn.deliver(signal)


class _Slow(Exception):
    """The fast insert met a row stored already."""


class _Clash(Exception):
    def __init__(self, conns: set[int]) -> None:
        super().__init__("rows stored already")
        self.conns = conns
