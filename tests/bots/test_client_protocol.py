"""The bot's side of docs/protocol.md against a scripted in-memory server (no HTTP, no
database): steps before acks, acks covering several keys, the ack of an ended episode
on reconnect, a failed write and its state, too_fast and rate_limited, drops, and the
closes after which a page must not reconnect. The real server is in test_bots.py."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any

import httpx2
import pytest
from websockets.exceptions import ConnectionClosedError
from websockets.frames import Close as CloseFrame

from server.bots import client as bot_client
from server.bots.client import Bot
from server.bots.config import BotConfig, BotError
from server.engine import World, load_map
from server.study.protocol import KEYS, Close, parse_client_frame

MAP = load_map("tiny")
ROWS = MAP.to_text().splitlines()
MAX_KEYS_PER_TRIAL = 12


@dataclass
class Trial:
    id: str
    goal: int
    state: int  # the world state after the applied keys
    applied: list[int] = field(default_factory=list)  # key index per seq
    stored: int = -1  # the highest stored seq
    done: bool = False
    reached: bool = False


class FakeServer:
    """One participant's server side, shared by its connections. ``ack_every``: store
    (and acknowledge) only every k-th key, so one ack covers several keys; a trial's last
    key is always stored at once. ``faults``: seq -> what to do to the k-th fresh key
    overall ("too_fast", "rate_limited", "write_failed"), once each."""

    def __init__(self, trials: int = 3, ack_every: int = 2, faults: dict[int, str] | None = None):
        self.world = World(MAP)
        self.trials = [
            Trial(f"ep{i}", i % MAP.n_goals, self.world.start_state) for i in range(trials)
        ]
        self.current = 0
        self.ack_every = ack_every
        self.faults = dict(faults or {})
        self.fresh = 0  # fresh keys seen, over all trials
        self.hellos: list[dict[str, Any]] = []
        self.gaps = 0  # seq_gap answers (keys sent before the state of a failed write)
        self.close_with: Close | None = None  # close every new connection after hello

    def state(self) -> dict[str, Any]:
        if self.current >= len(self.trials):
            return {"type": "state", "finished": True, "trials": len(self.trials)}
        tr = self.trials[self.current]
        x, y, mode = self.world.coords(tr.state)
        return {
            "type": "state",
            "finished": False,
            "trials": len(self.trials),
            "episode": tr.id,
            "trial": self.current,
            "practice": self.current == 0,
            "map": {
                "name": MAP.name,
                "rows": ROWS,
                "width": MAP.width,
                "height": MAP.height,
                "goals": [list(g) for g in MAP.goals],
            },
            "goal": tr.goal,
            "t": len(tr.applied),
            "x": x,
            "y": y,
            "mode": "HV"[mode],
            "done": tr.done,
            "acked": tr.stored,
        }

    def hello(self, frame: dict[str, Any]) -> list[dict[str, Any]]:
        self.hellos.append(frame)
        out = []
        old = next((t for t in self.trials if t.id == frame.get("episode")), None)
        if old is not None and self.trials.index(old) < self.current:
            out.append({"type": "ack", "episode": old.id, "seq": old.stored})
        out.append(self.state())
        return out

    def flush(self, tr: Trial) -> list[dict[str, Any]]:
        """Store what was applied: the ack, and after a trial's last key the next state."""
        if tr.stored == len(tr.applied) - 1:
            return []
        tr.stored = len(tr.applied) - 1
        out = [{"type": "ack", "episode": tr.id, "seq": tr.stored}]
        if tr.done:
            self.current += 1
            out.append(self.state())
        return out

    def key(self, frame: dict[str, Any]) -> list[dict[str, Any]]:
        tr = self.trials[self.current]
        seq = frame["seq"]
        assert frame["episode"] == tr.id, frame  # the bot never re-sends an old episode's key
        if seq < len(tr.applied):  # a re-send: the same step again
            return [self.step(tr, seq)] + ([self.ack(tr)] if seq <= tr.stored else [])
        if seq > len(tr.applied):  # sent before the state of a failed write arrived
            self.gaps += 1
            expected = len(tr.applied)
            return [
                {
                    "type": "error",
                    "code": "seq_gap",
                    "message": "gap",
                    "seq": seq,
                    "expected": expected,
                    "episode": tr.id,
                }
            ]
        fault = self.faults.pop(self.fresh, None)
        if fault == "too_fast":
            return [{"type": "error", "code": "too_fast", "message": "at least 30 ms", "seq": seq}]
        if fault == "rate_limited":  # the frame is dropped; the error names no key
            return [{"type": "error", "code": "rate_limited", "message": "too many frames"}]
        self.fresh += 1
        result = self.world.step(tr.state, KEYS.index(frame["key"]))
        tr.state = result.state
        tr.applied.append(KEYS.index(frame["key"]))
        goal = self.world.goal_state_index(tr.state)
        tr.done = goal >= 0 or len(tr.applied) >= MAX_KEYS_PER_TRIAL
        tr.reached = goal == tr.goal
        out = [self.step(tr, seq)]
        if fault == "write_failed":  # nothing since the last ack was stored: roll back
            del tr.applied[tr.stored + 1 :]
            tr.state = self.replay(tr)
            tr.done = tr.reached = False
            return out + [
                {
                    "type": "error",
                    "code": "write_failed",
                    "message": "not stored",
                    "episode": tr.id,
                },
                self.state(),
            ]
        if tr.done or (seq + 1) % self.ack_every == 0:
            out += self.flush(tr)
        return out

    def replay(self, tr: Trial) -> int:
        s = self.world.start_state
        for u in tr.applied:
            s = self.world.step(s, u).state
        return s

    def step(self, tr: Trial, seq: int) -> dict[str, Any]:
        s = self.world.start_state
        for u in tr.applied[: seq + 1]:
            s = self.world.step(s, u).state
        x, y, mode = self.world.coords(s)
        last = seq == len(tr.applied) - 1
        return {
            "type": "step",
            "episode": tr.id,
            "seq": seq,
            "effect": "moved",
            "action": "keep",
            "x": x,
            "y": y,
            "mode": "HV"[mode],
            "done": tr.done and last,
            "reached": tr.reached and last,
        }

    def ack(self, tr: Trial) -> dict[str, Any]:
        return {"type": "ack", "episode": tr.id, "seq": tr.stored}

    def dropped(self) -> None:
        """The client went: the writer still stores what was applied."""
        if self.current < len(self.trials):
            self.flush(self.trials[self.current])


