"""The socket's inbox (server/study/inbox.py): order, waiting, cancellation."""

from __future__ import annotations

import asyncio

from server.study.inbox import Inbox


def test_items_come_out_in_order_and_get_waits_for_the_next() -> None:
    async def run() -> list[object]:
        inbox = Inbox()
        inbox.put(1)
        inbox.put(2)
        got = [await inbox.get(), await inbox.get()]
        waiting = asyncio.ensure_future(inbox.get())
        await asyncio.sleep(0)
        assert not waiting.done()  # nothing there: it waits
        asyncio.get_running_loop().call_soon(inbox.put, 3)
        got.append(await asyncio.wait_for(waiting, 1.0))
        return got

    assert asyncio.run(run()) == [1, 2, 3]


def test_a_cancelled_get_loses_nothing() -> None:
    async def run() -> tuple[object, int]:
        inbox = Inbox()
        waiting = asyncio.ensure_future(inbox.get())
        await asyncio.sleep(0)
        inbox.put("a")  # wakes the getter...
        waiting.cancel()  # ...which is cancelled before it runs
        await asyncio.gather(waiting, return_exceptions=True)
        assert waiting.cancelled()
        left = len(inbox)
        return await inbox.get(), left

    assert asyncio.run(run()) == ("a", 1)
