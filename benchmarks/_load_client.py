"""The client process of ``benchmarks/load.py``: many light clients in one asyncio loop.

Run by load.py as ``python benchmarks/_load_client.py SPEC.json``; not a benchmark by
itself. It prints ``ready`` once its imports and key tables are done, reads the start
time (``time.time()``) from stdin, plays, and writes its results to ``SPEC["out"]``.

Each client is one participant speaking docs/protocol.md: ``POST /api/join`` and
``/api/consent`` at its slot in the ramp, then ``/ws``: ``hello`` with the token, keys
numbered per episode from 0, each sent once the previous key's ``step`` arrived and its
time has come (``rate`` keys per second, each interval drawn uniformly within
±``jitter`` of the mean: a human presses the next key after seeing the robot move).
Clients do not think: the key is looked up in a per-map, per-goal table of the
time-optimal key in each state, computed once per process (with a small share of random
keys, so that blocked and wrong-axis moves occur).

The clients must cost little CPU per key, so that on a small machine they are not what
the server's figures measure: the websocket is a minimal RFC 6455 client of its own on
``asyncio.Protocol`` (below: one ``data_received`` callback parses the server's frames
and hands each text frame straight to its client; no task, queue or lock per frame, no
per-message compression), the server's frames are read with ``json.loads`` into plain
dicts, not validated by pydantic, the keys are written as JSON text by hand, the random
draws are Python's (not numpy scalars) and the loop is uvloop's when it is installed.

Latencies are measured per key from its first send to its ``step`` and to the first
``ack`` covering it (acks may cover several keys), for keys first sent inside the
measured window only; the time of a frame is when its bytes were read off the socket
(with ``rtt_ms``, when the link's delay handed them over: every byte each way is held
half the round trip, :class:`_Lag`, so the figures include the round trip).
Every key sent (warm-up, drain and re-sends included) goes to the ledger that load.py
checks against the database.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import os
import random
import resource
import sys
import time
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast
from urllib.parse import urlsplit

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # this checkout's server, not an installed one

import httpx2  # noqa: E402
import numpy as np  # noqa: E402

from server.engine import World, load_map, parse_map  # noqa: E402
from server.engine.world import MOVED, ROTATED  # noqa: E402
from server.study.protocol import KEYS, Close, ErrorCode  # noqa: E402

RANDOM_KEY_SHARE = 0.1  # keys pressed at random instead of from the table
RETRY_LATER = frozenset({ErrorCode.TOO_FAST.value, ErrorCode.RATE_LIMITED.value})
ERROR_CODES = frozenset(code.value for code in ErrorCode)
WRITE_FAILED = ErrorCode.WRITE_FAILED.value
SEQ_GAP = ErrorCode.SEQ_GAP.value
FINAL_CLOSES = frozenset(
    {Close.BAD_TOKEN, Close.EXCLUDED, Close.SUPERSEDED, Close.UNSUPPORTED, Close.TOO_LARGE}
)
MAX_RECONNECTS = 5
RETRY_PAUSE_S = 0.05  # after too_fast / rate_limited, before sending the same key again
LOG_BATCH_S = 1.0  # --input-log: keydowns gathered this long per ``inputs`` frame, as the page
CLOSE_TIMEOUT_S = 2.0  # our close: the longest wait for the server to end the connection


# --- a minimal websocket client (RFC 6455) ------------------------------------------

WS_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
OP_CONT, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
MAX_MESSAGE = 2**20  # a larger message from the server fails the connection (1009)
MAX_HANDSHAKE = 16_384  # bytes of the server's upgrade answer
NO_STATUS = 1005  # a close frame without a code
ABNORMAL = 1006  # no close frame: the connection was lost (or failed by us)
_rand32 = random.Random().getrandbits  # masking keys: per frame, not secret


class _Lag:
    """A delay on the link, in the client (benchmarks/load.py ``--rtt-ms``): each item
    put is handed to ``deliver`` ``delay`` seconds later, in order (one timer at a time,
    for the oldest)."""

    def __init__(
        self, loop: asyncio.AbstractEventLoop, delay: float, deliver: Callable[[Any], None]
    ) -> None:
        self.loop, self.delay, self.deliver = loop, delay, deliver
        self.queue: deque[tuple[float, Any]] = deque()
        self.handle: asyncio.TimerHandle | None = None

    def put(self, item: Any) -> None:
        self.queue.append((self.loop.time() + self.delay, item))
        if self.handle is None:
            self.handle = self.loop.call_at(self.queue[0][0], self._fire)

    def _fire(self) -> None:
        self.handle = None
        now = self.loop.time()
        while self.queue and self.queue[0][0] <= now:
            self.deliver(self.queue.popleft()[1])
        if self.queue and self.handle is None:
            self.handle = self.loop.call_at(self.queue[0][0], self._fire)


_LOST = object()  # the connection was lost (after the data before it)


class HandshakeError(Exception):
    """The server did not upgrade the connection to a websocket as RFC 6455 says."""


class ConnectionClosed(Exception):
    """A send on a websocket that is closing or closed."""


def _mask(payload: bytes, key: bytes) -> bytes:
    """``payload`` XOR the 4-byte ``key`` repeated: one big-int XOR, no per-byte loop."""
    n = len(payload)
    if n == 0:
        return payload
    keys = (key * ((n >> 2) + 1))[:n]
    return (int.from_bytes(payload, "little") ^ int.from_bytes(keys, "little")).to_bytes(
        n, "little"
    )


def client_frame(opcode: int, payload: bytes) -> bytes:
    """One final, masked client frame (the client must mask every frame it sends)."""
    n = len(payload)
    if n < 126:
        head = bytes((0x80 | opcode, 0x80 | n))
    elif n < 65_536:
        head = bytes((0x80 | opcode, 0x80 | 126)) + n.to_bytes(2, "big")
    else:
        head = bytes((0x80 | opcode, 0x80 | 127)) + n.to_bytes(8, "big")
    key = _rand32(32).to_bytes(4, "little")
    return head + key + _mask(payload, key)


class WebSocket(asyncio.Protocol):
    """One client websocket: the upgrade, then frames both ways. Text (and binary)
    messages go to ``on_text(payload, perf_counter at read)``; ``on_close()`` is called
    once, when the server's close frame arrives or the connection is lost, whichever
    comes first. ``close_code`` is the code of the server's close frame (1005 without
    one, 1006 if none came), as ``websockets`` reports it. ``delay`` (s): every byte
    written, and every byte read, is held that long (half the round trip of a far link)."""

    def __init__(
        self,
        url: str,
        on_text: Callable[[bytes, float], None],
        on_close: Callable[[], None],
        delay: float = 0.0,
    ) -> None:
        parts = urlsplit(url)
        if parts.scheme != "ws" or parts.hostname is None:
            raise HandshakeError(f"not a ws:// URL: {url}")
        self.host, self.port = parts.hostname, parts.port or 80
        path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
        self.on_text: Callable[[bytes, float], None] | None = on_text
        self.on_close: Callable[[], None] | None = on_close
        key = base64.b64encode(os.urandom(16))
        self._accept = base64.b64encode(hashlib.sha1(key + WS_GUID).digest()).decode()
        self._request = (
            f"GET {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n"
            "Upgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key.decode()}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
        loop = asyncio.get_running_loop()
        self.opened: asyncio.Future[None] = loop.create_future()
        self.lost: asyncio.Future[None] = loop.create_future()
        self.transport: asyncio.Transport | None = None
        self.upgraded = False
        self.close_sent = False
        self.close_code: int | None = None  # from the server's close frame
        self.close_reason = ""
        self._buf = bytearray()
        self._parts: list[bytes] = []  # a fragmented message so far
        self._out = _Lag(loop, delay, self._write_now) if delay > 0 else None
        self._in = _Lag(loop, delay, self._read_now) if delay > 0 else None
        self._lost_exc: Exception | None = None

    def _write(self, data: bytes) -> None:
        if self._out is not None:
            self._out.put(data)
        else:
            self._write_now(data)

    def _write_now(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(data)

    def _read_now(self, item: Any) -> None:
        if item is _LOST:
            self._lost()
        else:
            self._received(item)

    # -- asyncio.Protocol ------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)  # uvloop's is not a subclass
        self._write(self._request)

    def data_received(self, data: bytes) -> None:
        if self._in is not None:
            self._in.put(data)
        else:
            self._received(data)

    def _received(self, data: bytes) -> None:
        now = time.perf_counter()  # when the client gets it: after the link's delay
        buf = self._buf
        buf += data
        if not self.upgraded:
            end = buf.find(b"\r\n\r\n")
            if end < 0:
                if len(buf) > MAX_HANDSHAKE:
                    self._refuse(f"an upgrade answer above {MAX_HANDSHAKE} bytes")
                return
            head = bytes(buf[:end]).decode("latin-1")
            del buf[: end + 4]
            problem = self._check_upgrade(head)
            if problem:
                self._refuse(problem)
                return
            self.upgraded = True
            self.opened.set_result(None)
        n, i = len(buf), 0
        while n - i >= 2:
            b0, b1 = buf[i], buf[i + 1]
            size, at = b1 & 0x7F, i + 2
            if size == 126:
                if n - i < 4:
                    break
                size, at = int.from_bytes(buf[i + 2 : i + 4], "big"), i + 4
            elif size == 127:
                if n - i < 10:
                    break
                size, at = int.from_bytes(buf[i + 2 : i + 10], "big"), i + 10
            if b1 & 0x80 or b0 & 0x70:
                self._fail(1002, "a masked server frame, or reserved bits set")
                return
            if size > MAX_MESSAGE:
                self._fail(1009, f"a frame above {MAX_MESSAGE} bytes")
                return
            if n - at < size:
                break
            payload = bytes(buf[at : at + size])
            i = at + size
            if not self._frame(b0 & 0x80, b0 & 0x0F, payload, now):
                return  # the connection failed
        if i:
            del buf[:i]

    def connection_lost(self, exc: Exception | None) -> None:
        self._lost_exc = exc
        if self._in is not None:
            self._in.put(_LOST)  # after the bytes still on the link
        else:
            self._lost()

    def _lost(self) -> None:
        exc = self._lost_exc
        if self.close_code is None:
            self.close_code = ABNORMAL
        if not self.opened.done():
            self.opened.set_exception(
                HandshakeError(f"connection closed during the upgrade ({exc or 'EOF'})")
            )
        if not self.lost.done():
            self.lost.set_result(None)
        self._closed()

    # -- frames ----------------------------------------------------------------------
    def _frame(self, fin: int, opcode: int, payload: bytes, now: float) -> bool:
        """Handle one frame; False if it failed the connection."""
        if opcode in (OP_TEXT, OP_BINARY) and not self._parts:
            if fin:
                if self.on_text is not None:
                    self.on_text(payload, now)
            else:
                self._parts.append(payload)
        elif opcode == OP_CONT and self._parts:
            self._parts.append(payload)
            if sum(map(len, self._parts)) > MAX_MESSAGE:
                self._fail(1009, f"a message above {MAX_MESSAGE} bytes")
                return False
            if fin:
                message = b"".join(self._parts)
                self._parts.clear()
                if self.on_text is not None:
                    self.on_text(message, now)
        elif opcode == OP_PING:
            if not self.close_sent and self.transport is not None:
                self._write(client_frame(OP_PONG, payload))
        elif opcode == OP_PONG:
            pass  # we send no pings
        elif opcode == OP_CLOSE:
            code = int.from_bytes(payload[:2], "big") if len(payload) >= 2 else NO_STATUS
            self.close_code, self.close_reason = code, payload[2:].decode("utf-8", "replace")
            if not self.close_sent and self.transport is not None:
                self.close_sent = True  # echo the code; the server then ends the TCP
                self._write(client_frame(OP_CLOSE, payload[:2]))
            self._closed()
        else:
            self._fail(1002, f"opcode {opcode} out of place")
            return False
        return True

    def send_text(self, text: bytes) -> None:
        if self.transport is None or self.close_sent or self.close_code is not None:
            raise ConnectionClosed(self._why_closed())
        self._write(client_frame(OP_TEXT, text))

    async def close(self, code: int = Close.NORMAL) -> None:
        """Our close frame (unless a close already went either way), then wait for the
        server to end the connection (at most CLOSE_TIMEOUT_S, then abort)."""
        self.on_text = None
        transport = self.transport
        if transport is None:
            return
        if not self.close_sent and self.close_code is None and not transport.is_closing():
            self.close_sent = True
            self._write(client_frame(OP_CLOSE, int(code).to_bytes(2, "big")))
        if not self.lost.done():
            try:
                await asyncio.wait_for(asyncio.shield(self.lost), CLOSE_TIMEOUT_S)
            except TimeoutError:
                transport.abort()

    # -- helpers ---------------------------------------------------------------------
    def _check_upgrade(self, head: str) -> str:
        lines = head.split("\r\n")
        status = lines[0].split(" ", 2)
        if len(status) < 2 or status[1] != "101":
            return f"the server answered {lines[0]!r}, not 101"
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        if headers.get("upgrade", "").lower() != "websocket":
            return f"Upgrade: {headers.get('upgrade')!r}"
        if "upgrade" not in headers.get("connection", "").lower():
            return f"Connection: {headers.get('connection')!r}"
        if headers.get("sec-websocket-accept") != self._accept:
            return f"Sec-WebSocket-Accept {headers.get('sec-websocket-accept')!r} is wrong"
        if headers.get("sec-websocket-extensions"):
            return f"extensions we did not offer: {headers['sec-websocket-extensions']!r}"
        return ""

    def _refuse(self, problem: str) -> None:
        if not self.opened.done():
            self.opened.set_exception(HandshakeError(problem))
        if self.transport is not None:
            self.transport.abort()

    def _fail(self, code: int, why: str) -> None:
        """A protocol violation by the server: our close frame, then drop the TCP."""
        if self.transport is not None:
            if not self.close_sent:
                self.close_sent = True
                self.transport.write(client_frame(OP_CLOSE, code.to_bytes(2, "big")))
            self.close_reason = why
            self.transport.close()
        self._closed()

    def _closed(self) -> None:
        on_close, self.on_close = self.on_close, None
        if on_close is not None:
            on_close()

    def _why_closed(self) -> str:
        if self.close_code is None or self.close_code == ABNORMAL:
            return "no close frame received"
        return f"received {self.close_code} {self.close_reason}".rstrip()


async def ws_connect(
    url: str,
    on_text: Callable[[bytes, float], None],
    on_close: Callable[[], None],
    timeout: float,
    delay: float = 0.0,
) -> WebSocket:
    """Open ``url`` (TCP and the upgrade) within ``timeout`` seconds; ``delay``: the
    link's one-way delay (s), as :class:`WebSocket`'s."""
    ws = WebSocket(url, on_text, on_close, delay)
    loop = asyncio.get_running_loop()

    async def open_() -> None:
        await loop.create_connection(lambda: ws, ws.host, ws.port)
        await ws.opened

    try:
        await asyncio.wait_for(open_(), timeout)
    except BaseException:
        ws.on_close = None
        if ws.transport is not None:
            ws.transport.abort()
        raise
    return ws


# --- what a client presses ----------------------------------------------------------


def best_keys(world: World, goal: int) -> list[int]:
    """For every state, the key (index into KEYS) on a cheapest path to ``goal`` by the
    user's own inputs (moves and rotations), by value iteration on the world's tables."""
    useful = (world.effect == MOVED) | (world.effect == ROTATED)
    cost = np.where(useful, world.cost, np.inf)
    on_goal = world.goal_mask[goal]
    dist = np.where(on_goal, 0.0, np.inf)
    for _ in range(world.n_states):
        new = np.minimum(dist, (cost + dist[world.next_state]).min(axis=1))
        if np.array_equal(new, dist):
            break
        dist = new
    return [int(u) for u in np.argmin(cost + dist[world.next_state], axis=1)]


class KeyTables:
    """The time-optimal key per (map, goal, state), computed once per map and process."""

    def __init__(self, maps: list[str]) -> None:
        self._tables: dict[str, tuple[World, list[list[int]]]] = {}
        for name in maps:
            self._add(name, World(load_map(name)))

    def _add(self, name: str, world: World) -> tuple[World, list[list[int]]]:
        entry = (world, [best_keys(world, g) for g in range(world.n_goals)])
        self._tables[name] = entry
        return entry

    def lookup(self, name: str, rows: list[str], goal: int) -> tuple[World, list[int]]:
        """The world and key table of a state's map and goal (a map not prepared is
        parsed from the frame's rows the first time)."""
        entry = self._tables.get(name)
        if entry is None:
            entry = self._add(name, World(parse_map("\n".join(rows), name=name)))
        return entry[0], entry[1][goal]