class FakeSocket:
    def __init__(self, server: FakeServer) -> None:
        self.server = server
        self.inbox: asyncio.Queue[str | CloseFrame] = asyncio.Queue()
        self.closed = False
        self.helloed = False

    async def send(self, text: str) -> None:
        frame = parse_client_frame(text).model_dump()  # the server's own strict parsing
        if frame["type"] == "hello":
            answers = self.server.hello(frame)
            if self.server.close_with is not None:
                self.inbox.put_nowait(CloseFrame(int(self.server.close_with), "closed"))
                return
        else:
            answers = self.server.key(frame)
        for answer in answers:
            self.inbox.put_nowait(json.dumps(answer))

    async def recv(self) -> str:
        item = await self.inbox.get()
        if isinstance(item, CloseFrame):
            raise ConnectionClosedError(item, None)
        return item

    async def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.server.dropped()


def _connect_to(server: FakeServer) -> Callable[..., Any]:
    @asynccontextmanager
    async def connect(url: str, **_: Any) -> AsyncIterator[FakeSocket]:
        assert url.endswith("/ws")
        assert "token" not in url
        ws = FakeSocket(server)
        try:
            yield ws
        finally:
            await ws.close()

    return connect


def _play(
    monkeypatch: pytest.MonkeyPatch, server: FakeServer, **config: Any
) -> tuple[Bot, BaseException | None]:
    monkeypatch.setattr(bot_client, "connect", _connect_to(server))
    bot = Bot(BotConfig(url="http://127.0.0.1:9", reconnect_delay_ms=0, **config), 0)
    bot.token = "token-0"
    bot.result.joined = True
    error: BaseException | None = None
    try:
        asyncio.run(asyncio.wait_for(bot._play(), 20))
    except BotError as exc:
        error = exc
    for book in bot.books.values():
        if not book.closed:
            bot._close_episode(book)
    return bot, error


