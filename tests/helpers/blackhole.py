"""A loopback TCP proxy that can lose the network, for browser tests without an offline switch.

``Blackhole(("127.0.0.1", port))`` listens on a free loopback port of its own and
forwards every connection to the target, byte for byte, both ways. ``offline()``
models a network outage of the kind a page must notice by itself, a Wi-Fi that is
still "up" but carries nothing (the browser's ``offline`` event does not fire):

- on the connections already forwarded, no byte goes either way: the proxy stops
  reading them, so what the browser or the server sends waits in the sockets' buffers
  (TCP's flow control holds it, as a dead link's retransmissions would) and is
  delivered, in order and once, when the network is back. Nothing is reset or closed:
  a stalled link, not a dropped one. When ``offline()`` returns no further byte is
  forwarded, not even one read just before (it is held until ``online()``);
- a new connection is accepted and then held: never forwarded, never answered. That
  is what a connection attempt into a dead link looks like from the browser: the
  socket never gets anywhere (a page's WebSocket stays ``CONNECTING``) until the
  browser's own timeout, rather than failing at once. A refusal (RST) would model an
  interface the OS knows is down instead, and that case is the one in which the
  browser does say ``offline``. (A real SYN into a dead link is not even answered; a
  user-space proxy cannot hold a loopback handshake open, and the kernel completes it
  from the listen backlog anyway, so "accepted, then silence" is the nearest.)

``online()`` forwards again on the old connections (what they held flows now) and
closes every connection accepted while offline, as a connection attempt that timed
out during the outage is gone when the network returns; new connections are forwarded
as usual.

Standard library only: one accepting thread and two pumping threads per connection,
every wait bounded (``POLL_S``), at most ``max_connections`` open at once (more are
closed at once). ``close()`` (or the end of a ``with`` block) stops and joins them all.
"""

from __future__ import annotations

import contextlib
import select
import socket
import threading
import time
from types import TracebackType

__all__ = ["Blackhole"]

POLL_S = 0.02  # every wait of every thread wakes up this often to check for a close
SEND_TIMEOUT_S = 5.0  # a peer that takes nothing for this long ends its connection
CHUNK = 65536


class _Link:
    """One forwarded connection: the browser's side and the target's."""

    def __init__(self, client: socket.socket, upstream: socket.socket) -> None:
        self.client = client
        self.upstream = upstream
        self.threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._eof = 0
        self.closed = False

    def half_closed(self) -> bool:
        """One direction ended; True when both have (the link is then closed)."""
        with self._lock:
            self._eof += 1
            done = self._eof >= 2
        if done:
            self.close()
        return done

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
        for s in (self.client, self.upstream):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()


class Blackhole:
    """A TCP proxy on ``host`` (a free port) to ``target`` that can go offline (above)."""

    def __init__(
        self,
        target: tuple[str, int],
        *,
        host: str = "127.0.0.1",
        max_connections: int = 64,
    ) -> None:
        self.target = target
        self.max_connections = max_connections
        self._listener = socket.create_server((host, 0))
        self._listener.setblocking(False)
        self.host = host
        self.port: int = self._listener.getsockname()[1]
        self._closing = threading.Event()
        self._online = threading.Event()
        self._online.set()
        self._lock = threading.Condition()
        self._sending = 0  # pump threads forwarding a chunk right now
        self._links: list[_Link] = []
        self._held: list[socket.socket] = []  # accepted while offline: never forwarded
        self.accepted = 0  # connections forwarded, in all
        self.held = 0  # connections accepted while offline (closed at online()), in all
        self.refused = 0  # connections closed at once: max_connections were open
        self.errors: list[str] = []  # upstream connects that failed
        self._acceptor = threading.Thread(target=self._accept, name="blackhole-accept")
        self._acceptor.daemon = True
        self._acceptor.start()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def is_online(self) -> bool:
        return self._online.is_set()

    # --- the switch ---------------------------------------------------------------------

    def offline(self) -> None:
        """Forward nothing from now on; returns once no chunk is being forwarded."""
        with self._lock:
            self._online.clear()
            deadline = time.monotonic() + SEND_TIMEOUT_S + 1.0
            while self._sending and time.monotonic() < deadline:
                self._lock.wait(POLL_S)

    def online(self) -> None:
        """Forward again on the old connections; drop those accepted while offline."""
        with self._lock:
            held, self._held = self._held, []
            self._online.set()
        for s in held:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    # --- stopping -----------------------------------------------------------------------

    def close(self) -> None:
        """Stop accepting, close every connection, join every thread (bounded)."""
        self._closing.set()
        self._online.set()  # wakes the pumps: they see the close at once
        self._acceptor.join(timeout=2)
        with self._lock:
            links, self._links = list(self._links), []
            held, self._held = self._held, []
        for s in held:
            s.close()
        for link in links:
            link.close()
        for link in links:
            for t in link.threads:
                t.join(timeout=2)
        self._listener.close()

    def __enter__(self) -> Blackhole:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- the threads --------------------------------------------------------------------

    def _accept(self) -> None:
        while not self._closing.is_set():
            try:
                ready, _, _ = select.select([self._listener], [], [], POLL_S)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                client, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                return
            client.setblocking(True)
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._links = [link for link in self._links if not link.closed]
                if len(self._links) + len(self._held) >= self.max_connections:
                    self.refused += 1
                    client.close()
                    continue
                if not self._online.is_set():
                    self.held += 1
                    self._held.append(client)
                    continue
            self._forward(client)

    def _forward(self, client: socket.socket) -> None:
        try:
            upstream = socket.create_connection(self.target, timeout=SEND_TIMEOUT_S)
        except OSError as exc:
            self.errors.append(f"connect {self.target}: {exc}")
            client.close()
            return
        upstream.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for s in (client, upstream):
            s.settimeout(SEND_TIMEOUT_S)  # bounds sendall; reads wait in select
        link = _Link(client, upstream)
        for src, dst, name in ((client, upstream, "up"), (upstream, client, "down")):
            t = threading.Thread(target=self._pump, args=(link, src, dst), name=f"blackhole-{name}")
            t.daemon = True
            link.threads.append(t)
        with self._lock:
            self.accepted += 1
            self._links.append(link)
        for t in link.threads:
            t.start()

    def _pump(self, link: _Link, src: socket.socket, dst: socket.socket) -> None:
        """Copy ``src`` to ``dst`` while online; while offline, read nothing."""
        try:
            while not self._closing.is_set() and not link.closed:
                if not self._online.wait(POLL_S):
                    continue  # offline: what src sends waits in its socket
                ready, _, _ = select.select([src], [], [], POLL_S)
                if not ready:
                    continue
                data = src.recv(CHUNK)
                if not data:
                    with contextlib.suppress(OSError):
                        dst.shutdown(socket.SHUT_WR)
                    link.half_closed()
                    return
                if not self._send(dst, data):
                    return
        except (OSError, ValueError):
            link.close()

    def _send(self, dst: socket.socket, data: bytes) -> bool:
        """Forward ``data`` once the proxy is online (at once if it is); False on a close."""
        while True:
            with self._lock:
                if self._online.is_set():
                    self._sending += 1
                    break
            if self._closing.is_set():
                return False
            self._online.wait(POLL_S)  # read before offline() took effect: held until online
        try:
            dst.sendall(data)
        finally:
            with self._lock:
                self._sending -= 1
                self._lock.notify_all()
        return True
