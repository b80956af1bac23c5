"""The game's websocket (docs/protocol.md): numbered keys in, steps and acks out.

A thin adapter: it parses frames, and for each key calls :func:`server.study.play.play_key`
in one short transaction, then acknowledges the sequence number once the transaction has
committed. The episode is rebuilt from the database on every ``hello``, so a reconnect
to any process resumes at the same state. Bad frames get an error frame and change
nothing; they never reach another session.

One live socket per participant: a ``hello`` claims the participant (its socket id is
stored on the participant's row, under a row lock) and every key checks the claim in the
transaction that stores it. An older socket in this process is closed with 4409 at once;
one in another process is closed with 4409 at its next key, which is not stored.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from starlette.concurrency import run_in_threadpool

from server.engine import ACTION_NAMES, EFFECT_NAMES, INPUT_NAMES, LiveEpisode
from server.study.models import Episode, Event, Participant, new_id
from server.study.play import (
    EngineCache,
    close_episode,
    finish,
    next_episode,
    play_key,
    rebuild,
    restart_episode,
)
from server.study.repository import Repository
from server.study.service import BadTransition, advance, authenticate
from server.study.tokens import TokenError

router = APIRouter()
logger = logging.getLogger(__name__)

CLOSE_BAD_TOKEN = 4401
CLOSE_EXCLUDED = 4403
CLOSE_SUPERSEDED = 4409
CLOSE_TOO_LARGE = 1009
CLOSE_SERVER_ERROR = 1011
CLIENT_EVENTS = ("focus", "blur", "resize", "visibility", "reload", "error")
_KEYS = {name: i for i, name in enumerate(INPUT_NAMES)}


class FrameError(ValueError):
    def __init__(self, code: str, message: str, **extra: Any) -> None:
        super().__init__(message)
        self.code = code
        self.extra = extra


class Superseded(Exception):
    """A newer socket of the same participant has claimed it: this one must close."""


class Excluded(Exception):
    """The refresh policy ``exclude`` ended the participant's part (a reload mid-trial)."""


EXCLUDED_MESSAGE = (
    "You reloaded the page during a trial. This study's rules do not allow that (the "
    "trial could not be used), so your part in the study has ended. Please return the "
    "task; it cannot be submitted."
)


@dataclass
class Connection:
    participant: Participant
    websocket: WebSocket | None = None
    socket_id: str = field(default_factory=new_id)
    episode: Episode | None = None
    live: LiveEpisode | None = None
    expected: int = 0
    last_key_at: float = field(default=-1e9)
    superseded: bool = False
    claim: int = 0  # the participant's socket_claims when this socket claimed it (0: never)


def _field(msg: dict[str, Any], name: str, kind: type | tuple[type, ...], what: str) -> Any:
    value = msg.get(name)
    if isinstance(value, bool) or not isinstance(value, kind):
        raise FrameError("bad_field", f"field {name!r} must be {what}, got {value!r}")
    return value


def _state_frame(conn: Connection, cache: EngineCache, total: int) -> dict[str, Any]:
    if conn.episode is None or conn.live is None:
        return {"type": "state", "finished": True, "trials": total}
    ep, live = conn.episode, conn.live
    grid = cache.grids[ep.map_name]
    x, y, mode = live.world.coords(live.state)
    return {
        "type": "state",
        "finished": False,
        "episode": ep.id,
        "trial": ep.trial_index,
        "trials": total,
        "practice": ep.practice,
        "map": {
            "name": grid.name,
            "rows": grid.to_text().splitlines(),
            "width": grid.width,
            "height": grid.height,
            "goals": [list(g) for g in grid.goals],
        },
        "goal": ep.goal,
        "t": live.t,
        "x": x,
        "y": y,
        "mode": "HV"[mode],
        "done": live.done,
    }


