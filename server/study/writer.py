"""The keypress writer: group commit of every socket's step rows, fenced by the claim.

One per app process, on a thread of its own with a database connection of its own.
Sockets hand it rows (:meth:`submit`); it stores everything pending in one transaction
every ``write_batch_ms``, or as soon as ``write_batch_rows`` rows are pending. Then it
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

Why one module: the batch's transaction is one unit (the fence, the step rows, the
episodes ended and opened, the events, the input log and the displays it tells, in that
order, so that an update finds the row it updates), and splitting its statements from
the thread that runs them would spread one commit over files.
"""

from __future__ import annotations

import asyncio
import logging
import operator
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from typing import cast

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine.interfaces import DBAPICursor

from server.db import Database
from server.observability import (
    EVENT_ROWS,
    KEYDOWN_ROWS,
    STEP_ROWS,
    WRITER_BATCH_ROWS,
    WRITER_BATCH_SECONDS,
    WRITER_FAILURES,
)
from server.study.conn import Conn
from server.study.models.base import utcnow
from server.study.models.study import Episode, Event, Keydown, Participant, Step

Row = dict[str, object]  # column -> value, as the table's types take them

__all__ = [
    "Failed",
    "Fenced",
    "LogStored",
    "PendingEvent",
    "PendingKeydowns",
    "PendingStep",
    "StepWriter",
    "Stored",
]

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
class PendingKeydowns:
    """Keydowns ``first`` to ``last`` of an episode's input log, from ``conn``'s page."""

    conn: Conn
    episode_id: str
    first: int
    last: int
    rows: list[Row]  # episode_id, n, key, repeat, outcome, reason, client_time_ms, seen
    # the frame's ``shown``: (seq, client_ms, rtt_ms) of the episode's last step
    shown: tuple[int, float, float | None] | None = None
    # its ``drawn``: the same of steps whose next key went before they were drawn
    drawn: tuple[tuple[int, float, float | None], ...] = ()


#: step columns no key's row is inserted with: an input log's ``drawn`` fills them
_LATE_COLUMNS = ("prev_shown_late_ms", "prev_rtt_late_ms")


@dataclass(frozen=True, slots=True)
class LogStored:
    """Keydowns ``first`` to ``last`` of ``episode_id`` are durable."""

    episode_id: str
    first: int
    last: int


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


