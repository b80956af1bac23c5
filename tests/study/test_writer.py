"""The keypress writer's delivery of a batch's signals (server/study/writer.py)."""

from __future__ import annotations

import asyncio
import threading

from server.study.game import Conn
from server.study.writer import Stored, _tell


def test_a_batch_reaches_each_socket_on_its_loop_in_one_callback() -> None:
    loop = asyncio.new_event_loop()
    got: list[tuple[str, object]] = []
    callbacks = 0
    original = loop.call_soon_threadsafe

    def counting(*args: object) -> object:
        nonlocal callbacks
        callbacks += 1
        return original(*args)  # type: ignore[arg-type]

    loop.call_soon_threadsafe = counting  # type: ignore[method-assign,assignment]
    a = Conn(loop=loop, deliver=lambda signal: got.append(("a", signal)))
    b = Conn(loop=loop, deliver=lambda signal: got.append(("b", signal)))
    posted: list[object] = []
    c = Conn(post=posted.append)  # no loop: told through post, as before
    signals: list[tuple[Conn, object]] = [
        (a, Stored("e1", 3)),
        (b, Stored("e2", 7, opened=True)),
        (c, Stored("e3", 0)),
    ]
    thread = threading.Thread(target=_tell, args=(signals,))  # from the writer's thread
    thread.start()
    thread.join()
    loop.run_until_complete(asyncio.sleep(0))
    loop.close()
    assert callbacks == 1
    assert got == [("a", Stored("e1", 3)), ("b", Stored("e2", 7, opened=True))]
    assert posted == [Stored("e3", 0)]


def test_a_closed_loop_does_not_stop_the_other_deliveries() -> None:
    closed = asyncio.new_event_loop()
    closed.close()
    posted: list[object] = []
    dead = Conn(loop=closed, deliver=lambda signal: None)
    alive = Conn(post=posted.append)
    _tell([(dead, Stored("e1", 1)), (alive, Stored("e2", 2))])  # must not raise
    assert posted == [Stored("e2", 2)]
