"""The client process of ``benchmarks/load.py``: many light clients in one asyncio loop.

Run by load.py as ``python benchmarks/_load_client.py SPEC.json``; not a benchmark by
itself. It prints ``ready`` once its imports and key tables are done, reads the start
time (``time.time()``) from stdin, plays, and writes its results to ``SPEC["out"]``.

Each client is one participant speaking docs/protocol.md with the frames of
``server.study.protocol``: ``POST /api/join`` and ``/api/consent`` at its slot in the
ramp, then ``/ws``: ``hello`` with the token, keys numbered per episode from 0, each
sent once the previous key's ``step`` arrived and its time has come (``rate`` keys per
second, each interval drawn uniformly within ±``jitter`` of the mean: a human presses
the next key after seeing the robot move). Clients do not think: the key is looked up in
a per-map, per-goal table of the time-optimal key in each state, computed once per
process (with a small share of random keys, so that blocked and wrong-axis moves occur).

Latencies are measured per key from its first send to its ``step`` and to the first
``ack`` covering it (acks may cover several keys), for keys first sent inside the
measured window only. Every key sent (warm-up, drain and re-sends included) goes to the
ledger that load.py checks against the database.
"""

from __future__ import annotations

import asyncio
import json
import resource
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, cast

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # this checkout's server, not an installed one

import httpx2  # noqa: E402
import numpy as np  # noqa: E402
from pydantic import Field, TypeAdapter, ValidationError  # noqa: E402
from websockets.asyncio.client import ClientConnection, connect  # noqa: E402
from websockets.exceptions import ConnectionClosed, InvalidHandshake  # noqa: E402

from server.engine import World, load_map, parse_map  # noqa: E402
from server.engine.world import MOVED, ROTATED  # noqa: E402
from server.study.protocol import (  # noqa: E402
    KEYS,
    Ack,
    Close,
    ErrorCode,
    ErrorFrame,
    Hello,
    KeyFrame,
    KeyName,
    Pong,
    State,
    Step,
)

RANDOM_KEY_SHARE = 0.1  # keys pressed at random instead of from the table
RETRY_LATER = frozenset({ErrorCode.TOO_FAST, ErrorCode.RATE_LIMITED})
FINAL_CLOSES = frozenset(
    {Close.BAD_TOKEN, Close.EXCLUDED, Close.SUPERSEDED, Close.UNSUPPORTED, Close.TOO_LARGE}
)
MAX_RECONNECTS = 5
RETRY_PAUSE_S = 0.05  # after too_fast / rate_limited, before sending the same key again
ServerFrame = Annotated[State | Step | Ack | ErrorFrame | Pong, Field(discriminator="type")]
SERVER_FRAME: TypeAdapter[State | Step | Ack | ErrorFrame | Pong] = TypeAdapter(ServerFrame)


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

    def lookup(self, state: State) -> tuple[World, list[int]]:
        """The world and key table of ``state``'s map and goal (a map not prepared is
        parsed from the frame's rows the first time)."""
        assert state.map is not None and state.goal is not None  # noqa: PT018
        entry = self._tables.get(state.map.name)
        if entry is None:
            world = World(parse_map("\n".join(state.map.rows), name=state.map.name))
            entry = self._add(state.map.name, world)
        return entry[0], entry[1][state.goal]


