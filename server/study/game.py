"""The game service: the study's rules for one socket, with no web code.

``ws.py`` parses a frame and calls one of :class:`Game`'s methods; each returns the
frames to send (``server/study/protocol.py``) or raises a
:class:`~server.study.conn.Closing` (:class:`~server.study.conn.BadToken`,
:class:`~server.study.conn.Superseded`, :class:`~server.study.conn.Excluded`) or a
``FrameError``.

- :meth:`Game.hello` (a unit of work) authenticates, claims the participant and resumes
  (``server/study/resume.py``: the refresh policy, the episode rebuilt from its stored
  keys).
- :meth:`Game.key` applies a key **in memory** (no database: the engine is
  deterministic and the episode's model version fixed) and hands its row to the
  process's :class:`~server.study.writer.StepWriter`, which stores it with everything
  else pending and reports back with :meth:`Game.stored` (the ``ack``) or a failure
  (:meth:`Game.resync`, which rebuilds from the database).
- The next trial opens with the key that ends the last one: :meth:`Game.key` makes its
  episode in memory (the plan and the served model version are the process's) and the
  writer stores it in the same transaction as that key, so the ``ack`` of the key comes
  with the new trial's ``state`` and a trial's end costs no unit of work of its own.
  :meth:`Game.next_trial` (a unit of work) is the way round when that cannot be done (the
  last trial, a model version not read yet, an episode stored by another socket first).

A :class:`~server.study.conn.Conn` is one socket's game state (server/study/conn.py).

Why one module: :class:`Game` is one state machine over a Conn (hello, key, the writer's
answers, resync, the next trial, the input log); its methods share the invariants of
``Conn.expected``, ``stored``, ``epoch`` and ``ending``, which are easier to keep true
read together than spread over files.
"""

from __future__ import annotations

import copy
import hmac
import json
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from time import perf_counter_ns

from sqlalchemy.orm import Session

from server.config import Settings
from server.db import Database
from server.engine import ACTION_NAMES, EFFECT_NAMES, INPUT_NAMES, LiveEpisode, StepRecord
from server.engine.screen import KeyTiming
from server.observability import KEYS_APPLIED
from server.study import tokens
from server.study.attention import check_passed
from server.study.claims import Lost, Sockets, notify_claim
from server.study.config import StudyConfig
from server.study.conn import BadToken, Closing, Conn, Excluded, Opening, Superseded
from server.study.models.study import Episode, Event, Participant
from server.study.play import (
    EngineCache,
    episode_totals,
    keydown_rows,
    new_episode,
    rebuild,
    served_version,
    step_row,
)
from server.study.protocol import (
    Ack,
    Close,
    ErrorCode,
    ErrorFrame,
    EventFrame,
    FrameError,
    Hello,
    Inputs,
    KeyFrame,
    Logged,
    MapInfo,
    Outgoing,
    State,
    StepFrame,
    TrialEnd,
    ack_text,
    step_text,
)
from server.study.repository import Repository
from server.study.resume import Records, hand_presses, resume, upcoming_trials
from server.study.service import BadTransition, TrialSpec, advance
from server.study.writer import (
    Failed,
    Fenced,
    LogStored,
    PendingEvent,
    PendingKeydowns,
    PendingStep,
    StepWriter,
    Stored,
)

__all__ = ["Game"]

KEYS_INDEX = {name: i for i, name in enumerate(INPUT_NAMES)}


def plan_of(live: LiveEpisode) -> dict[str, str] | None:
    """The ``plan`` of a frame (docs/protocol.md, "Planned steps"): the assistant's
    action after each next key that moves or rotates the robot, by key name; None
    without planned steps or once the episode is over."""
    if not live.predict or live.done:
        return None
    return {INPUT_NAMES[u]: ACTION_NAMES[a] for u, (a, _) in sorted(live.plan.items())}