class StepWriter:
    """Group commit on a thread of its own (start/stop with the app's lifespan)."""

    def __init__(
        self,
        db: Database,
        *,
        batch_ms: float = 5.0,
        batch_rows: int = 256,
        before_commit: Callable[[sa.Connection], None] | None = None,
    ) -> None:
        self.db = db
        self._init_batching(batch_ms, batch_rows)
        # a test's fault injection: runs inside each batch's transaction, before commit
        self.before_commit = before_commit
        # Core statements on the tables (not the ORM's bulk path: a third of the cost)
        insert = postgresql.insert if db.engine.dialect.name == "postgresql" else sqlite.insert
        step = cast(sa.Table, Step.__table__)
        self._insert_steps = (
            insert(step)
            .on_conflict_do_nothing(index_elements=["episode_id", "seq"])
            .returning(step.c.episode_id, step.c.seq)
        )
        dialect = db.engine.dialect
        # (the display a key could not carry comes later, by an UPDATE: _store_shown)
        names = [c.name for c in step.columns if c.name not in ("id", *_LATE_COLUMNS)]
        # A row's values in the insert's column order, at C speed; the columns whose
        # values the driver cannot take as they are (JSON; datetimes) through their own
        # bind processors, by position. ``received_at`` is the batch's: processed once.
        self._values = operator.itemgetter(*names)
        processors = {
            c.name: proc
            for c in step.columns
            if c.name in names
            and (proc := c.type.dialect_impl(dialect).bind_processor(dialect)) is not None
        }
        self._stamp = (names.index("received_at"), processors.pop("received_at", None))
        self._processors = [(names.index(name), proc) for name, proc in processors.items()]
        mark = "%s" if dialect.name == "postgresql" else "?"
        self._insert_sql = (
            f"INSERT INTO step ({', '.join(names)}) VALUES ({', '.join([mark] * len(names))}) "
            "ON CONFLICT (episode_id, seq) DO NOTHING"
        )
        self._insert_events = cast(sa.Table, Event.__table__).insert()
        # The input log's rows, through the driver's executemany like the steps'; a
        # keydown sent again (after a reconnect or a reload) is stored once
        keydown = cast(sa.Table, Keydown.__table__)
        kd_names = [c.name for c in keydown.columns if c.name != "id"]
        self._kd_values = operator.itemgetter(*kd_names)
        self._kd_stamp = kd_names.index("received_at")
        self._kd_stamp_proc = keydown.c.received_at.type.dialect_impl(dialect).bind_processor(
            dialect
        )
        self._kd_sql = (
            f"INSERT INTO keydown ({', '.join(kd_names)}) "
            f"VALUES ({', '.join([mark] * len(kd_names))}) ON CONFLICT (episode_id, n) DO NOTHING"
        )
        episode = cast(sa.Table, Episode.__table__)
        # the next trials' episodes, from the objects made in memory: each column's value,
        # or its default where the object left it unset, through its bind processor
        quote = dialect.identifier_preparer.quote
        self._episode_columns = [
            (
                c.key,
                c.default.arg if isinstance(c.default, sa.ColumnDefault) else None,
                c.type.dialect_impl(dialect).bind_processor(dialect),
            )
            for c in episode.columns
        ]
        self._episode_sql = (
            f"INSERT INTO {quote(episode.name)} "
            f"({', '.join(quote(c.name) for c in episode.columns)}) "
            f"VALUES ({', '.join([mark] * len(episode.columns))}) ON CONFLICT DO NOTHING"
        )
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
        # the display of an episode's last step (an input log's ``shown``): stored only
        # on an episode that ended with that step (``n_steps`` is its seq + 1)
        self._shown_sql = (
            f"UPDATE {episode.name} SET {episode.c.final_shown_ms.name} = {mark}, "
            f"{episode.c.final_rtt_ms.name} = {mark} WHERE id = {mark} "
            f"AND {episode.c.n_steps.name} = {mark} AND outcome <> 'running'"
        )
        # the display of a step that its next key could not carry (an input log's
        # ``drawn``): on that key's row, where it said nothing; the first one told stays
        sc = step.c
        self._late_sql = (
            f"UPDATE {step.name} SET {sc.prev_shown_late_ms.name} = {mark}, "
            f"{sc.prev_rtt_late_ms.name} = {mark} WHERE {sc.episode_id.name} = {mark} "
            f"AND {sc.seq.name} = {mark} AND {sc.prev_shown_ms.name} IS NULL "
            f"AND {sc.prev_shown_late_ms.name} IS NULL"
        )

    def _init_batching(self, batch_ms: float, batch_rows: int) -> None:
        """The hand-over between the sockets and the thread, its connection, the
        counters."""
        self.batch_s = batch_ms / 1000.0
        self.batch_rows = batch_rows
        # Rows wait in a deque (append and popleft are atomic) while the thread sleeps
        # through the window: a row does not wake it (only the first of a window does).
        self._pending: deque[PendingStep | PendingEvent | PendingKeydowns] = deque()
        self._work = threading.Event()  # something is pending (set once, not per row)
        self._now = threading.Event()  # store without waiting out the window
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._conn: sa.Connection | None = None  # the thread's own, opened on first use
        self.batches = 0
        self.rows = 0
        self.failures = 0
        self.busy_seconds = 0.0  # inside _store: what a saturated writer spends
        self._reported = (time.monotonic(), 0, 0, 0.0)

    def start(self) -> None:
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="step-writer", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Store what is pending, then end the thread."""
        if self._thread is None:
            return
        self._stopping = True
        self._now.set()
        self._work.set()
        self._thread.join(timeout)
        self._thread = None

    def submit(self, item: PendingStep | PendingEvent | PendingKeydowns) -> None:
        """Queue a row (thread-safe, never blocks); a full batch is stored at once. A
        trial's last key waits for the window like any other (cutting the window at every
        trial's end made batches of a few rows under load: at 2,000 keys/s a trial ends
        about every 5 ms)."""
        self._pending.append(item)
        if len(self._pending) >= self.batch_rows:
            self._now.set()
        if not self._work.is_set():
            self._work.set()

    def flush(self) -> None:
        """Store what is pending now, without waiting out the window."""
        self._now.set()
        self._work.set()

    # --- the thread -------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._loop()
        finally:
            self._drop_connection(broken=False)

    def _loop(self) -> None:
        while True:
            self._work.wait()
            # The batch window: the rows of other sockets gather meanwhile (a full
            # batch, a flush or stop cuts it short).
            self._now.wait(self.batch_s)
            # cleared before the rows are taken: a row that comes after sets them again
            self._work.clear()
            self._now.clear()
            batch: list[PendingStep | PendingEvent | PendingKeydowns] = []
            while self._pending and len(batch) < self.batch_rows:
                batch.append(self._pending.popleft())
            if self._pending:  # more than a batch: the next one at once
                self._now.set()
                self._work.set()
            if batch:
                started = time.perf_counter()
                self._store(batch)
                took = time.perf_counter() - started
                self.busy_seconds += took
                WRITER_BATCH_SECONDS.observe(took)
                self._report()
            if self._stopping and not self._pending:
                return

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

    def _connection(self) -> sa.Connection:
        if self._conn is None:
            self._conn = self.db.engine.connect()
        return self._conn

    def _drop_connection(self, *, broken: bool) -> None:
        """Give the connection up (``broken``: after a failed batch, never reuse it; the
        next batch opens a fresh one)."""
        conn, self._conn = self._conn, None
        if conn is None:
            return
        try:
            if broken:
                conn.invalidate()
            conn.close()
        except Exception:  # the database is gone: nothing left to give back
            logger.debug("the writer's connection did not close cleanly", exc_info=True)

    def _insert_fast(self, conn: sa.Connection, rows: list[Row], now: datetime) -> bool:
        """Insert step rows through the driver's own ``executemany`` (SQLAlchemy's
        per-row work was most of the writer's time); True if every row was new. On a
        conflict the transaction must be rolled back and the slow path tells which."""
        values, processors = self._values, self._processors
        at, proc = self._stamp
        stamp = proc(now) if proc is not None else now
        params = []
        for row in rows:
            v = list(values(row))
            for i, process in processors:
                v[i] = process(v[i])
            v[at] = stamp
            params.append(v)
        with _cursor(conn) as cursor:
            cursor.executemany(self._insert_sql, params)
            inserted = cursor.rowcount
        return bool(inserted == len(rows))

    def _insert_keydowns(self, conn: sa.Connection, rows: list[Row], now: datetime) -> None:
        """The input log's rows (already validated: plain ints, strings, bools, floats)."""
        proc = self._kd_stamp_proc
        stamp = proc(now) if proc is not None else now
        at, values = self._kd_stamp, self._kd_values
        params = []
        for row in rows:
            v = list(values(row | {"received_at": None}))
            v[at] = stamp
            params.append(v)
        with _cursor(conn) as cursor:
            cursor.executemany(self._kd_sql, params)

    def _store_shown(self, conn: sa.Connection, logs: list[PendingKeydowns]) -> None:
        """The display facts that came with input logs: the last steps' (once per trial),
        and those of steps whose next key went before they were drawn (on that key's
        row; a key not stored yet misses it)."""
        params = []
        late: list[tuple[float, float | None, str, int]] = []
        for b in logs:
            if b.shown is not None:
                seq, ms, rtt = b.shown
                params.append((ms, rtt, b.episode_id, seq + 1))
            late.extend((ms, rtt, b.episode_id, seq + 1) for seq, ms, rtt in b.drawn)
        if not (params or late):
            return
        with _cursor(conn) as cursor:
            if params:
                cursor.executemany(self._shown_sql, params)
            if late:
                cursor.executemany(self._late_sql, late)

    def _end_trials(self, conn: sa.Connection, ends: list[tuple[str, dict[str, object]]]) -> None:
        """Each ended episode's outcome and totals (``ended_at`` now), if still running."""
        now = utcnow()
        params = []
        for episode_id, values in ends:
            values = values | {"ended_at": now}
            row = [proc(values[n]) if proc else values[n] for n, proc in self._end_columns]
            params.append((*row, episode_id))
        with _cursor(conn) as cursor:
            cursor.executemany(self._end_sql, params)

    def _store(
        self, batch: list[PendingStep | PendingEvent | PendingKeydowns], fast: bool = True
    ) -> None:
        steps = [
            b
            for b in batch
            if isinstance(b, PendingStep) and b.epoch == b.conn.epoch and not b.conn.broken
        ]
        events = [b.row for b in batch if isinstance(b, PendingEvent)]
        logs = [b for b in batch if isinstance(b, PendingKeydowns)]
        conns = {id(p.conn): p.conn for p in steps}
        fenced: dict[int, str] = {}
        kept = steps
        try:
            s = self._connection()
            with self.db.write_turn(urgent=True), s.begin():
                fenced = self._fence(s, list(conns.values()))
                if fenced:
                    kept = [p for p in steps if id(p.conn) not in fenced]
                rows = [p.row for p in kept]
                now = utcnow()  # the batch's received_at: when it was stored
                for row in rows:
                    row["received_at"] = now
                if rows and fast:
                    if not self._insert_fast(s, rows, now):
                        raise _Slow()
                elif rows:
                    stored = {(e, q) for e, q in s.execute(self._insert_steps, rows)}
                    bad = {id(p.conn) for p in kept if (p.episode_id, p.seq) not in stored}
                    if bad:
                        raise _Clash(bad)
                ends = [(p.episode_id, p.ends) for p in kept if p.ends is not None]
                if ends:
                    self._end_trials(s, ends)
                opened = self._open_episodes(s, [p for p in kept if p.opens is not None])
                if events:
                    s.execute(self._insert_events, events)
                if logs:
                    self._insert_keydowns(s, [row for b in logs for row in b.rows], now)
                    self._store_shown(s, logs)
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
            self._drop_connection(broken=True)
            self.failures += 1
            WRITER_FAILURES.inc()
            logger.exception(
                "a batch of %d keys, %d events and %d keydown logs failed",
                len(steps),
                len(events),
                len(logs),
            )
            for conn in conns.values():
                self._fail(conn, f"{type(exc).__name__}")
            return
        self.batches += 1
        self.rows += len(kept)
        n_keydowns = sum(len(b.rows) for b in logs)
        WRITER_BATCH_ROWS.observe(len(kept) + len(events) + n_keydowns)
        STEP_ROWS.inc(len(kept))
        if events:
            EVENT_ROWS.inc(len(events))
        if n_keydowns:
            KEYDOWN_ROWS.inc(n_keydowns)
        highest: dict[int, tuple[Conn, str, int]] = {}
        for p in kept:
            highest[id(p.conn)] = (p.conn, p.episode_id, p.seq)  # in submission order
        signals: list[tuple[Conn, object]] = [
            (conn, Stored(episode_id, seq, opened=key in opened))
            for key, (conn, episode_id, seq) in highest.items()
        ]
        signals += [(conns[key], Fenced(reason)) for key, reason in fenced.items()]
        signals += [(b.conn, LogStored(b.episode_id, b.first, b.last)) for b in logs]
        _tell(signals)

    def _open_episodes(self, conn: sa.Connection, steps: list[PendingStep]) -> set[int]:
        """Insert the next trials' episodes that came with trial-ending keys; the sockets
        whose episode is now stored. One that exists already (a trial opened by another
        way) is skipped: that socket opens its next trial by a unit of work instead."""
        opened: set[int] = set()
        if not steps:
            return opened
        with _cursor(conn) as cursor:
            for p in steps:
                assert p.opens is not None
                values = []
                for key, default, proc in self._episode_columns:
                    value = getattr(p.opens, key)
                    if value is None and default is not None:
                        value = default(None) if callable(default) else default
                    values.append(proc(value) if proc is not None else value)
                cursor.execute(self._episode_sql, values)
                if cursor.rowcount == 1:  # not skipped
                    opened.add(id(p.conn))
        return opened

    def _fence(self, s: sa.Connection, conns: list[Conn]) -> dict[int, str]:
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
def _cursor(conn: sa.Connection) -> Iterator[DBAPICursor]:
    """A cursor of the driver's connection under ``conn`` (in its transaction)."""
    cursor = conn.connection.dbapi_connection.cursor()  # type: ignore[union-attr]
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
