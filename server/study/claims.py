"""This process's game sockets, and the watch that closes those that lost their claim.

A ``hello`` claims its participant in the database (``participant.live_socket``, see
``server/study/game.py``). :class:`Sockets` keeps the sockets of this process by
participant: the live one, and the count the per-participant cap checks. When a claim
commits, an older socket of the same participant in this process is told at once
(:class:`Lost`). One in another process learns it from :meth:`Sockets.watch`: a thread
that checks every ``claim_poll_seconds`` that each live socket still holds its claim with
its token (and, on PostgreSQL, wakes at once on the ``assistlab_claims`` notification
every claim and every re-join sends). The writer's fencing check is what guarantees that
a superseded socket stores nothing; the watch only tells it sooner.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.db import Database, listen
from server.study.conn import Conn
from server.study.models.study import Participant

__all__ = ["CLAIMS_CHANNEL", "Lost", "Sockets", "notify_claim"]

logger = logging.getLogger(__name__)
CLAIMS_CHANNEL = "assistlab_claims"


@dataclass(frozen=True, slots=True)
class Lost:
    """The socket no longer holds its participant: ``superseded`` or ``retired``."""

    reason: str


def notify_claim(session: Session, participant_id: str) -> None:
    """On PostgreSQL, tell every app process (at commit) that ``participant_id``'s claim
    or token changed; elsewhere a no-op (the processes poll)."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(
            sa.text("SELECT pg_notify(:c, :p)"), {"c": CLAIMS_CHANNEL, "p": participant_id}
        )


class Sockets:
    """The game sockets of this process, by participant (used from the event loop; the
    watch thread only reads a snapshot and posts signals)."""

    def __init__(self, max_per_participant: int) -> None:
        self.max_per_participant = max_per_participant
        self._open: dict[str, list[Conn]] = {}
        self._live: dict[str, Conn] = {}
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._threads: list[threading.Thread] = []

    def full(self, participant_id: str, conn: Conn) -> bool:
        """Would ``conn`` be one socket too many of ``participant_id``?"""
        others = [c for c in self._open.get(participant_id, []) if c is not conn and not c.closed]
        return len(others) >= self.max_per_participant

    def add(self, participant_id: str, conn: Conn) -> None:
        group = self._open.setdefault(participant_id, [])
        if conn not in group:
            group.append(conn)

    def others(self, participant_id: str, conn: Conn) -> list[Conn]:
        return [c for c in self._open.get(participant_id, []) if c is not conn]

    def claimed(self, conn: Conn) -> None:
        """``conn``'s hello committed its claim: it is the live socket; an older one of
        the participant here is told to close (a newer claim that got here first stays)."""
        pid = conn.participant_id
        if pid is None or conn.claim == 0 or conn.closed:
            return
        current = self._live.get(pid)
        if current is conn:
            return
        if current is not None and current.claim > conn.claim:
            conn.post(Lost("superseded"))
            return
        self._live[pid] = conn
        if current is not None and not current.closed:
            current.post(Lost("superseded"))

    def remove(self, conn: Conn) -> None:
        pid = conn.participant_id
        if pid is None:
            return
        group = self._open.get(pid, [])
        if conn in group:
            group.remove(conn)
        if not group:
            self._open.pop(pid, None)
        if self._live.get(pid) is conn:
            del self._live[pid]

    # --- the watch --------------------------------------------------------------------

    def check(self, db: Database, only: str | None = None) -> int:
        """Tell every live socket that lost its claim or token (a read); how many."""
        live = (
            dict(self._live) if only is None else {k: v for k, v in self._live.items() if k == only}
        )
        if not live:
            return 0
        with db.read() as s:
            rows = s.execute(
                sa.select(Participant.id, Participant.live_socket, Participant.token_hash).where(
                    Participant.id.in_(list(live))
                )
            ).all()
        found = {pid: (sock, tok) for pid, sock, tok in rows}
        lost = 0
        for pid, conn in live.items():
            sock, tok = found.get(pid, (None, None))
            reason = (
                "retired"
                if tok != conn.token_hash
                else "superseded"
                if sock != conn.socket_id
                else None
            )
            if reason is not None and not conn.closed:
                conn.post(Lost(reason))
                lost += 1
        return lost

    def watch(self, db: Database, poll_seconds: float) -> None:
        """Start the watch threads (they only read and post signals to sockets)."""

        def run_check(only: str | None = None) -> None:
            try:
                self.check(db, only)
            except Exception:  # the database is away: the writer's fencing still holds
                logger.warning("claim watch could not read the database", exc_info=True)

        def poll() -> None:
            while not self._stop.is_set():
                run_check()
                self._wake.wait(poll_seconds)
                self._wake.clear()

        thread = threading.Thread(target=poll, name="claim-watch", daemon=True)
        self._threads.append(thread)
        thread.start()
        if db.engine.dialect.name == "postgresql":
            listener = threading.Thread(
                target=self._listen, args=(db, run_check), name="claim-listen", daemon=True
            )
            self._threads.append(listener)
            listener.start()

    def _listen(self, db: Database, run_check: Callable[[str | None], None]) -> None:
        def check_one(participant_id: str) -> None:
            if participant_id in self._live:
                run_check(participant_id)

        listen(db.engine.url, CLAIMS_CHANNEL, check_one, self._stop, what="claim listener")

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout=3)
        self._threads.clear()