@router.websocket("/ws")
async def play_socket(websocket: WebSocket, token: str = "") -> None:
    app = websocket.app
    settings, sessions, cache = app.state.settings, app.state.sessions, app.state.engines

    def auth() -> Participant:
        with sessions() as s:
            return authenticate(s, token, settings.secret_key)

    try:
        participant = await run_in_threadpool(auth)
    except TokenError as exc:
        await websocket.close(code=CLOSE_BAD_TOKEN, reason=str(exc)[:120])
        return
    await websocket.accept()
    conn = Connection(participant, websocket)
    study = app.state.study
    total = study.practice_trials + study.trials_per_participant
    try:
        while not conn.superseded:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                break
            raw = message.get("text")
            if raw is None:
                raw = (message.get("bytes") or b"").decode("utf-8", "replace")
            if len(raw.encode("utf-8")) > settings.max_frame_bytes:
                await websocket.close(
                    code=CLOSE_TOO_LARGE, reason=f"frame above {settings.max_frame_bytes} bytes"
                )
                return
            try:
                for frame in await _handle(conn, raw, app, cache, total):
                    await websocket.send_text(json.dumps(frame))
            except FrameError as exc:
                await websocket.send_text(
                    json.dumps(
                        {"type": "error", "code": exc.code, "message": str(exc), **exc.extra}
                    )
                )
    except WebSocketDisconnect:
        pass
    except Superseded:
        # Claimed by a newer socket (in another process, or committed while this key
        # waited for the lock): this key was not stored.
        if not conn.superseded:
            await _close_superseded(app, conn)
    except Excluded as exc:
        older = app.state.live_sockets.get(conn.participant.id)
        for excluded in (conn, older) if older is not None and older is not conn else (conn,):
            await _close_excluded(excluded, str(exc))
    except Exception:
        if conn.superseded:
            return  # closed under us by the newer socket (a send after the close)
        # A server fault: close so the client reconnects to a rebuilt state.
        await websocket.close(code=CLOSE_SERVER_ERROR)
        raise
    finally:
        live_sockets = app.state.live_sockets
        if live_sockets.get(conn.participant.id) is conn:
            del live_sockets[conn.participant.id]
        await run_in_threadpool(_log_event, sessions, conn, "disconnect", {})


async def _claim(app: Any, conn: Connection) -> None:
    """After ``conn``'s hello committed its claim: make it this process's live socket of
    the participant and close an older one with 4409. Claims are numbered in the order
    they committed (under the row lock), so two hellos whose answers arrive here in the
    other order still leave the later claim standing."""
    if conn.claim == 0:
        return  # nothing was claimed (the participant has nothing left to play)
    live_sockets: dict[str, Connection] = app.state.live_sockets
    current = live_sockets.get(conn.participant.id)
    if current is conn:
        return
    if current is not None and current.claim > conn.claim:
        await _close_superseded(app, conn)  # a later claim got here first
        return
    live_sockets[conn.participant.id] = conn
    if current is not None and not current.superseded:
        await _close_superseded(app, current)


async def _close_superseded(app: Any, conn: Connection) -> None:
    conn.superseded = True
    if conn.websocket is not None:
        try:
            await conn.websocket.close(
                code=CLOSE_SUPERSEDED, reason="superseded by a newer connection"
            )
        except Exception:
            # It is closed already (the client left first): uvicorn raises its
            # ClientDisconnected, Starlette a RuntimeError. Must not reach the caller,
            # which may be the newer socket's handler.
            pass
    try:
        await run_in_threadpool(_log_event, app.state.sessions, conn, "superseded", {})
    except Exception:  # the event is a note; the newer socket must not fail for it
        logger.exception(
            "could not log the superseded event of participant %s", conn.participant.id
        )


async def _close_excluded(conn: Connection, message: str) -> None:
    """Tell a socket of an excluded participant why, and close it with 4403."""
    conn.superseded = True  # its own handler must not answer or reconnect any more
    if conn.websocket is None:
        return
    try:
        await conn.websocket.send_text(
            json.dumps({"type": "error", "code": "excluded", "message": message})
        )
        await conn.websocket.close(
            code=CLOSE_EXCLUDED, reason="excluded by the study's refresh policy"
        )
    except Exception:
        pass  # closed already: the page will find the participant abandoned on reload


def _log_event(
    sessions: Any, conn: Connection, kind: str, data: dict[str, Any], client_ms: float | None = None
) -> None:
    with sessions() as s:
        Repository(s).insert_event(
            Event(
                participant_id=conn.participant.id,
                episode_id=conn.episode.id if conn.episode is not None else None,
                kind=kind,
                payload=data,
                client_time_ms=client_ms,
            )
        )
        s.commit()


async def _handle(
    conn: Connection, raw: str, app: Any, cache: EngineCache, total: int
) -> list[dict[str, Any]]:
    try:
        msg = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise FrameError("bad_json", f"not JSON: {exc.msg} at {exc.pos}") from None
    if not isinstance(msg, dict):
        raise FrameError("bad_json", "a frame must be a JSON object")
    kind = msg.get("type")
    if kind == "ping":
        return [{"type": "pong", "nonce": msg.get("nonce")}]
    if kind == "hello":
        frames = await run_in_threadpool(_hello, conn, msg, app, cache, total)
        await _claim(app, conn)
        return frames
    if kind == "key":
        return await _key(conn, msg, app, cache, total)
    if kind == "event":
        ev = _field(msg, "kind", str, f"one of {', '.join(CLIENT_EVENTS)}")
        if ev not in CLIENT_EVENTS:
            raise FrameError("bad_field", f"event kind {ev!r}; valid: {', '.join(CLIENT_EVENTS)}")
        raw_data = msg.get("data")
        data: dict[str, Any] = raw_data if isinstance(raw_data, dict) else {}
        client_ms = msg.get("client_ms") if isinstance(msg.get("client_ms"), int | float) else None
        await run_in_threadpool(_log_event, app.state.sessions, conn, ev, data, client_ms)
        return []
    raise FrameError("unknown_type", f"unknown frame type {kind!r}; valid: hello, key, event, ping")


