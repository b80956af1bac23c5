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
import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import ParamSpec, TypeVar

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect

from server.config import Settings
from server.observability import GAME_SOCKETS, observe_acks
from server.runtime import Runtime
from server.study.conn import Closing, Conn
from server.study.game import Game
from server.study.inbox import Inbox
from server.study.protocol import (
    Close,
    ErrorCode,
    EventFrame,
    FrameError,
    Hello,
    Inputs,
    KeyFrame,
    Outgoing,
    Pong,
    encode,
    parse_client_frame,
)
from server.study.writer import Failed

router = APIRouter()
P = ParamSpec("P")
T = TypeVar("T")
logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class _Frame:
    text: str | None  # None: a binary frame
    at: float = 0.0  # when it arrived (perf_counter): the ack latency metric


@dataclass(frozen=True, slots=True)
class _Gone:
    timed_out: bool = False


@router.websocket("/ws")
async def play_socket(websocket: WebSocket) -> None:
    runtime: Runtime = websocket.app.state.runtime
    await websocket.accept()  # then 4401 for a bad token: a browser sees the code
    if runtime.game is None:
        await websocket.close(code=Close.TRY_AGAIN, reason="the server is not ready")
        return
    game, loop = runtime.game, asyncio.get_running_loop()
    inbox = Inbox()
    conn = Conn(loop=loop, deliver=inbox.put)  # conn.post: from any thread
    GAME_SOCKETS.inc()
    try:
        async with asyncio.TaskGroup() as group:
            receiver = group.create_task(_receive(websocket, runtime.settings, conn, inbox))
            await _serve(websocket, game, conn, inbox)
            receiver.cancel()
    finally:
        GAME_SOCKETS.dec()
        conn.closed = True
        game.sockets.remove(conn)
        game.log(conn, "disconnect", {})


async def _receive(ws: WebSocket, settings: Settings, conn: Conn, inbox: Inbox) -> None:
    """Frames into the queue until the client goes, or sends no ``hello`` in time, or
    (after its hello, however long its answer took) stays silent too long. One timeout,
    moved at most once a second (not a task per frame, as ``wait_for`` makes, nor a
    timer moved per frame): one that fires early is renewed from the last frame."""
    loop = asyncio.get_running_loop()
    start = last = moved = loop.time()
    while True:
        idle = last + settings.idle_timeout_seconds
        try:
            async with asyncio.timeout_at(
                idle if conn.greeted else start + settings.hello_timeout_seconds
            ) as deadline:
                while True:
                    message = await ws.receive()
                    if message["type"] == "websocket.disconnect":
                        inbox.put(_Gone())
                        return
                    inbox.put(_Frame(message.get("text"), time.perf_counter()))
                    last = loop.time()
                    if conn.greeted and last - moved >= 1.0:
                        deadline.reschedule(last + settings.idle_timeout_seconds)
                        moved = last
        except TimeoutError:
            if conn.greeted and loop.time() < last + settings.idle_timeout_seconds:
                continue  # the hello deadline passed after the hello: now the idle one
            inbox.put(_Gone(timed_out=True))
            return


async def _serve(ws: WebSocket, game: Game, conn: Conn, inbox: Inbox) -> None:
    """Answer frames and signals in order until the socket closes."""
    try:
        while True:
            item = await inbox.get()
            if isinstance(item, _Gone):
                if item.timed_out and not conn.greeted:
                    raise Closing(ErrorCode.HELLO_TIMEOUT, "no hello in time", Close.IDLE)
                if item.timed_out:
                    raise Closing(None, "no frame in time", Close.IDLE)
                return
            if conn.closed:
                continue  # excluded or superseded: nothing more is answered
            if isinstance(item, _Frame):
                if not game.check(conn, item.text):
                    item = FrameError(ErrorCode.RATE_LIMITED, "too many frames: wait a second")
                    await _send(ws, [item.frame()])
                    continue
                assert item.text is not None
                conn.arrived = item.at
                frames = await _answer(game, conn, item.text)
            elif isinstance(item, Failed):
                frames = await _unit(game, game.resync, conn)
            else:
                frames = game.signal(conn, item)
            if game.trial_over(conn):
                frames += await _unit(game, game.next_trial, conn)
            await _send(ws, frames)
            if conn.acking:  # the acks of these keys are sent
                observe_acks(conn.acking)
    except Closing as close:
        if not conn.closed and close.event is not None:
            game.log(conn, close.event, {})
        conn.closed = True
        await _close(ws, close)
    except WebSocketDisconnect:
        return
    except Exception:
        logger.exception("game socket of participant %s failed", conn.participant_id)
        await _close(ws, Closing(None, "server error: reconnect", Close.SERVER_ERROR))


async def _answer(game: Game, conn: Conn, text: str) -> list[Outgoing]:
    try:
        frame = parse_client_frame(text)
        if isinstance(frame, KeyFrame):
            answer = game.key(conn, frame)
            if answer is None:  # a key of an earlier episode: answered from the database
                answer = await _unit(game, game.old_key, conn, frame)
            return answer
        if isinstance(frame, Hello):
            participant_id = game.admit(conn, frame)
            frames = await _unit(game, game.hello, conn, frame, participant_id)
            game.sockets.claimed(conn)  # on the loop: the registry is the loop's
            return frames
        if isinstance(frame, EventFrame):
            game.event(conn, frame)
            return []
        if isinstance(frame, Inputs):
            if not game.inputs(conn, frame):  # an episode this socket has not seen
                await _unit(game, game.check_episode, conn, frame)
            return []  # ``logged`` follows from the writer
        return [Pong(nonce=frame.nonce)]
    except FrameError as exc:
        return [exc.frame()]


async def _unit(game: Game, fn: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """A unit of work on the game's own few threads (``game_threads``), not the 40 of
    the default pool: every runnable thread takes GIL time from the event loop."""
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(game.pool, functools.partial(fn, *args, **kwargs))


async def _send(ws: WebSocket, frames: list[Outgoing]) -> None:
    for frame in frames:
        await ws.send_text(encode(frame))


async def _close(ws: WebSocket, close: Closing) -> None:
    try:
        if close.error is not None:
            await ws.send_text(encode(close.error))
        await ws.close(code=int(close.code), reason=str(close)[:120])
    except Exception:  # the client left first (uvicorn's ClientDisconnected, RuntimeError)
        logger.debug("socket closed before our close (%s)", close.code.name)