# --- one client -----------------------------------------------------------------------

# A key frame as sent: the JSON of KeyFrame, written by hand (one bytes join per key).
_KEY_NAMES = [f',"key":"{k}","client_ms":'.encode() for k in KEYS]


@dataclass
class Book:
    """One episode as the client saw it: every key sent, and what is acknowledged."""

    id: str
    keys: dict[int, int] = field(default_factory=dict)  # seq -> key index
    sent_at: dict[int, float] = field(default_factory=dict)  # seq -> first send (perf)
    in_window: set[int] = field(default_factory=set)  # first sent inside the window
    stepped: set[int] = field(default_factory=set)
    acked: int = -1
    done: bool = False
    prefix: bytes = b""  # the key frame's JSON up to the seq

    def __post_init__(self) -> None:
        self.prefix = b'{"type":"key","episode":' + json.dumps(self.id).encode() + b',"seq":'

    def pending(self) -> list[int]:
        return sorted(q for q in self.keys if q > self.acked)


@dataclass(frozen=True)
class Window:
    """The run's clock, as ``time.time()``: clients stop pressing at ``stop``."""

    start: float  # first join
    t0: float  # the measured window: keys first sent in [t0, t1) are timed
    t1: float  # no fresh key after it
    drain_s: float  # then the longest wait for the acks of the keys pending