# --- one client -----------------------------------------------------------------------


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
        self.rng = np.random.default_rng([int(spec["seed"]), index])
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
        self.wake = asyncio.Event()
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
        except (httpx2.HTTPError, OSError, InvalidHandshake, ConnectionClosed) as exc:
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
            async with connect(
                self.spec["ws_url"],
                proxy=None,
                open_timeout=self.spec["answer_timeout_s"],
                close_timeout=2,
                compression=None,
                max_size=2**20,
            ) as ws:
                self.counts["connections"] += 1
                await self._session(ws)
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

    async def _session(self, ws: ClientConnection) -> None:
        book = self.book
        hello = Hello(
            type="hello",
            token=self.token,
            episode=book.id if book else None,
            last_ack=book.acked if book else -1,
            reload=self.counts["connections"] == 1,
        )
        self.resend.clear()
        await ws.send(hello.model_dump_json())
        reader = asyncio.create_task(self._read(ws))
        try:
            await self._press(ws)
            await self._drain()
        finally:
            reader.cancel()

    async def _press(self, ws: ClientConnection) -> None:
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
            await self._send_key(ws, book, seq, fresh)
            await self._wait(f"an answer to key {seq}")
            if self.retry:
                self.retry = False
                self.resend.appendleft(seq)
                self.next_at = max(self.next_at, time.perf_counter() + RETRY_PAUSE_S)

    def _choose(self) -> int:
        if self.rng.random() < RANDOM_KEY_SHARE:
            return int(self.rng.integers(len(KEYS)))
        assert self.world is not None
        x, y, mode = self.pos
        return self.table[self.world.state(x, y, mode)]

    def _interval(self) -> float:
        jitter = float(self.spec["jitter"])
        return float(self.rng.uniform(1.0 - jitter, 1.0 + jitter)) / float(self.spec["rate"])

    async def _send_key(self, ws: ClientConnection, book: Book, seq: int, fresh: bool) -> None:
        frame = KeyFrame(
            type="key",
            episode=book.id,
            seq=seq,
            key=cast(KeyName, KEYS[book.keys[seq]]),
            client_ms=round(time.time() * 1000.0, 3),
        )
        self.wake.clear()
        self.waiting = (book.id, seq)
        now = time.perf_counter()
        if fresh:
            book.sent_at[seq] = now
            self.counts["keys_sent"] += 1
            if self.window.t0 <= time.time() < self.window.t1:
                book.in_window.add(seq)
                self.counts["keys_in_window"] += 1
        else:
            self.counts["resent"] += 1
        self.next_at = now + self._interval()
        await ws.send(frame.model_dump_json())

    async def _wait(self, what: str) -> None:
        timeout = float(self.spec["answer_timeout_s"])
        try:
            await asyncio.wait_for(self.wake.wait(), timeout)
        except TimeoutError:
            raise Fatal(f"no {what} within {timeout:g} s") from None
        self.wake.clear()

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

    # -- frames in ---------------------------------------------------------------------
    async def _read(self, ws: ClientConnection) -> None:
        try:
            async for raw in ws:
                self._dispatch(raw, time.perf_counter())
        except ConnectionClosed:
            pass  # the server closed the socket: the finally below records how
        finally:
            self.closed = True
            self.wake.set()

    def _dispatch(self, raw: str | bytes, now: float) -> None:
        try:
            frame = SERVER_FRAME.validate_json(raw)
        except ValidationError as exc:
            self.errors.append(f"a frame the protocol refuses: {str(raw)[:120]!r}: {exc}")
            return
        if isinstance(frame, State):
            self._on_state(frame)
        elif isinstance(frame, Step):
            self._on_step(frame, now)
        elif isinstance(frame, Ack):
            self._on_ack(frame, now)
        elif isinstance(frame, ErrorFrame):
            self._on_error(frame)

    def _on_state(self, state: State) -> None:
        """The episode to play (new or resumed), or the end; re-send after ``acked``."""
        if self.playing_at is None:
            self.playing_at = time.time()
        self.synced = True
        self.wake.set()
        if self.book is not None and self.book.id != state.episode:
            # the server moved on: what it did not acknowledge is lost (the DB check decides)
            self.counts["client_lost"] += len(self.book.pending())
        if state.finished:
            self.finished = True
            self.book = None
            return
        if state.episode is None or state.x is None or state.y is None or state.mode is None:
            self.fatal = "a state of an unfinished study without episode, x, y or mode"
            return
        book = self.books.get(state.episode)
        if book is None:
            book = self.books[state.episode] = Book(state.episode)
        if state.acked >= 0 and state.acked not in book.keys:
            self._mismatch(f"state acks key {state.acked}, never sent ({state.episode})")
        book.acked = max(book.acked, state.acked)
        book.done = bool(state.done)
        self.world, self.table = self.tables.lookup(state)
        self.book = book
        self.pos = (state.x, state.y, "HV".index(state.mode))
        self.resend = deque(book.pending())
        self.waiting = None

    def _on_step(self, step: Step, now: float) -> None:
        book = self.books.get(step.episode)
        if book is None or step.seq not in book.keys:
            self._mismatch(f"step for key {step.seq}, never sent ({step.episode})")
            return
        if step.seq not in book.stepped:
            book.stepped.add(step.seq)
            if step.seq in book.in_window:
                self.step_ms.append((now - book.sent_at[step.seq]) * 1000.0)
        if self.waiting == (step.episode, step.seq):
            self.pos = (step.x, step.y, "HV".index(step.mode))
            book.done = book.done or step.done
            self.waiting = None
            self.wake.set()

    def _on_ack(self, ack: Ack, now: float) -> None:
        book = self.books.get(ack.episode)
        if book is None or ack.seq not in book.keys:
            self._mismatch(f"ack for key {ack.seq}, never sent ({ack.episode})")
            return
        for seq in range(book.acked + 1, ack.seq + 1):
            if seq in book.in_window:
                self.ack_ms.append((now - book.sent_at[seq]) * 1000.0)
        book.acked = max(book.acked, ack.seq)

    def _on_error(self, error: ErrorFrame) -> None:
        about = self._about(error)
        if error.code is ErrorCode.WRITE_FAILED:
            if error.seq is None:  # the failure (then keys are refused with it until the state)
                self.counts["write_failed"] += 1  # a state follows: re-send after its acked
        elif error.code is ErrorCode.SEQ_GAP and not about:
            pass  # a key sent before a failed write's state arrived: re-sent after it
        elif error.code in RETRY_LATER:
            self.counts[error.code.value] += 1
            if about:
                self.retry = True
                self.waiting = None
                self.wake.set()
        else:
            self.errors.append(f"error frame {error.code.value}: {error.message}")
            if about:
                self.fatal = f"key {error.seq} refused: {error.code.value}"
                self.wake.set()

    def _about(self, error: ErrorFrame) -> bool:
        """Whether ``error`` answers the key in flight (a ``too_fast`` or
        ``rate_limited`` naming no key is taken as about it: one key is in flight)."""
        if self.waiting is None or error.episode not in (None, self.waiting[0]):
            return False
        if error.seq is None:
            return error.code in RETRY_LATER
        return error.seq == self.waiting[1]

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


def main(argv: list[str]) -> int:
    spec = json.loads(Path(argv[1]).read_text())
    tables = KeyTables(list(spec["maps"]))
    print("ready", flush=True)
    line = sys.stdin.readline()
    if not line.strip():
        return 1  # load.py went away before the start
    out = asyncio.run(run_clients(spec, float(line), tables))
    Path(spec["out"]).write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
