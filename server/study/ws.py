"""The game's websocket (docs/protocol.md): parse a frame, call the game, send the answer.

The rules are in :mod:`server.study.game`, the frames and codes in
:mod:`server.study.protocol`, storage in :mod:`server.study.writer`. Each socket runs
two tasks in one task group: one receives frames, one answers them and the signals of
the writer and the claim watch (an ack, a failed write, a lost claim), in order, from
one queue. Keys are applied on the event loop (microseconds); units of work run in the
thread pool.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

from fastapi import APIRouter, WebSocket
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from server.config import Settings
from server.runtime import Runtime
from server.study.claims import Lost
from server.study.game import EXCLUDED_MESSAGE, BadToken, Conn, Excluded, Game, Superseded
from server.study.protocol import (
    Close,
    ErrorCode,
    ErrorFrame,
    EventFrame,
    FrameError,
    Hello,
    KeyFrame,
    Pong,
    ServerFrame,
    encode,
    parse_client_frame,
)
from server.study.writer import Failed, Fenced, Stored

router = APIRouter()
logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class _Frame:
    text: str | None  # None: a binary frame


@dataclass(frozen=True, slots=True)
class _Gone:
    timed_out: bool = False


class _Closing(Exception):
    def __init__(self, code: Close, reason: str, error: ErrorFrame | None = None) -> None:
        super().__init__(reason)
        self.code, self.reason, self.error = code, reason, error


@router.websocket("/ws")
async def play_socket(websocket: WebSocket) -> None:
    runtime: Runtime = websocket.app.state.runtime
    await websocket.accept()
    if runtime.game is None:
        await websocket.close(code=Close.TRY_AGAIN, reason="the server is not ready")
        return
    game, loop = runtime.game, asyncio.get_running_loop()
    inbox: asyncio.Queue[object] = asyncio.Queue()

    def post(signal: object) -> None:  # from any thread: the writer's, the watch's, ours
        loop.call_soon_threadsafe(inbox.put_nowait, signal)

    conn = Conn(post=post)
    try:
        async with asyncio.TaskGroup() as group:
            receiver = group.create_task(_receive(websocket, runtime.settings, conn, inbox))
            await _serve(websocket, game, runtime.settings, conn, inbox)
            receiver.cancel()
    finally:
        conn.closed = True
        game.sockets.remove(conn)
        game.log(conn, "disconnect", {})


async def _receive(
    ws: WebSocket, settings: Settings, conn: Conn, inbox: asyncio.Queue[object]
) -> None:
    """Frames into the queue until the client goes or stays silent too long."""
    while True:
        limit = settings.idle_timeout_seconds if conn.claim else settings.hello_timeout_seconds
        try:
            message = await asyncio.wait_for(ws.receive(), limit)
        except TimeoutError:
            inbox.put_nowait(_Gone(timed_out=True))
            return
        if message["type"] == "websocket.disconnect":
            inbox.put_nowait(_Gone())
            return
        inbox.put_nowait(_Frame(message.get("text")))


async def _serve(
    ws: WebSocket, game: Game, settings: Settings, conn: Conn, inbox: asyncio.Queue[object]
) -> None:
    budget, last = 2 * settings.max_frames_per_second, time.monotonic()
    try:
        while True:
            item = await inbox.get()
            if isinstance(item, _Gone):
                if item.timed_out and not conn.claim:
                    error = FrameError(ErrorCode.HELLO_TIMEOUT, "no hello in time").frame()
                    raise _Closing(Close.IDLE, "no hello in time", error)
                if item.timed_out:
                    raise _Closing(Close.IDLE, "no frame in time")
                return
            if conn.closed:
                continue  # excluded or superseded: nothing more is answered
            if isinstance(item, _Frame):
                now = time.monotonic()
                budget = min(
                    2 * settings.max_frames_per_second,
                    budget + (now - last) * settings.max_frames_per_second,
                )
                last = now
                if budget < 1:
                    await _send(ws, [FrameError(ErrorCode.RATE_LIMITED, "too many frames").frame()])
                    continue
                budget -= 1
                await _send(ws, await _answer(game, conn, item.text, settings))
            else:
                await _send(ws, await _signal(game, conn, item))
    except _Closing as close:
        conn.closed = True
        await _close(ws, close.code, close.reason, close.error)
    except Superseded:
        await _lost(ws, game, conn, "superseded")
    except WebSocketDisconnect:
        return
    except Exception:
        logger.exception("game socket of participant %s failed", conn.participant_id)
        await _close(ws, Close.SERVER_ERROR, "server error: reconnect")


async def _answer(
    game: Game, conn: Conn, text: str | None, settings: Settings
) -> list[ServerFrame]:
    if text is None:
        raise _Closing(
            Close.UNSUPPORTED,
            "binary frame",
            FrameError(ErrorCode.BINARY, "send text frames").frame(),
        )
    if len(text) * 4 > settings.max_frame_bytes and len(text.encode()) > settings.max_frame_bytes:
        raise _Closing(
            Close.TOO_LARGE,
            "frame too large",
            FrameError(
                ErrorCode.TOO_LARGE, f"a frame is at most {settings.max_frame_bytes} bytes"
            ).frame(),
        )
    try:
        frame = parse_client_frame(text)
        if isinstance(frame, KeyFrame):
            answer = game.key(conn, frame)
            return (
                answer if answer is not None else await run_in_threadpool(game.old_key, conn, frame)
            )
        if isinstance(frame, Hello):
            return await _hello(game, conn, frame)
        if isinstance(frame, EventFrame):
            game.event(conn, frame)
            return []
        return [Pong(nonce=frame.nonce)]
    except FrameError as exc:
        return [exc.frame()]


async def _hello(game: Game, conn: Conn, frame: Hello) -> list[ServerFrame]:
    try:
        pid = game.authenticate(conn, frame.token)
        if not conn.claim and game.sockets.full(pid, conn):
            error = FrameError(
                ErrorCode.TOO_MANY_SOCKETS, "too many open sockets of this participant"
            )
            raise _Closing(Close.TOO_MANY, "too many sockets", error.frame())
        game.sockets.add(pid, conn)
        frames = await run_in_threadpool(game.hello, conn, frame, pid)
    except BadToken as exc:
        raise _Closing(
            Close.BAD_TOKEN, "bad token", FrameError(ErrorCode.BAD_TOKEN, str(exc)).frame()
        ) from None
    except Excluded as exc:
        for other in game.sockets.others(conn.participant_id or "", conn):
            other.post(Lost("excluded"))
        raise _Closing(
            Close.EXCLUDED, "excluded", FrameError(ErrorCode.EXCLUDED, str(exc)).frame()
        ) from None
    game.sockets.claimed(conn)
    return frames


async def _signal(game: Game, conn: Conn, signal: object) -> list[ServerFrame]:
    if isinstance(signal, Stored):
        frames = game.stored(conn, signal.episode_id, signal.seq)
        if game.trial_over(conn):
            frames += await run_in_threadpool(game.next_trial, conn)
        return frames
    if isinstance(signal, Failed):
        return await run_in_threadpool(game.resync, conn)
    if isinstance(signal, Fenced | Lost):
        if signal.reason == "excluded":
            error = FrameError(ErrorCode.EXCLUDED, EXCLUDED_MESSAGE).frame()
            raise _Closing(Close.EXCLUDED, "excluded", error)
        if signal.reason == "retired":
            error = FrameError(
                ErrorCode.BAD_TOKEN, "session token was replaced by a newer one"
            ).frame()
            raise _Closing(Close.BAD_TOKEN, "token retired", error)
        raise Superseded()
    return []


async def _send(ws: WebSocket, frames: list[ServerFrame]) -> None:
    for frame in frames:
        await ws.send_text(encode(frame))


async def _lost(ws: WebSocket, game: Game, conn: Conn, reason: str) -> None:
    if not conn.closed:
        conn.closed = True
        game.log(conn, "superseded", {"reason": reason})
    await _close(ws, Close.SUPERSEDED, "superseded by a newer connection")


async def _close(ws: WebSocket, code: Close, reason: str, error: ErrorFrame | None = None) -> None:
    try:
        if error is not None:
            await ws.send_text(encode(error))
        await ws.close(code=int(code), reason=reason)
    except Exception:  # the client left first (uvicorn's ClientDisconnected, RuntimeError)
        logger.debug("socket closed before our close (%s)", code.name)
