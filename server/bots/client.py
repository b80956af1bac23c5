"""One headless bot: a simulated user playing the study as one MTurk sandbox worker.

The bot speaks to the server exactly as the pages do, over real HTTP (``httpx2``) and a
real websocket (``websockets``), docs/protocol.md:

1. preview: ``GET /healthz``, then ``POST /api/join`` with the preview assignment id
   ``ASSIGNMENT_ID_NOT_AVAILABLE``, which must be refused with 409;
2. ``POST /api/join`` (worker ``bot-<run id>-<n>``) and ``POST /api/consent``;
3. the websocket: ``hello``, then every trial (practice included) key by key, the keys
   chosen by a simulated user (server.engine.users) from what the frames show; keys are
   numbered per episode from 0 and kept until acknowledged; with ``drop_every`` the
   socket is closed right after every N-th key, before its answer, and the bot
   reconnects with ``hello`` + ``last_ack`` and re-sends what was not acknowledged;
4. ``POST /api/survey`` (random Likert answers) and ``POST /api/submit`` with the MTurk
   sandbox as ``turk_submit_to``; the returned ``mturk_action`` is checked.

Every bot stops by itself: a wall-clock limit (``timeout_s``) and a key budget
(``max_keys``). Only loopback servers are allowed (:func:`check_loopback`).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import re
import time
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import httpx2
import numpy as np
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

from server.engine import INPUT_NAMES, World, make_user, parse_map
from server.engine.users import Observation, SimulatedUser

__all__ = ["Bot", "BotConfig", "BotError", "BotResult", "check_loopback"]

PREVIEW_ASSIGNMENT = "ASSIGNMENT_ID_NOT_AVAILABLE"
SANDBOX = "https://workersandbox.mturk.com"
SANDBOX_ACTION = f"{SANDBOX}/mturk/externalSubmit"
LIKERT_ITEMS = ("control", "helpfulness", "frustration")  # the default survey's items
MAX_CONSECUTIVE_FAILURES = 5
_INPUT = {name: i for i, name in enumerate(INPUT_NAMES)}
_MS = re.compile(r"(\d+)\s*ms")


class BotError(RuntimeError):
    """The flow cannot go on (a refused request, a bad answer, a budget spent)."""


def check_loopback(url: str) -> str:
    """``url`` with no trailing slash, if it is http(s) on this machine; else ValueError.

    Allowed hosts: ``localhost``, 127.0.0.0/8 and ``::1``. Bots must never load a server
    anywhere else.
    """
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https"):
        raise ValueError(f"bots need an http:// or https:// URL, got {url!r}")
    host = parts.hostname or ""
    ok = host == "localhost"
    if not ok:
        try:
            ok = ipaddress.ip_address(host).is_loopback
        except ValueError:
            ok = False
    if not ok:
        raise ValueError(
            f"bots only play against a server on this machine (localhost, 127.0.0.0/8, ::1); "
            f"refusing {host or url!r}"
        )
    return url.rstrip("/")


@dataclass(frozen=True)
class BotConfig:
    """What every bot of a run shares."""

    url: str
    population: str = "boltzmann"
    user_params: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    run_id: str = "run"
    platform: str = "mturk"  # or "bot"
    drop_every: int = 0  # close the socket after every N-th key, before its answer (0: never)
    think_ms: float = 0.0  # least time between two keys (the bot also adapts to too_fast)
    reconnect_delay_ms: float = 50.0  # pause after a drop of ours, as a page reload takes
    timeout_s: float = 120.0  # wall-clock limit of one bot
    max_keys: int = 5000  # key budget of one bot (fresh keys, re-sent ones not counted)
    answer_timeout_s: float = 30.0  # the longest wait for one frame


@dataclass
class BotResult:
    """What one bot did. ``steps``: distinct keys the server acknowledged (explicitly, or
    implicitly by moving on to the next trial after a drop, ``implied_acks``);
    ``lost_steps``: keys of finished episodes that were sent and never acknowledged;
    ``acked_mismatch``: acks or steps for a sequence number never sent; ``rtts``: ms from
    sending a fresh key to its ``step`` frame."""

    worker_id: str
    completed: bool = False
    preview_checked: bool = False
    joined: bool = False
    submitted: bool = False
    episodes: int = 0
    steps: int = 0
    keys_sent: int = 0
    resent: int = 0
    implied_acks: int = 0
    lost_steps: int = 0
    acked_mismatch: int = 0
    too_fast: int = 0
    drops: int = 0
    connections: int = 0
    errors: list[str] = field(default_factory=list)
    rtts: list[float] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class _Episode:
    id: str
    sent: dict[int, str] = field(default_factory=dict)  # seq -> key name
    acked: int = -1  # every seq <= acked is durable
    implied: set[int] = field(default_factory=set)
    done: bool = False

    def unacked(self) -> list[int]:
        return sorted(q for q in self.sent if q > self.acked and q not in self.implied)


class _Dropped(Exception):
    """Raised inside a session to close the socket on purpose (fault injection)."""


class Bot:
    """One worker. ``await Bot(config, n).run()`` returns its :class:`BotResult`."""

    def __init__(self, config: BotConfig, index: int) -> None:
        self.cfg = config
        self.url = check_loopback(config.url)
        self.index = index
        self.worker_id = f"bot-{config.run_id}-{index}"
        self.result = BotResult(self.worker_id)
        self.rng = np.random.default_rng([config.seed, index])
        self.user: SimulatedUser = make_user(config.population, **config.user_params)
        self.finished = False  # the server said finished: true
        self.episode: _Episode | None = None
        self.world: World | None = None
        self._worlds: dict[str, World] = {}
        self.x = self.y = self.mode = 0
        self.t = 0
        self.last_input = -1
        self.switched = False
        self.pace_s = config.think_ms / 1000.0
        self.last_send = -1e9
        self.t0 = time.perf_counter()
        self.token = ""
        self.phase = "preview"

    # -- the whole flow ----------------------------------------------------------------
    async def run(self) -> BotResult:
        try:
            async with asyncio.timeout(self.cfg.timeout_s):
                async with httpx2.AsyncClient(
                    base_url=self.url, timeout=self.cfg.answer_timeout_s, trust_env=False
                ) as http:
                    await self._preview(http)
                    self.phase = "join"
                    await self._join(http)
                    self.phase = "play"
                    await self._play()
                    self.phase = "survey/submit"
                    await self._finish(http)
        except TimeoutError:
            self.result.errors.append(f"{self.phase}: timed out after {self.cfg.timeout_s:g} s")
        except BotError as exc:
            self.result.errors.append(str(exc))
        except (httpx2.HTTPError, OSError, ConnectionClosed, InvalidHandshake) as exc:
            self.result.errors.append(f"{self.phase}: {type(exc).__name__}: {exc}")
        self.result.completed = self.result.submitted
        self.result.seconds = time.perf_counter() - self.t0
        return self.result

    async def _preview(self, http: httpx2.AsyncClient) -> None:
        r = await http.get("/healthz")
        if r.status_code != 200 or r.json().get("status") != "ok":
            raise BotError(f"/healthz answered {r.status_code}: {r.text[:200]}")
        r = await http.post(
            "/api/join",
            json={
                "platform": self.cfg.platform,
                "worker_id": self.worker_id,
                "assignment_id": PREVIEW_ASSIGNMENT,
                "hit_id": f"bot-{self.cfg.run_id}-HIT",
            },
        )
        if r.status_code != 409:
            raise BotError(f"a preview join must be refused with 409, got {r.status_code}")
        self.result.preview_checked = True

    async def _join(self, http: httpx2.AsyncClient) -> None:
        r = await http.post(
            "/api/join",
            json={
                "platform": self.cfg.platform,
                "worker_id": self.worker_id,
                "assignment_id": f"{self.worker_id}-A",
                "hit_id": f"bot-{self.cfg.run_id}-HIT",
            },
        )
        if r.status_code != 201:
            raise BotError(f"join answered {r.status_code}: {r.text[:200]}")
        self.token = r.json()["token"]
        self.result.joined = True
        r = await http.post("/api/consent", headers=self._auth())
        if r.status_code != 200 or r.json().get("status") != "consented":
            raise BotError(f"consent answered {r.status_code}: {r.text[:200]}")

    async def _finish(self, http: httpx2.AsyncClient) -> None:
        r = await http.get("/api/me", headers=self._auth())
        if r.status_code != 200 or r.json().get("status") != "completed":
            raise BotError(f"after the trials /api/me says {r.status_code}: {r.text[:200]}")
        answers: dict[str, str | int] = {
            item: int(self.rng.integers(1, 8)) for item in LIKERT_ITEMS
        }
        answers["comments"] = f"headless bot {self.worker_id} ({self.cfg.population})"
        r = await http.post("/api/survey", headers=self._auth(), json={"answers": answers})
        if r.status_code != 200:
            raise BotError(f"survey answered {r.status_code}: {r.text[:200]}")
        body: dict[str, Any] = {}
        if self.cfg.platform == "mturk":
            body["turk_submit_to"] = SANDBOX
        r = await http.post("/api/submit", headers=self._auth(), json=body)
        if r.status_code != 200:
            raise BotError(f"submit answered {r.status_code}: {r.text[:200]}")
        out = r.json()
        if out.get("status") != "submitted":
            raise BotError(f"submit left the status at {out.get('status')!r}")
        if self.cfg.platform == "mturk" and (
            out.get("mturk_action") != SANDBOX_ACTION
            or out.get("assignment_id") != f"{self.worker_id}-A"
        ):
            raise BotError(f"submit gave the wrong form target: {out}")
        self.result.submitted = True

    def _auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    # -- the websocket -------------------------------------------------------------------
    def _ws_url(self) -> str:
        parts = urlsplit(self.url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        return f"{scheme}://{parts.netloc}{parts.path}/ws?token={self.token}"

    async def _play(self) -> None:
        failures = 0
        while not self.finished:
            try:
                async with connect(
                    self._ws_url(),
                    proxy=None,
                    open_timeout=self.cfg.answer_timeout_s,
                    close_timeout=2,
                    compression=None,
                    max_size=2**20,
                ) as ws:
                    self.result.connections += 1
                    await self._session(ws)
                failures = 0
            except _Dropped:
                self.result.drops += 1
                await asyncio.sleep(self.cfg.reconnect_delay_ms / 1000.0)
            except InvalidStatus as exc:  # refused before the upgrade (e.g. bad token)
                raise BotError(f"websocket refused: {exc}") from None
            except (ConnectionClosed, OSError) as exc:  # not a drop of ours: reconnect
                failures += 1
                self.result.errors.append(f"connection lost: {type(exc).__name__}: {exc}")
                if failures >= MAX_CONSECUTIVE_FAILURES:
                    raise BotError(f"{failures} connections in a row failed") from None
                await asyncio.sleep(0.05 * failures)

    async def _session(self, ws: ClientConnection) -> None:
        ep = self.episode
        await self._send(
            ws,
            {
                "type": "hello",
                "episode": ep.id if ep else None,
                "last_ack": ep.acked if ep else -1,
            },
        )
        state = await self._until_state(ws)
        while True:
            self._on_state(state)
            if self.finished:
                return
            ep = self.episode
            assert ep is not None
            for seq in ep.unacked():  # the client keeps every unacknowledged key
                if ep.done:
                    break
                self.result.resent += 1
                await self._key(ws, seq, ep.sent[seq], fresh=False)
            while not ep.done:
                if self.result.keys_sent >= self.cfg.max_keys:
                    raise BotError(f"key budget of {self.cfg.max_keys} spent")
                key = self._choose()
                seq = max(ep.sent, default=-1) + 1
                ep.sent[seq] = key
                self.last_input = _INPUT[key]
                self.result.keys_sent += 1
                drop = self.cfg.drop_every > 0 and self.result.keys_sent % self.cfg.drop_every == 0
                await self._key(ws, seq, key, fresh=True, drop=drop)
            state = await self._until_state(ws)

    def _choose(self) -> str:
        assert self.world is not None
        s = self.world.state(self.x, self.y, self.mode)
        obs = Observation(s, self.x, self.y, self.mode, self.switched, self.last_input, self.t)
        return INPUT_NAMES[self.user.act(obs, self.rng)]

    async def _key(
        self, ws: ClientConnection, seq: int, key: str, *, fresh: bool, drop: bool = False
    ) -> None:
        """Send one key and read frames up to its ``step`` (re-sending it after too_fast)."""
        while True:
            wait = self.last_send + self.pace_s - time.perf_counter()
            if wait > 0:
                await asyncio.sleep(wait)
            sent_at = self.last_send = time.perf_counter()
            await self._send(
                ws,
                {
                    "type": "key",
                    "seq": seq,
                    "key": key,
                    # the page's Date.now(): milliseconds since 1970 (docs/data.md)
                    "client_ms": round(time.time() * 1000.0, 3),
                },
            )
            if drop:  # close before reading the answer: the key may or may not be stored
                await ws.close()
                raise _Dropped
            while True:
                frame = await self._recv(ws)
                kind = frame.get("type")
                if kind == "step" and frame.get("seq") == seq:
                    if fresh:
                        self.result.rtts.append((time.perf_counter() - sent_at) * 1000.0)
                    return
                if kind == "error" and frame.get("seq") == seq:
                    if frame.get("code") == "too_fast":
                        self.result.too_fast += 1
                        m = _MS.search(str(frame.get("message", "")))
                        floor = (int(m.group(1)) if m else 50) / 1000.0 + 0.002
                        self.pace_s = max(self.pace_s, floor)
                        break  # wait, then send the same key again
                    raise BotError(
                        f"key {seq} refused: {frame.get('code')}: {frame.get('message')}"
                    )

    async def _until_state(self, ws: ClientConnection) -> dict[str, Any]:
        while True:
            frame = await self._recv(ws)
            if frame.get("type") == "state":
                return frame

    async def _send(self, ws: ClientConnection, frame: dict[str, Any]) -> None:
        await ws.send(json.dumps(frame))

    async def _recv(self, ws: ClientConnection) -> dict[str, Any]:
        """The next frame; ``step``, ``ack`` and ``error`` frames update the bot first."""
        try:
            raw = await asyncio.wait_for(ws.recv(), self.cfg.answer_timeout_s)
        except TimeoutError:
            raise BotError(f"no frame within {self.cfg.answer_timeout_s:g} s") from None
        frame = json.loads(raw)
        if not isinstance(frame, dict):
            raise BotError(f"the server sent a frame that is not an object: {raw!r:.200}")
        kind = frame.get("type")
        ep = self.episode
        if kind == "step" and ep is not None:
            seq = frame["seq"]
            if seq not in ep.sent:
                self.result.acked_mismatch += 1
                self.result.errors.append(f"step for key {seq}, never sent (episode {ep.id})")
                return frame
            self.x, self.y, self.mode = frame["x"], frame["y"], "HV".index(frame["mode"])
            self.switched = frame["action"] == "switch"
            self.t = seq + 1
            if frame["done"] and not ep.done:
                ep.done = True
                self.user.end_trial(reached=bool(frame["reached"]))
        elif kind == "ack" and ep is not None:
            seq = frame["seq"]
            if seq not in ep.sent:
                self.result.acked_mismatch += 1
                self.result.errors.append(f"ack for key {seq}, never sent (episode {ep.id})")
            elif seq > ep.acked:
                ep.acked = seq
        elif kind == "error" and frame.get("code") != "too_fast" and frame.get("seq") is None:
            self.result.errors.append(f"error frame {frame.get('code')}: {frame.get('message')}")
        return frame

    def _on_state(self, state: dict[str, Any]) -> None:
        """A ``state`` frame: the same episode again (a reconnect), the next one, or the end."""
        ep = self.episode
        finished = bool(state.get("finished"))
        new_id = "" if finished else str(state["episode"])
        if ep is not None and ep.id != new_id:
            self._close_episode(ep)
        if finished:
            self.episode = None
            self.finished = True
            return
        if ep is None or ep.id != new_id:
            self.episode = _Episode(new_id)
            rows = state["map"]["rows"]
            name = state["map"]["name"]
            world = self._worlds.get(name)
            if world is None:
                world = self._worlds[name] = World(parse_map("\n".join(rows)))
            self.world = world
            self.user.begin_trial(world, int(state["goal"]))
            self.last_input = -1
        self.x, self.y, self.mode = state["x"], state["y"], "HV".index(state["mode"])
        self.t = int(state["t"])
        if int(state["t"]) == 0:
            self.switched = False

    def _close_episode(self, ep: _Episode) -> None:
        if not ep.done:
            # The server moved on although the bot never saw the last step. It only does so
            # once a key ended the trial, and keys are applied in order; every step the bot
            # saw was not the last (else it would not have sent another key), so the key
            # that ended it is the last one sent, and it and every key before it are
            # stored. Count the keys not acknowledged yet as acknowledged by moving on.
            ep.implied.update(ep.unacked())
            self.result.implied_acks += len(ep.implied)
            ep.done = True
            self.user.end_trial(reached=False)  # not seen; the bot cannot tell
        lost = ep.unacked()
        self.result.lost_steps += len(lost)
        if lost:
            self.result.errors.append(f"episode {ep.id}: keys {lost} never acknowledged")
        self.result.steps += (ep.acked + 1) + len(ep.implied)
        self.result.episodes += 1