class Fatal(Exception):
    """This client cannot go on (a refused key, no answer in time, a final close)."""


class LoadClient:
    """One participant: join, consent, play keys at a human rate until the window ends."""

    def __init__(
        self,
        index: int,
        spec: dict[str, Any],
        window: Window,
        tables: KeyTables,
        http: httpx2.AsyncClient,
    ) -> None:
        self.index = index
        self.spec = spec
        self.window = window
        self.tables = tables
        self.http = http
        # Python's generator, not numpy's: a numpy scalar draw costs microseconds of
        # call overhead, two per key (about a sixth of this process's CPU)
        self.rng = random.Random(f"{spec['seed']}-{index}")
        self.rate = float(spec["rate"])
        self.jitter = float(spec["jitter"])
        self.timeout = float(spec["answer_timeout_s"])
        self.one_way_s = float(spec.get("rtt_ms", 0.0)) / 2000.0  # --rtt-ms: half each way
        # --input-log: every fresh key is also a keydown of the page's input log, sent
        # in ``inputs`` frames every LOG_BATCH_S (docs/protocol.md, "The input log")
        self.input_log = bool(spec.get("input_log", False))
        self.log_waiting: list[tuple[str, int, int, float]] = []  # episode, n, key, ms
        self.log_at = 0.0
        self.worker_id = f"load-{spec['run_id']}-{index}"
        self.participant = ""
        self.token = ""
        self.books: dict[str, Book] = {}
        self.book: Book | None = None
        self.world: World | None = None
        self.table: list[int] = []
        self.pos = (0, 0, 0)
        self.resend: deque[int] = deque()
        self.waiting: tuple[str, int] | None = None
        self.retry = False
        self.fatal = ""
        self.finished = False
        self.synced = False  # a state arrived on this connection
        self.closed = False
        self.loop = asyncio.get_running_loop()
        # the wake-up of the pressing coroutine: a flag that stays set until taken (what
        # an asyncio.Event would be), and the future it awaits when it is not set
        self.woken = False
        self.waiter: asyncio.Future[bool] | None = None
        self.next_at = 0.0
        self.playing_at: float | None = None
        self.step_ms: list[float] = []
        self.ack_ms: list[float] = []
        self.errors: list[str] = []
        self.counts = dict.fromkeys(
            (
                "keys_sent",
                "keys_in_window",
                "resent",
                "too_fast",
                "rate_limited",
                "write_failed",
                "mismatch",
                "client_lost",
                "connections",
                "inputs_sent",
                "logged",
            ),
            0,
        )

    # -- the flow --------------------------------------------------------------------
    async def run(self, join_at: float) -> dict[str, Any]:
        await asyncio.sleep(max(0.0, join_at - time.time()))
        try:
            await self._join()
            await self._play()
        except Fatal as exc:
            self.errors.append(str(exc))
        except (httpx2.HTTPError, OSError, HandshakeError, ConnectionClosed) as exc:
            self.errors.append(f"{type(exc).__name__}: {exc}")
        return self.result()

    async def _join(self) -> None:
        r = await self.http.post(
            "/api/join",
            json={
                "platform": "bot",
                "worker_id": self.worker_id,
                "assignment_id": f"{self.worker_id}-A",
                "hit_id": f"load-{self.spec['run_id']}",
            },
        )
        if r.status_code != 201:
            raise Fatal(f"join answered {r.status_code}: {r.text[:200]}")
        body = r.json()
        self.token, self.participant = body["token"], body["participant"]
        r = await self.http.post("/api/consent", headers={"Authorization": f"Bearer {self.token}"})
        if r.status_code != 200 or r.json().get("status") != "consented":
            raise Fatal(f"consent answered {r.status_code}: {r.text[:200]}")

    async def _play(self) -> None:
        """Connections until the window is over (or the study finished); reconnect after
        a close that allows it, with a short backoff."""
        failures = 0
        while not self.finished and time.time() < self.window.t1:
            self.closed = self.synced = False
            ws = await ws_connect(
                self.spec["ws_url"], self._on_text, self._on_close, self.timeout, self.one_way_s
            )
            try:
                self.counts["connections"] += 1
                await self._session(ws)
            finally:
                await ws.close()
            if not self.closed or self.finished or time.time() >= self.window.t1:
                return  # the window is over, or the study finished: we close
            code = ws.close_code
            if code in FINAL_CLOSES:
                raise Fatal(f"the server closed the socket with {code}")
            failures += 1
            self.errors.append(f"the server closed the socket with {code}: reconnecting")
            if failures > MAX_RECONNECTS:
                raise Fatal(f"{failures} connections closed by the server")
            await asyncio.sleep(min(8.0, 0.25 * 2.0 ** (failures - 1)))

    async def _session(self, ws: WebSocket) -> None:
        book = self.book
        hello = {
            "type": "hello",
            "token": self.token,
            "last_ack": book.acked if book else -1,
            "episode": book.id if book else None,
            "reload": self.counts["connections"] == 1,
        }
        self.resend.clear()
        try:
            ws.send_text(json.dumps(hello, separators=(",", ":")).encode())
            await self._press(ws)
            await self._drain()
        finally:  # what still arrives (the close handshake) is not this session's
            ws.on_text = None
            ws.on_close = None

    async def _press(self, ws: WebSocket) -> None:
        """Keys at the client's pace until the window ends: the next key once the last
        one's step arrived and its time has come; re-sends first after a state."""
        while True:
            if self.closed or self.finished:
                return
            if self.fatal:
                raise Fatal(self.fatal)
            delay = self.next_at - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
                continue
            book = self.book
            if book is None or not self.synced or (book.done and not self.resend):
                await self._wait("a state")
                continue
            if self.resend:
                seq, fresh = self.resend.popleft(), False
            elif time.time() >= self.window.t1:
                return
            else:
                seq, fresh = max(book.keys, default=-1) + 1, True
                book.keys[seq] = self._choose()
            self._send_key(ws, book, seq, fresh)
            if self.input_log and time.perf_counter() >= self.log_at:
                self._send_log(ws)
            await self._wait(f"an answer to key {seq}")
            if self.retry:
                self.retry = False
                self.resend.appendleft(seq)
                self.next_at = max(self.next_at, time.perf_counter() + RETRY_PAUSE_S)

    def _choose(self) -> int:
        if self.rng.random() < RANDOM_KEY_SHARE:
            return self.rng.randrange(len(KEYS))
        assert self.world is not None
        x, y, mode = self.pos
        return self.table[self.world.state(x, y, mode)]

    def _interval(self) -> float:
        jitter = self.jitter
        return self.rng.uniform(1.0 - jitter, 1.0 + jitter) / self.rate

    def _send_key(self, ws: WebSocket, book: Book, seq: int, fresh: bool) -> None:
        wall = time.time()
        ms = round(wall * 1000.0, 3)
        frame = b"".join(
            (
                book.prefix,
                str(seq).encode(),
                _KEY_NAMES[book.keys[seq]],
                repr(ms).encode(),
                b',"press":%d}' % seq if self.input_log else b"}",
            )
        )
        if self.input_log and fresh:
            self.log_waiting.append((book.id, seq, book.keys[seq], ms))
        self.woken = False
        self.waiting = (book.id, seq)
        now = time.perf_counter()
        if fresh:
            book.sent_at[seq] = now
            self.counts["keys_sent"] += 1
            if self.window.t0 <= wall < self.window.t1:
                book.in_window.add(seq)
                self.counts["keys_in_window"] += 1
        else:
            self.counts["resent"] += 1
        self.next_at = now + self._interval()
        ws.send_text(frame)

    def _send_log(self, ws: WebSocket) -> None:
        """The keydowns gathered, as the page sends them: one ``inputs`` frame per run
        of consecutive numbers of one episode (here the fresh keys, ``n`` = ``seq``)."""
        self.log_at = time.perf_counter() + LOG_BATCH_S
        waiting, self.log_waiting = self.log_waiting, []
        runs: list[list[tuple[str, int, int, float]]] = []
        for item in waiting:
            last = runs[-1][-1] if runs else None
            if last and last[0] == item[0] and last[1] + 1 == item[1] and len(runs[-1]) < 32:
                runs[-1].append(item)
            else:
                runs.append([item])
        for run in runs:
            keys = [
                {"key": KEYS[k], "client_ms": ms, "repeat": False, "outcome": "sent"}
                for _, _, k, ms in run
            ]
            frame = {"type": "inputs", "episode": run[0][0], "first": run[0][1], "keys": keys}
            ws.send_text(json.dumps(frame, separators=(",", ":")).encode())
            self.counts["inputs_sent"] += 1

    def _wake(self) -> None:
        self.woken = True
        waiter = self.waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(True)

    async def _wait(self, what: str) -> None:
        """Until woken (at once if woken since the flag was last taken), at most the
        answer timeout."""
        if not self.woken:
            waiter = self.waiter = self.loop.create_future()
            timer = self.loop.call_later(self.timeout, _expire, waiter)
            try:
                woken = await waiter
            finally:
                timer.cancel()
                self.waiter = None
            if not woken:
                raise Fatal(f"no {what} within {self.timeout:g} s")
        self.woken = False

    async def _drain(self) -> None:
        """After the last key: wait (up to drain_s) for the acks of what is pending."""
        deadline = time.perf_counter() + self.window.drain_s
        while (
            self.book is not None
            and self.book.pending()
            and not self.closed
            and time.perf_counter() < deadline
        ):
            await asyncio.sleep(0.01)

    # -- frames in (called from the websocket's data_received) ---------------------------
    def _on_close(self) -> None:
        self.closed = True
        self._wake()

    def _on_text(self, raw: bytes, now: float) -> None:
        try:
            frame = json.loads(raw)
            kind = frame["type"]
            if kind == "step":
                self._on_step(frame, now)
            elif kind == "ack":
                self._on_ack(frame, now)
            elif kind == "state":
                self._on_state(frame)
            elif kind == "error":
                self._on_error(frame)
            elif kind == "logged":
                self.counts["logged"] += 1
            elif kind != "pong":
                raise ValueError(f"unknown frame type {kind!r}")
        except (ValueError, KeyError, TypeError, IndexError) as exc:
            text = raw[:120].decode("utf-8", "replace")
            self.errors.append(f"a frame the protocol refuses: {text!r}: {exc!r}")

    def _on_state(self, state: dict[str, Any]) -> None:
        """The episode to play (new or resumed), or the end; re-send after ``acked``."""
        finished = bool(state["finished"])
        episode: str | None = state.get("episode")
        acked = int(state.get("acked", -1))
        if self.playing_at is None:
            self.playing_at = time.time()
        self.synced = True
        self._wake()
        if self.book is not None and self.book.id != episode:
            # the server moved on: what it did not acknowledge is lost (the DB check decides)
            self.counts["client_lost"] += len(self.book.pending())
        if finished:
            self.finished = True
            self.book = None
            return
        if any(state.get(k) is None for k in ("episode", "map", "goal", "x", "y", "mode")):
            self.fatal = "a state of an unfinished study without episode, map, goal, x, y or mode"
            return
        episode = str(state["episode"])
        x, y, mode, map_, goal = state["x"], state["y"], state["mode"], state["map"], state["goal"]
        world, table = self.tables.lookup(map_["name"], map_["rows"], goal)
        pos = (x, y, "HV".index(mode))
        book = self.books.get(episode)
        if book is None:
            book = self.books[episode] = Book(episode)
        if acked >= 0 and acked not in book.keys:
            self._mismatch(f"state acks key {acked}, never sent ({episode})")
        book.acked = max(book.acked, acked)
        book.done = bool(state.get("done"))
        self.world, self.table = world, table
        self.book = book
        self.pos = pos
        self.resend = deque(book.pending())
        self.waiting = None

    def _on_step(self, step: dict[str, Any], now: float) -> None:
        episode, seq = step["episode"], step["seq"]
        book = self.books.get(episode)
        if book is None or seq not in book.keys:
            self._mismatch(f"step for key {seq}, never sent ({episode})")
            return
        pos, done = (step["x"], step["y"], "HV".index(step["mode"])), bool(step["done"])
        if seq not in book.stepped:
            book.stepped.add(seq)
            if seq in book.in_window:
                self.step_ms.append((now - book.sent_at[seq]) * 1000.0)
        if self.waiting == (episode, seq):
            self.pos = pos
            book.done = book.done or done
            self.waiting = None
            self._wake()

    def _on_ack(self, ack: dict[str, Any], now: float) -> None:
        episode, seq = ack["episode"], ack["seq"]
        book = self.books.get(episode)
        if book is None or seq not in book.keys:
            self._mismatch(f"ack for key {seq}, never sent ({episode})")
            return
        in_window, sent_at = book.in_window, book.sent_at
        for q in range(book.acked + 1, seq + 1):
            if q in in_window:
                self.ack_ms.append((now - sent_at[q]) * 1000.0)
        book.acked = max(book.acked, seq)

    def _on_error(self, error: dict[str, Any]) -> None:
        code, message = error["code"], error["message"]
        if code not in ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}")
        seq, episode = error.get("seq"), error.get("episode")
        about = self._about(code, seq, episode)
        if code == WRITE_FAILED:
            if seq is None:  # the failure (then keys are refused with it until the state)
                self.counts["write_failed"] += 1  # a state follows: re-send after its acked
        elif code == SEQ_GAP and not about:
            pass  # a key sent before a failed write's state arrived: re-sent after it
        elif code in RETRY_LATER:
            self.counts[code] += 1
            if about:
                self.retry = True
                self.waiting = None
                self._wake()
        else:
            self.errors.append(f"error frame {code}: {message}")
            if about:
                self.fatal = f"key {seq} refused: {code}"
                self._wake()

    def _about(self, code: str, seq: int | None, episode: str | None) -> bool:
        """Whether an error answers the key in flight (a ``too_fast`` or
        ``rate_limited`` naming no key is taken as about it: one key is in flight)."""
        if self.waiting is None or episode not in (None, self.waiting[0]):
            return False
        if seq is None:
            return code in RETRY_LATER
        return seq == self.waiting[1]

    def _mismatch(self, what: str) -> None:
        self.counts["mismatch"] += 1
        self.errors.append(what)

    # -- what load.py reads ----------------------------------------------------------------
    def result(self) -> dict[str, Any]:
        unacked = sum(len(b.pending()) for b in self.books.values())
        return {
            "index": self.index,
            "worker_id": self.worker_id,
            "participant": self.participant,
            "playing_at": self.playing_at,
            **self.counts,
            "unacked_at_end": unacked,
            "errors": self.errors,
            "step_ms": self.step_ms,
            "ack_ms": self.ack_ms,
            "ledger": {
                b.id: {"keys": {str(q): k for q, k in b.keys.items()}, "acked": b.acked}
                for b in self.books.values()
            },
        }