class Game:
    """The game of one app process over its database, engine cache and writer."""

    def __init__(
        self,
        db: Database,
        study: StudyConfig,
        cache: EngineCache,
        settings: Settings,
        writer: StepWriter,
        sockets: Sockets,
    ) -> None:
        self.db, self.study, self.cache, self.settings = db, study, cache, settings
        self.writer, self.sockets = writer, sockets
        self.trials = study.practice_trials + study.trials_per_participant
        # the units of work of the sockets (hello, the next trial, a resync)
        self.pool = ThreadPoolExecutor(settings.game_threads, thread_name_prefix="game")
        self._maps: dict[str, MapInfo] = {}

    def stop(self) -> None:
        """Let the units of work in flight finish (the app is shutting down)."""
        self.pool.shutdown(wait=True)

    # --- frames out -------------------------------------------------------------------

    def _map(self, name: str) -> MapInfo:
        info = self._maps.get(name)
        if info is None:
            grid = self.cache.grids[name]
            info = MapInfo(
                name=grid.name,
                rows=grid.to_text().splitlines(),
                width=grid.width,
                height=grid.height,
                goals=[list(g) for g in grid.goals],
            )
            self._maps[name] = info
        return info

    def state(self, conn: Conn) -> State:
        if conn.episode is None or conn.live is None:
            return State(
                finished=True, trials=self.trials, ended=conn.ended, scored_cost=conn.scored_cost
            )
        ep, live = conn.episode, conn.live
        x, y, mode = live.world.coords(live.state)
        return State(
            finished=False,
            trials=self.trials,
            episode=ep.id,
            trial=ep.trial_index,
            practice=ep.practice,
            assisted=ep.condition != "direct",
            map=self._map(ep.map_name),
            goal=ep.goal,
            t=live.t,
            x=x,
            y=y,
            mode="HV"[mode],  # type: ignore[arg-type]
            done=live.done,
            acked=conn.stored,
            presses=conn.presses,
            ended=conn.ended,
            scored_cost=conn.scored_cost,
            plan=plan_of(live),  # type: ignore[arg-type]
        )

    @staticmethod
    def step(episode_id: str, seq: int, rec: StepRecord, live: LiveEpisode) -> Outgoing:
        """The ``step`` frame of an applied key, already encoded (one per key)."""
        x, y, mode = live.world.coords(rec.state_after)
        return step_text(
            episode_id,
            seq,
            EFFECT_NAMES[rec.effect],
            ACTION_NAMES[rec.action],
            x,
            y,
            "HV"[mode],
            rec.done,
            rec.reached,
            # the plan is for the key after the latest: a re-sent older key's step has none
            plan_of(live) if seq == live.t - 1 else None,
        )

    # --- hello ------------------------------------------------------------------------

    def authenticate(self, conn: Conn, token: str) -> str:
        """The participant id of ``token`` (signature and age only; no database)."""
        try:
            participant_id = tokens.verify(token, self.settings.secret_key)
        except tokens.TokenError as exc:
            raise BadToken(str(exc)) from None
        if conn.participant_id not in (None, participant_id):
            raise FrameError(ErrorCode.BAD_FIELD, "a socket plays for one participant only")
        conn.participant_id = participant_id
        return participant_id

    def hello(self, conn: Conn, frame: Hello, participant_id: str) -> list[Outgoing]:
        """Claim the participant for ``conn`` and rebuild its episode (a unit of work)."""
        frames: list[Outgoing] = []
        with self.db.write() as s:
            repo = Repository(s)
            participant = repo.lock_participant(participant_id)
            if participant is None:
                raise BadToken("session token names no participant")
            if not hmac.compare_digest(
                participant.token_hash or "", tokens.token_hash(frame.token)
            ):
                raise BadToken("session token was replaced by a newer one (resumed elsewhere)")
            if conn.claim and participant.live_socket != conn.socket_id:
                raise Superseded()  # a re-hello never takes the claim back from a newer socket
            conn.participant_id, conn.token_hash = participant.id, participant.token_hash or ""
            if participant.status == "consented" and not check_passed(s, self.study, participant):
                raise FrameError(
                    ErrorCode.NOT_PLAYING,
                    "answer the controls check first (POST /api/comprehension)",
                )
            if participant.status == "consented":
                try:
                    advance(s, participant, "started")
                except BadTransition:
                    pass  # another socket moved it first
            if participant.status not in ("started", "completed"):
                raise FrameError(
                    ErrorCode.NOT_PLAYING,
                    f"participant is {participant.status}: there is nothing to play",
                )
            if not conn.claim:  # the claim every batch of keys checks, in commit order
                participant.socket_claims += 1
                participant.live_socket = conn.socket_id
                conn.claim = participant.socket_claims
                notify_claim(s, participant.id)
            episode, live, records, notes = resume(
                s, self.study, self.cache, participant, reload=frame.reload
            )
            upcoming = upcoming_trials(s, self.cache, participant, episode)
            conn.ended, conn.scored_cost = None, repo.scored_cost(participant.id)
            conn.page = frame.page
            presses = hand_presses(s, episode, frame.page) if episode is not None else 0
            if participant.status == "abandoned":  # excluded by the refresh policy
                conn.closed = True
            frames += notes
            if frame.episode is not None and (episode is None or frame.episode != episode.id):
                old = s.get(Episode, frame.episode)
                if old is not None and old.participant_id == participant.id:
                    last = repo.last_seq(old.id)
                    if last >= 0:
                        frames.append(Ack(episode=old.id, seq=last))
            if episode is not None and records:
                repo.insert_event(
                    Event(
                        participant_id=participant.id,
                        episode_id=episode.id,
                        kind="reconnect",
                        payload={
                            "last_ack": frame.last_ack,
                            "stored": max(records),
                            "reload": frame.reload,
                        },
                    )
                )
        if conn.closed:
            for other in self.sockets.others(participant_id, conn):
                other.post(Lost("excluded"))  # thread-safe: each is told on its own loop
            raise Excluded()  # after the unit of work stored the exclusion
        self._begin(conn, episode, live, records, upcoming)
        conn.presses = max(conn.presses, presses)
        return [*frames, self.state(conn)]

    def _begin(
        self,
        conn: Conn,
        episode: Episode | None,
        live: LiveEpisode | None,
        records: Records,
        upcoming: list[TrialSpec],
    ) -> None:
        conn.epoch += 1  # rows of the state before are dropped by the writer
        conn.unacked.clear()  # keys not stored are re-sent (and timed) again
        conn.episode, conn.live, conn.records = episode, live, records
        conn.episode_id = episode.id if episode is not None else ""
        conn.condition = episode.condition if episode is not None else ""
        conn.upcoming, conn.opening = upcoming, None
        conn.stored = max(records) if records else -1
        conn.expected = conn.stored + 1
        conn.broken = conn.ending = False
        if episode is not None and episode.id not in conn.known:
            conn.known.add(episode.id)
            conn.presses = 0  # a new episode's input log starts at 0 (a hello reads it)

    def admit(self, conn: Conn, frame: Hello) -> str:
        """Before a hello's unit of work: the token's participant, within the cap."""
        conn.greeted = True  # the hello deadline is met, however long the answer takes
        participant_id = self.authenticate(conn, frame.token)
        if not conn.claim and self.sockets.full(participant_id, conn):
            message = "too many open sockets of this participant"
            raise Closing(ErrorCode.TOO_MANY_SOCKETS, message, Close.TOO_MANY)
        self.sockets.add(participant_id, conn)
        return participant_id

    # --- frames and signals in --------------------------------------------------------

    def check(self, conn: Conn, text: str | None) -> bool:
        """A received frame's size and type (Closing if refused), and the socket's frame
        budget (False: answer ``rate_limited`` and drop it)."""
        limit = self.settings.max_frame_bytes
        if text is None:
            raise Closing(ErrorCode.BINARY, "send text frames", Close.UNSUPPORTED)
        if len(text) * 4 > limit and len(text.encode()) > limit:
            raise Closing(ErrorCode.TOO_LARGE, f"a frame is at most {limit} bytes", Close.TOO_LARGE)
        rate = self.settings.max_frames_per_second
        now = time.monotonic()
        full = 2 * rate
        level = full if conn.budget < 0 else conn.budget + (now - conn.budget_at) * rate
        conn.budget, conn.budget_at = min(full, level), now
        if conn.budget < 1:
            return False
        conn.budget -= 1
        return True

    def signal(self, conn: Conn, signal: object) -> list[Outgoing]:
        """A signal of the writer or the claim watch that needs no database: the ack of
        stored keys, or Closing when the socket lost its claim or token."""
        if isinstance(signal, Stored):
            return self.stored(conn, signal.episode_id, signal.seq, opened=signal.opened)
        if isinstance(signal, LogStored):
            return [Logged(episode=signal.episode_id, first=signal.first, last=signal.last)]
        if isinstance(signal, Fenced | Lost):
            if signal.reason == "excluded":
                raise Excluded()
            if signal.reason == "retired":
                raise BadToken("session token was replaced by a newer one (resumed elsewhere)")
            raise Superseded()
        assert not isinstance(signal, Failed), "a failed write needs resync (a read)"
        return []

    # --- keys -------------------------------------------------------------------------

    def key(self, conn: Conn, frame: KeyFrame) -> list[Outgoing] | None:
        """Apply a key in memory and queue its row; the frames to send now. None: the key
        names another episode, answer it from the database (:meth:`old_key`)."""
        seq = frame.seq
        if conn.episode is None or conn.live is None:
            if not conn.claim:
                raise FrameError(ErrorCode.HELLO_FIRST, "send hello before keys", seq=seq)
            raise FrameError(ErrorCode.EPISODE_OVER, "every trial is over", seq=seq)
        live, episode_id = conn.live, conn.episode_id
        if frame.episode != episode_id:
            return None
        if conn.broken:
            raise FrameError(
                ErrorCode.WRITE_FAILED, "keys were not stored: wait for the state", seq=seq
            )
        if seq < conn.expected:
            rec = conn.records.get(seq)
            if rec is None:
                raise FrameError(ErrorCode.SEQ_REPEAT, f"key {seq} was never applied", seq=seq)
            again: list[Outgoing] = [self.step(episode_id, seq, rec, live)]
            if seq <= conn.stored:
                again.append(ack_text(episode_id, conn.stored))
            return again
        if seq > conn.expected:
            raise FrameError(
                ErrorCode.SEQ_GAP,
                f"key {seq} arrived before key {conn.expected}; re-send from {conn.expected}",
                seq=seq,
                expected=conn.expected,
                episode=episode_id,
            )
        if live.done:
            raise FrameError(ErrorCode.EPISODE_OVER, "the trial has ended", seq=seq)
        now = time.monotonic()
        if now - conn.last_key_at < self.settings.min_key_interval_ms / 1000.0:
            raise FrameError(
                ErrorCode.TOO_FAST,
                f"keys must be at least {self.settings.min_key_interval_ms} ms apart "
                "(the server's clock); send this key again",
                seq=seq,
            )
        conn.last_key_at = now
        t0 = perf_counter_ns()
        try:
            rec = live.step(
                KEYS_INDEX[frame.key],
                timing=KeyTiming(
                    press_ms=frame.client_ms,
                    shown_prev_ms=frame.shown_ms,
                    queued=frame.queued,
                    rtt_prev_ms=frame.rtt_ms,
                ),
            )
        except Exception:
            conn.live = None  # never run ahead of what can be rebuilt: reconnect
            raise
        decision_us = (perf_counter_ns() - t0) / 1e3
        conn.expected, conn.records[seq] = seq + 1, rec
        KEYS_APPLIED.inc()
        conn.unacked.append((seq, conn.arrived or time.perf_counter()))
        row = step_row(
            rec,
            episode_id=episode_id,
            seq=seq,
            condition=conn.condition,
            decision_us=decision_us,
            client_ms=frame.client_ms,
            press=frame.press,
            seen=frame.seen,
            queued=frame.queued,
            prev_shown_ms=frame.shown_ms,
            prev_rtt_ms=frame.rtt_ms,
        )
        if frame.press is not None and frame.press >= conn.presses:
            conn.presses = frame.press + 1
        ends = opens = None
        if rec.done:  # the episode's outcome and totals go with its last row
            conn.ending = True
            totals = episode_totals([conn.records[i] for i in range(seq + 1)])
            ends = {"outcome": "reached" if rec.reached else "step_limit", **totals}
            conn.ended = self._ended(conn, rec.reached, totals)
            conn.opening = self._opening(conn)
            if conn.opening is not None:
                opens = conn.opening.episode
        self.writer.submit(PendingStep(conn, conn.epoch, episode_id, seq, row, ends, opens))
        return [self.step(episode_id, seq, rec, live)]

    @staticmethod
    def _ended(conn: Conn, reached: bool, totals: Mapping[str, object]) -> TrialEnd:
        """The figures of the trial that just ended, for the next state (the page's
        end-of-trial screen); a scored trial's cost joins the participant's total."""
        assert conn.episode is not None
        cost = float(totals["user_cost"])  # type: ignore[arg-type]
        if not conn.episode.practice:
            conn.scored_cost += cost
        return TrialEnd(
            trial=conn.episode.trial_index,
            practice=conn.episode.practice,
            reached=reached,
            keys=int(totals["n_inputs"]),  # type: ignore[call-overload]
            time=float(totals["total_time"]),  # type: ignore[arg-type]
            cost=cost,
        )

    def _opening(self, conn: Conn) -> Opening | None:
        """The next trial's episode, made in memory (None: take the unit of work)."""
        if not conn.upcoming or conn.participant_id is None:
            return None  # the last trial: the participant's status changes
        spec = conn.upcoming[0]
        version = served_version(spec.condition, self.cache.served())
        if version is None:
            return None
        mv = self.cache.versions_read.get((self.study.id, version))
        if mv is None:
            return None  # a version this process has not read yet: read it once
        episode = new_episode(self.study, conn.participant_id, spec, self.cache, version)
        episode.press_page = conn.page or conn.socket_id  # this page plays it, from 0
        # the participant's rate goes on from the trial that just ended: the rate
        # participant_rate reads back from the stored keys when the episode is rebuilt
        assert conn.live is not None
        rate = copy.deepcopy(conn.live.unseen_rate)
        return Opening(episode, self.cache.live(episode, mv, unseen_rate=rate))

    def old_key(self, conn: Conn, frame: KeyFrame) -> list[Outgoing]:
        """A key naming another episode (re-sent after its trial ended): its stored step
        and ack, or a refusal; never applied to the current episode (a read)."""
        with self.db.read() as s:
            episode = _own_episode(s, conn, frame.episode, seq=frame.seq)
            steps = Repository(s).list_steps(episode.id)
            hit = next((st for st in steps if st.seq == frame.seq), None)
            if hit is None:
                raise FrameError(
                    ErrorCode.EPISODE_OVER,
                    f"episode {episode.id} has ended; key {frame.seq} was not stored",
                    seq=frame.seq,
                    episode=episode.id,
                )
            world = self.cache.world(episode.map_name)
            x, y, mode = world.coords(hit.state_after)
            last = steps[-1].seq
            done = hit.seq == last and episode.outcome != "running"
            return [
                StepFrame(
                    episode=episode.id,
                    seq=hit.seq,
                    effect=EFFECT_NAMES[hit.effect],  # type: ignore[arg-type]
                    action=ACTION_NAMES[hit.action],  # type: ignore[arg-type]
                    x=x,
                    y=y,
                    mode="HV"[mode],  # type: ignore[arg-type]
                    done=done,
                    reached=done and episode.outcome == "reached",
                ),
                Ack(episode=episode.id, seq=last),
            ]

    def stored(
        self, conn: Conn, episode_id: str, seq: int, *, opened: bool = False
    ) -> list[Outgoing]:
        """The writer stored ``conn``'s keys of ``episode_id`` up to ``seq``: the ack;
        ``opened``: with the key that ended the trial, the next trial's episode (its
        state follows the ack)."""
        if conn.episode is None or episode_id != conn.episode_id or seq <= conn.stored:
            return []
        conn.stored = seq
        unacked = conn.unacked
        while unacked and unacked[0][0] <= seq:
            conn.acking.append(unacked.popleft()[1])
        ack = ack_text(episode_id, seq)
        opening = conn.opening
        if not (opened and opening is not None and self.trial_over(conn)):
            return [ack]
        self._begin(conn, opening.episode, opening.live, {}, conn.upcoming[1:])
        return [ack, self.state(conn)]

    @staticmethod
    def trial_over(conn: Conn) -> bool:
        """The key that ended the episode is stored: time for :meth:`next_trial`."""
        return conn.ending and conn.live is not None and conn.stored == conn.live.t - 1

    def next_trial(self, conn: Conn) -> list[Outgoing]:
        """After the key that ended a trial is stored: the next trial's state (a unit of
        work; ``conn`` must still hold the claim)."""
        with self.db.write() as s:
            participant = Repository(s).lock_participant(conn.participant_id or "")
            if participant is None or participant.live_socket != conn.socket_id:
                raise Superseded()
            episode, live, records, notes = resume(
                s, self.study, self.cache, participant, reload=False
            )
            upcoming = upcoming_trials(s, self.cache, participant, episode)
            presses = hand_presses(s, episode, conn.page) if episode is not None else 0
        self._begin(conn, episode, live, records, upcoming)
        conn.presses = max(conn.presses, presses)
        return [*notes, self.state(conn)]

    def resync(self, conn: Conn) -> list[Outgoing]:
        """After a failed write: the state as stored (a read); the client re-sends."""
        with self.db.read() as s:
            participant = s.get(Participant, conn.participant_id or "")
            if participant is None or participant.live_socket != conn.socket_id:
                raise Superseded()
            assert conn.episode is not None
            episode = s.get(Episode, conn.episode.id)
            assert episode is not None
            live, records = rebuild(s, episode, self.cache)
            s.expunge(episode)
        self._begin(conn, episode, live, records, conn.upcoming)
        conn.ended = None
        failed = ErrorFrame(
            code=ErrorCode.WRITE_FAILED,
            message=f"keys after {conn.stored} were not stored; re-send them",
            episode=episode.id,
        )
        if live.done:  # the key that ended the trial was stored after all
            return [failed, *self.next_trial(conn)]
        return [failed, self.state(conn)]

    # --- events -----------------------------------------------------------------------

    def event(self, conn: Conn, frame: EventFrame) -> None:
        """Queue a page event for storage, within the socket's budget."""
        if not conn.claim:
            raise FrameError(ErrorCode.HELLO_FIRST, "send hello before events")
        size = len(json.dumps(frame.data, separators=(",", ":")))
        if size > self.settings.max_event_bytes:
            raise FrameError(
                ErrorCode.BAD_FIELD,
                f"event data of {size} bytes; at most {self.settings.max_event_bytes}",
            )
        now = time.monotonic()
        conn.events = [t for t in conn.events if now - t < 60.0]
        if len(conn.events) >= self.settings.max_events_per_minute:
            raise FrameError(
                ErrorCode.RATE_LIMITED,
                f"at most {self.settings.max_events_per_minute} events a minute; not stored",
            )
        conn.events.append(now)
        self.log(conn, frame.kind, frame.data, frame.client_ms)

    # --- the input log ----------------------------------------------------------------

    def inputs(self, conn: Conn, frame: Inputs) -> bool:
        """Queue keydowns of the page's input log for storage (their ``logged`` follows
        from the writer). False: the episode is not one this socket has seen, so
        :meth:`check_episode` must read whether it is the participant's first."""
        if not conn.claim:
            raise FrameError(ErrorCode.HELLO_FIRST, "send hello before inputs")
        if frame.episode not in conn.known:
            return False
        self._log_keydowns(conn, frame)
        return True

    def check_episode(self, conn: Conn, frame: Inputs) -> None:
        """An input log of an episode this socket has not played (sent again after a
        reload, say): stored if the episode is the participant's (a read)."""
        with self.db.read() as s:
            _own_episode(s, conn, frame.episode, episode=frame.episode)
        conn.known.add(frame.episode)
        self._log_keydowns(conn, frame)

    def _log_keydowns(self, conn: Conn, frame: Inputs) -> None:
        last = frame.first + len(frame.keys) - 1
        if frame.episode == conn.episode_id and last >= conn.presses:
            conn.presses = last + 1
        rows = keydown_rows(frame)
        shown = frame.shown
        final = None if shown is None else (shown.seq, shown.client_ms, shown.rtt_ms)
        late = tuple((d.seq, d.client_ms, d.rtt_ms) for d in frame.drawn or ())
        self.writer.submit(
            PendingKeydowns(conn, frame.episode, frame.first, last, rows, final, late)
        )

    def log(
        self, conn: Conn, kind: str, data: Mapping[str, object], client_ms: float | None = None
    ) -> None:
        """Queue an event row of ``conn``'s participant (stored with the next batch)."""
        if conn.participant_id is None:
            return
        self.writer.submit(
            PendingEvent(
                {
                    "participant_id": conn.participant_id,
                    "episode_id": conn.episode.id if conn.episode is not None else None,
                    "kind": kind,
                    "payload": dict(data),
                    "client_time_ms": client_ms,
                }
            )
        )


def _own_episode(s: Session, conn: Conn, episode_id: str, **error: str | int) -> Episode:
    """The episode ``episode_id`` if it is ``conn``'s participant's; else the frame that
    named it is refused (``unknown_episode``, with ``error``'s seq or episode)."""
    episode = s.get(Episode, episode_id)
    if episode is None or episode.participant_id != conn.participant_id:
        raise FrameError(
            ErrorCode.UNKNOWN_EPISODE,
            f"episode {episode_id[:64]!r} is not one of this participant's",
            **error,  # type: ignore[arg-type]
        )
    return episode
