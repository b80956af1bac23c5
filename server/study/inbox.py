"""A socket's queue of frames and signals, lighter than :class:`asyncio.Queue`.

Every key passes through it twice (the frame, then the writer's ack), so its cost is
paid about 4,000 times a second under load: one future per wait instead of a queue's
getters, wake-up bookkeeping and loop checks. One consumer (the socket's serving task);
producers on the same loop (the receiving task, the writer's callback, the claim watch's).
"""

from __future__ import annotations

import asyncio
from collections import deque


class Inbox:
    """FIFO of objects: :meth:`put` from the loop (never blocks), :meth:`get` awaits."""

    __slots__ = ("_items", "_waiter")

    def __init__(self) -> None:
        self._items: deque[object] = deque()
        self._waiter: asyncio.Future[None] | None = None

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: object) -> None:
        self._items.append(item)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    async def get(self) -> object:
        while not self._items:
            waiter = asyncio.get_running_loop().create_future()
            self._waiter = waiter
            try:
                await waiter
            finally:
                self._waiter = None
        return self._items.popleft()