def _expire(waiter: asyncio.Future[bool]) -> None:
    if not waiter.done():
        waiter.set_result(False)


# --- the process ------------------------------------------------------------------------


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


async def _cpu_over(window: Window) -> float | None:
    """This process's CPU over the measured window, in % of one core."""
    await asyncio.sleep(max(0.0, window.t0 - time.time()))
    c0, w0 = _cpu_seconds(), time.time()
    await asyncio.sleep(max(0.0, window.t1 - time.time()))
    c1, w1 = _cpu_seconds(), time.time()
    return 100.0 * (c1 - c0) / (w1 - w0) if w1 > w0 else None


async def run_clients(spec: dict[str, Any], start: float, tables: KeyTables) -> dict[str, Any]:
    window = Window(
        start=start,
        t0=start + float(spec["ramp_s"]) + float(spec["settle_s"]),
        t1=start + float(spec["ramp_s"]) + float(spec["settle_s"]) + float(spec["seconds"]),
        drain_s=float(spec["drain_s"]),
    )
    n_total = int(spec["n_total"])
    limits = httpx2.Limits(max_connections=64)
    async with httpx2.AsyncClient(
        base_url=spec["url"], timeout=spec["answer_timeout_s"], trust_env=False, limits=limits
    ) as http:
        cpu = asyncio.create_task(_cpu_over(window))
        clients = [LoadClient(i, spec, window, tables, http) for i in spec["indexes"]]
        ramp = float(spec["ramp_s"])
        results = await asyncio.gather(
            *(c.run(start + ramp * c.index / max(1, n_total)) for c in clients)
        )
        cpu_pct = await cpu
    return {"clients": results, "cpu_pct": cpu_pct, "window": window.__dict__}


def _run(main: Coroutine[Any, Any, dict[str, Any]]) -> dict[str, Any]:
    """``main`` on uvloop (the event loop uvicorn runs the server on, from
    ``uvicorn[standard]``) if it is installed, else on asyncio's own: its loop, timers
    and transports are C (about a tenth less CPU per key here)."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(main)
    return uvloop.run(main)


def main(argv: list[str]) -> int:
    spec = json.loads(Path(argv[1]).read_text())
    tables = KeyTables(list(spec["maps"]))
    print("ready", flush=True)
    line = sys.stdin.readline()
    if not line.strip():
        return 1  # load.py went away before the start
    out = _run(run_clients(spec, float(line), tables))
    Path(spec["out"]).write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