def _hello(
    conn: Connection,
    msg: dict[str, Any],
    app: Any,
    cache: EngineCache,
    total: int,
    *,
    internal: bool = False,
) -> list[dict[str, Any]]:
    """A client's ``hello`` (claims the participant for ``conn``), or with ``internal``
    the server's own move to the next trial after a trial ended on ``conn`` (which must
    still hold the claim: a newer socket may have claimed the participant meanwhile)."""
    last_ack = msg.get("last_ack", -1)
    if isinstance(last_ack, bool) or not isinstance(last_ack, int):
        raise FrameError("bad_field", f"field 'last_ack' must be an integer, got {last_ack!r}")
    reload = msg.get("reload", False)
    if not isinstance(reload, bool):
        raise FrameError("bad_field", f"field 'reload' must be true or false, got {reload!r}")
    study = app.state.study
    with app.state.sessions() as s:
        repo = Repository(s)
        participant = repo.lock_participant(conn.participant.id)
        assert participant is not None
        if internal and participant.live_socket != conn.socket_id:
            raise Superseded()
        if participant.status == "consented":
            try:
                advance(s, participant, "started")
            except BadTransition:
                pass  # another connection moved it first
        if participant.status == "completed" and next_episode(s, study, participant, cache) is None:
            return [_state_frame(Connection(participant), cache, total)]
        if participant.status not in ("started",):
            raise FrameError(
                "not_playing", f"participant is {participant.status}: there is nothing to play"
            )
        episode = next_episode(s, study, participant, cache)
        if episode is None:  # every trial played: on to the survey
            advance(s, participant, "completed")
            conn.episode, conn.live = None, None
            s.commit()
            return [_state_frame(conn, cache, total)]
        restarted = False
        if reload and study.refresh_policy != "resume":
            again = _apply_refresh_policy(s, study.refresh_policy, participant, episode)
            restarted, episode = again is not episode, again
        if not internal:  # the claim every key checks, numbered in commit order
            participant.socket_claims += 1
            participant.live_socket = conn.socket_id
            claim = participant.socket_claims
        live, last = rebuild(s, episode, cache)
        if (last >= 0 or last_ack >= 0) and not restarted:  # a restart logged its own event
            repo.insert_event(
                Event(
                    participant_id=participant.id,
                    episode_id=episode.id,
                    kind="reconnect",
                    payload={"last_ack": last_ack, "stored": last, "reload": reload},
                )
            )
        s.commit()
    if not internal:
        conn.claim = claim
    conn.episode, conn.live, conn.expected = episode, live, last + 1
    frames = [_state_frame(conn, cache, total)]
    if last >= 0:
        frames.append({"type": "ack", "seq": last})
    return frames


def _apply_refresh_policy(
    s: Any, policy: str, participant: Participant, episode: Episode
) -> Episode:
    """A page reload in the middle of ``episode`` (it has stored keys): ``restart_trial``
    keeps it as a ``restarted`` attempt and opens the next; ``exclude`` ends the
    participant's part (a practice round is restarted instead: it is not data)."""
    repo = Repository(s)
    n_steps = repo.count_steps(episode.id)
    if n_steps == 0:
        return episode  # nothing played yet: nothing to restart
    if policy == "restart_trial" or (policy == "exclude" and episode.practice):
        again = restart_episode(s, episode)
        repo.insert_event(
            Event(
                participant_id=participant.id,
                episode_id=episode.id,
                kind="restart",
                payload={"steps": n_steps, "attempt": again.attempt, "next_episode": again.id},
            )
        )
        return again
    close_episode(s, episode, "excluded")
    advance(s, participant, "abandoned")
    participant.live_socket = None
    repo.insert_event(
        Event(
            participant_id=participant.id,
            episode_id=episode.id,
            kind="exclude",
            payload={"steps": n_steps, "reason": "reload during a trial"},
        )
    )
    s.commit()
    raise Excluded(EXCLUDED_MESSAGE)