def _assert_clean(error: BaseException | None, errors: list[str]) -> None:
    assert error is None
    assert errors == []


def _steps(server: FakeServer) -> int:
    return sum(t.stored + 1 for t in server.trials)


def test_steps_come_before_acks_and_one_ack_covers_several_keys(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    server = FakeServer(ack_every=3)
    bot, error = _play(monkeypatch, server)
    r = bot.result
    _assert_clean(error, r.errors)
    assert bot.finished
    assert (r.episodes, r.lost_steps, r.acked_mismatch, r.resent) == (3, 0, 0, 0)
    assert r.steps == r.keys_sent == _steps(server) > 0
    assert len(r.rtts) == r.keys_sent
    first = server.hellos[0]
    assert first["token"] == "token-0"
    assert (first["episode"], first["last_ack"], first["reload"]) == (None, -1, True)


def test_a_drop_reconnects_with_episode_and_last_ack_and_loses_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    server = FakeServer(trials=4, ack_every=4)
    bot, error = _play(monkeypatch, server, drop_every=3)
    r = bot.result
    _assert_clean(error, r.errors)
    assert r.drops > 0
    assert r.connections == 1 + r.drops
    assert r.in_flight_at_drop >= r.drops
    assert (r.episodes, r.lost_steps, r.acked_mismatch) == (4, 0, 0)
    assert r.steps == r.keys_sent == _steps(server)
    again = server.hellos[1:]
    assert again
    assert all(h["reload"] is False and h["episode"] for h in again)
    assert all(h["last_ack"] >= -1 for h in again)


def test_a_failed_write_resends_the_keys_after_the_states_acked(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    server = FakeServer(ack_every=5, faults={1: "write_failed"})
    bot, error = _play(monkeypatch, server)
    r = bot.result
    _assert_clean(error, r.errors)
    assert r.write_failed == 1
    assert r.resent > 0  # the keys after acked were sent again, in order
    # the key sent before the state came back as seq_gap: expected, not an error
    assert server.gaps == 1
    assert (r.lost_steps, r.acked_mismatch) == (0, 0)
    assert r.steps == _steps(server)


def test_too_fast_and_rate_limited_send_the_same_key_again_later(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    server = FakeServer(faults={1: "too_fast", 3: "rate_limited"})
    bot, error = _play(monkeypatch, server)
    r = bot.result
    _assert_clean(error, r.errors)
    assert (r.too_fast, r.rate_limited) == (1, 1)
    assert bot.pace_s >= 0.030  # "at least 30 ms": the bot keeps its keys that far apart
    assert (r.lost_steps, r.acked_mismatch) == (0, 0)
    assert r.steps == r.keys_sent == _steps(server)


@pytest.mark.parametrize("code", [Close.BAD_TOKEN, Close.EXCLUDED, Close.SUPERSEDED])
def test_no_reconnect_after_a_final_close(monkeypatch: pytest.MonkeyPatch, code: Close) -> None:
    server = FakeServer()
    server.close_with = code
    bot, error = _play(monkeypatch, server)
    assert isinstance(error, BotError)
    assert code.name in str(error)
    assert len(server.hellos) == 1
    assert bot.result.connections == 1


def test_a_server_fault_close_reconnects_with_backoff_until_the_outage_limit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    server = FakeServer()
    server.close_with = Close.SERVER_ERROR
    monkeypatch.setattr(bot_client, "BACKOFF_FIRST_S", 0.01)
    t0 = time.perf_counter()
    bot, error = _play(monkeypatch, server, outage_s=0.5, backoff_max_s=0.04)
    seconds = time.perf_counter() - t0
    assert isinstance(error, BotError)
    assert "outage_s 0.5" in str(error)
    assert 0.5 <= seconds < 5
    r = bot.result
    # every close was ridden out until the limit: reconnects, not errors
    assert len(server.hellos) == r.connections == r.reconnects + 1 > 5
    assert r.close_codes == {"close 1011 SERVER_ERROR": r.reconnects + 1}
    assert r.errors == []
    assert all("SERVER_ERROR" in e for e in r.incidents)


def test_a_step_or_ack_for_a_key_never_sent_is_counted(monkeypatch: pytest.MonkeyPatch) -> None:
    server = FakeServer(trials=1)
    original = server.key

    def key(frame: dict[str, Any]) -> list[dict[str, Any]]:
        out = original(frame)
        if frame["seq"] == 0:
            out.append({"type": "ack", "episode": frame["episode"], "seq": 99})
        return out

    server.key = key  # type: ignore[method-assign]
    bot, _ = _play(monkeypatch, server)
    assert bot.result.acked_mismatch == 1
    assert any("never sent" in e for e in bot.result.errors)


def _http_bot(
    monkeypatch: pytest.MonkeyPatch,
    handler: Callable[[httpx2.Request], httpx2.Response],
    **config: Any,
) -> Bot:
    """A bot whose HTTP calls go to ``handler`` (no server), quickly retried; ``config``
    overrides its BotConfig."""
    real = httpx2.AsyncClient

    def client(**kwargs: Any) -> httpx2.AsyncClient:
        kwargs.pop("limits", None)
        return real(transport=httpx2.MockTransport(handler), **kwargs)

    monkeypatch.setattr(httpx2, "AsyncClient", client)
    monkeypatch.setattr(bot_client, "BACKOFF_FIRST_S", 0.01)
    settings: dict[str, Any] = {"outage_s": 2.0, "backoff_max_s": 0.05, **config}
    return Bot(BotConfig(url="http://127.0.0.1:9", **settings), 0)


def test_a_repeated_join_that_is_refused_is_reported_not_raised(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The join's answer is lost (the server stored the place); the repeat is refused as
    a server that wants proof of a re-join would: the bot ends with an error that says
    so, and no exception escapes."""
    joins: list[str] = []

    def handler(request: httpx2.Request) -> httpx2.Response:
        if request.url.path == "/healthz":
            return httpx2.Response(200, json={"status": "ok"})
        body = json.loads(request.content)
        if body["assignment_id"] == bot_client.PREVIEW_ASSIGNMENT:
            return httpx2.Response(409, json={"detail": "this is a preview"})
        joins.append(body["worker_id"])
        if len(joins) == 1:
            raise httpx2.ReadError("the answer was lost", request=request)
        return httpx2.Response(409, json={"detail": "a re-join must present the old token"})

    bot = _http_bot(monkeypatch, handler)
    r = asyncio.run(bot.run())
    assert len(joins) == 2  # the same join, sent again once
    assert (r.joined, r.completed, r.http_retries) == (False, False, 1)
    assert len(r.errors) == 1
    assert "a repeat of a join whose answer was lost was refused with 409" in r.errors[0]
    assert "present the old token" in r.errors[0]


def test_http_5xx_and_connection_errors_are_retried_until_the_outage_limit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[str] = []

    def handler(request: httpx2.Request) -> httpx2.Response:
        calls.append(request.url.path)
        if len(calls) % 2:
            raise httpx2.ConnectError("refused", request=request)
        return httpx2.Response(503, json={"status": "unavailable"})

    bot = _http_bot(monkeypatch, handler)
    t0 = time.perf_counter()
    r = asyncio.run(bot.run())
    assert 2.0 <= time.perf_counter() - t0 < 10
    assert set(calls) == {"/healthz"}
    assert r.http_retries == len(calls) - 1 > 5
    assert len(r.errors) == 1
    assert "outage_s 2" in r.errors[0]
    assert "503" in r.errors[0] or "ConnectError" in r.errors[0]
