"""A delay on the link: a loopback TCP proxy that holds every byte for half a round trip
in each direction, so that a browser or a client on this machine talks to a server as a
worker ``rtt_ms`` away does (HTTP, websockets: anything over TCP).

    with DelayProxy(server_port, rtt_ms=150) as proxy:
        page.goto(f"{proxy.url}/?workerId=...")

Bytes keep their order and their timing relative to each other: each chunk read is
written to the other side ``rtt_ms / 2`` after it was read (none sooner, FIFO per
direction), with no limit on bandwidth. A side that closes (EOF) is closed on the other
side after the same delay. Only production code's tests and the browser tests need it:
the load benchmark delays in its own client instead (benchmarks/load.py ``--rtt-ms``).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections import deque
from types import TracebackType

__all__ = ["DelayProxy"]

CHUNK = 65_536


class DelayProxy:
    """A proxy on ``127.0.0.1:port`` (a free port unless given) to ``target``, running
    on an event loop in a thread of its own from ``__enter__`` to ``__exit__``.
    ``connections`` counts the connections accepted."""

    def __init__(
        self,
        target_port: int,
        *,
        rtt_ms: float,
        target_host: str = "127.0.0.1",
        port: int = 0,
    ) -> None:
        if not rtt_ms >= 0:
            raise ValueError(f"rtt_ms must be >= 0, got {rtt_ms}")
        self.target = (target_host, target_port)
        self.delay_s = rtt_ms / 2000.0
        self.port = port
        self.connections = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._tasks: set[asyncio.Task[None]] = set()
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> DelayProxy:
        self._thread = threading.Thread(target=self._run, name="delay-proxy", daemon=True)
        self._thread.start()
        self._started.wait(10)
        if self._error is not None:
            raise RuntimeError(f"the delay proxy did not start: {self._error}")
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        loop = self._loop
        if loop is not None and loop.is_running():
            loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(10)

    # --- the loop's thread ----------------------------------------------------------------

    def _run(self) -> None:
        loop = self._loop = asyncio.new_event_loop()
        try:
            self._server = loop.run_until_complete(
                asyncio.start_server(self._accept, "127.0.0.1", self.port)
            )
            self.port = self._server.sockets[0].getsockname()[1]
        except OSError as exc:
            self._error = exc
            self._started.set()
            loop.close()
            return
        self._started.set()
        try:
            loop.run_forever()
        finally:
            self._server.close()
            for task in list(self._tasks):
                task.cancel()
            with contextlib.suppress(Exception):
                loop.run_until_complete(asyncio.gather(*self._tasks, return_exceptions=True))
            loop.close()

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.target)
        except OSError:
            writer.close()
            return
        task = asyncio.ensure_future(self._connection(reader, writer, up_reader, up_writer))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _connection(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        up_reader: asyncio.StreamReader,
        up_writer: asyncio.StreamWriter,
    ) -> None:
        """Both directions until both have closed; then both sockets are closed."""
        try:
            await asyncio.gather(self._pipe(reader, up_writer), self._pipe(up_reader, writer))
        finally:
            for w in (writer, up_writer):
                with contextlib.suppress(Exception):
                    w.close()

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """One direction: every chunk read goes out ``delay_s`` later, in order."""
        loop = asyncio.get_running_loop()
        due: deque[tuple[float, bytes | None]] = deque()
        ready = asyncio.Event()

        async def deliver() -> None:
            while True:
                while not due:
                    ready.clear()
                    await ready.wait()
                at, data = due.popleft()
                wait = at - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                if data is None:  # the other side closed: close this one
                    with contextlib.suppress(OSError, RuntimeError):
                        if writer.can_write_eof():
                            writer.write_eof()
                        else:
                            writer.close()
                    return
                writer.write(data)
                with contextlib.suppress(ConnectionError):
                    await writer.drain()

        sender = asyncio.ensure_future(deliver())
        try:
            while True:
                try:
                    data = await reader.read(CHUNK)
                except ConnectionError:
                    data = b""
                due.append((loop.time() + self.delay_s, data or None))
                ready.set()
                if not data:
                    break
            await sender
        finally:
            sender.cancel()