async def _key(
    conn: Connection, msg: dict[str, Any], app: Any, cache: EngineCache, total: int
) -> list[dict[str, Any]]:
    seq = _field(msg, "seq", int, "an integer >= 0")
    name = _field(msg, "key", str, f"one of {', '.join(INPUT_NAMES)}")
    if name not in _KEYS:
        raise FrameError(
            "bad_field", f"unknown key {name!r}; valid: {', '.join(INPUT_NAMES)}", seq=seq
        )
    client_ms = msg.get("client_ms")
    if isinstance(client_ms, bool) or not isinstance(client_ms, int | float | None):
        raise FrameError("bad_field", "field 'client_ms' must be a number", seq=seq)
    if conn.episode is None or conn.live is None:
        raise FrameError("hello_first", "send hello before keys", seq=seq)
    if seq < conn.expected:
        return await run_in_threadpool(_replay_step, app, conn, seq)
    if seq > conn.expected:
        raise FrameError(
            "seq_gap",
            f"key {seq} arrived before key {conn.expected}; re-send from {conn.expected}",
            seq=seq,
            expected=conn.expected,
        )
    if conn.live.done:
        raise FrameError("episode_over", "the trial has ended", seq=seq)
    now = time.monotonic()
    interval = app.state.settings.min_key_interval_ms / 1000.0
    if now - conn.last_key_at < interval:
        raise FrameError(
            "too_fast",
            f"keys must be at least {app.state.settings.min_key_interval_ms} ms apart",
            seq=seq,
        )
    conn.last_key_at = now
    return await run_in_threadpool(_apply, app, conn, seq, _KEYS[name], client_ms, cache, total)


def _step_frame(
    seq: int,
    effect: int,
    action: int,
    state_after: int,
    live: LiveEpisode,
    done: bool,
    reached: bool,
) -> dict[str, Any]:
    x, y, mode = live.world.coords(state_after)
    return {
        "type": "step",
        "seq": seq,
        "effect": EFFECT_NAMES[effect],
        "action": ACTION_NAMES[action],
        "x": x,
        "y": y,
        "mode": "HV"[mode],
        "done": done,
        "reached": reached,
    }


def _apply(
    app: Any,
    conn: Connection,
    seq: int,
    key: int,
    client_ms: float | None,
    cache: EngineCache,
    total: int,
) -> list[dict[str, Any]]:
    assert conn.episode is not None
    assert conn.live is not None
    live = conn.live
    try:
        with app.state.sessions() as s:
            # The stored row, never our cached copy: writing a stale copy back (merge)
            # reopened a finished trial when two sockets of one participant overlapped.
            participant = Repository(s).lock_participant(conn.participant.id)
            if participant is None or participant.live_socket != conn.socket_id:
                raise Superseded()
            episode = s.get(Episode, conn.episode.id)
            if episode is None:
                raise LookupError(f"episode {conn.episode.id} vanished")
            if Repository(s).count_steps(episode.id) != live.t or episode.outcome != "running":
                # Another socket of this participant moved the episode on (a reconnect
                # racing the old socket's last key): catch up from the database first.
                live, last = rebuild(s, episode, cache)
                over = live.done or episode.outcome != "running"
                s.expunge(episode)  # keep it readable after this session, never reloaded
                conn.live, conn.episode, conn.expected = live, episode, last + 1
                resynced = True  # answered below, once this session let go of the database
            else:
                resynced, over = False, False
                played = play_key(s, episode, live, seq=seq, key=key, client_ms=client_ms)
                rec = played.record
                if rec.done:
                    finish(s, episode, reached=rec.reached)
                s.commit()
    except Superseded:
        raise
    except Exception:
        # Nothing was stored: the engine state must not run ahead of the database.
        conn.live = None
        conn.episode = None
        raise
    if resynced:
        if seq < conn.expected:
            return _replay_step(app, conn, seq)
        if over:
            raise FrameError("episode_over", "the trial has ended", seq=seq)
        return _apply(app, conn, seq, key, client_ms, cache, total)
    conn.expected = seq + 1
    frames = [
        _step_frame(seq, rec.effect, rec.action, rec.state_after, live, rec.done, rec.reached),
        {"type": "ack", "seq": seq},
    ]
    if rec.done:
        frames += _hello(conn, {"last_ack": -1}, app, cache, total, internal=True)
    return frames


def _replay_step(app: Any, conn: Connection, seq: int) -> list[dict[str, Any]]:
    """A key already stored (re-sent after a reconnect): answer it from the database."""
    assert conn.episode is not None
    assert conn.live is not None
    with app.state.sessions() as s:
        steps = {st.seq: st for st in Repository(s).list_steps(conn.episode.id)}
    st = steps.get(seq)
    if st is None:
        raise FrameError("seq_repeat", f"key {seq} belongs to an earlier trial", seq=seq)
    reached = conn.live.reached and seq == max(steps)
    return [
        _step_frame(
            seq,
            st.effect,
            st.action,
            st.state_after,
            conn.live,
            conn.live.done and seq == max(steps),
            reached,
        ),
        {"type": "ack", "seq": seq},
    ]
