"""One headless bot: a simulated user playing the study as one MTurk sandbox worker.

The bot speaks to the server exactly as the pages do, over real HTTP (``httpx2``) and a
real websocket (``websockets``), with the frames and codes of docs/protocol.md imported
from ``server.study.protocol`` (so a change to the contract breaks the bots, not only
the page):

1. preview: ``GET /healthz``, then ``POST /api/join`` with the preview assignment id
   ``ASSIGNMENT_ID_NOT_AVAILABLE``, which must be refused with 409;
2. ``POST /api/join`` (worker ``bot-<run id>-<n>``) and ``POST /api/consent``;
3. the websocket ``/ws``: ``hello`` with the token, then every trial (practice included)
   key by key, the keys chosen by a simulated user (server.engine.users) from what the
   frames show. Keys are numbered per episode from 0 and kept until acknowledged; the
   next key is sent once the last one's ``step`` arrived, without waiting for its
   ``ack`` (which follows when the key is stored, and may cover several keys). After a
   ``state`` (a reconnect, a failed write) the keys after its ``acked`` are re-sent. With
   ``drop_every`` the socket is closed right after every N-th key, before its answer,
   and the bot reconnects with ``hello`` + ``episode`` + ``last_ack``;
4. ``POST /api/survey`` (random answers to the items ``GET /api/me`` lists for the
   bot's condition) and ``POST /api/submit`` with the MTurk
   sandbox as ``turk_submit_to``; the returned ``mturk_action`` is checked.

The bot is also a checker: a ``step`` or ``ack`` for a key it never sent
(``acked_mismatch``) and a key of an ended trial never acknowledged (``lost_steps``) are
counted, and so is every frame the protocol module refuses to parse.

A bot rides out a server that cannot answer for a while (docs/bots.md, "Riding out an
outage"): refused or lost connections, closes other than the final ones, HTTP 5xx and
failed writes are retried with a capped exponential backoff for up to ``outage_s``
seconds; every HTTP call it makes is safe to repeat, and the join is sent once (again
only if its answer never came). A server that says "not now" is waited for, as a
well-behaved HTTP client does (docs/bots.md, "Too many requests"): a 429 (and a 503) is
sent again after its ``Retry-After`` (seconds or an HTTP date), jittered, at most
``throttle_s`` seconds in all per call and :data:`MAX_THROTTLED` times; a wait that would
pass that, or the bot's ``timeout_s``, ends the bot at once with the reason.
``BotResult`` lists per episode the seqs sent and acknowledged, so a test can compare
them with the database after a fault, and ``failure`` names in a few words why a bot did
not complete (the step and the status: ``join: HTTP 429, Retry-After past the wait cap``).

Every bot stops by itself: a wall-clock limit (``timeout_s``) and a key budget
(``max_keys``). Only loopback servers are allowed
(:func:`~server.bots.config.check_loopback`). What a bot is told and reports, and its
limits, are server/bots/config.py.

Why one module: a :class:`Bot` is one worker's sequence of HTTP calls and websocket
frames that share its keys in flight, its episode books, its outage clock and its
result; the HTTP half and the socket half hand each other that state at every step
(a failed write, a reconnect, a throttled join), so they read best in one place.
"""

from __future__ import annotations

import asyncio
import re
import secrets
import time
from dataclasses import dataclass, field
from typing import Annotated, Any, cast
from urllib.parse import urlsplit

import httpx2
import numpy as np
from pydantic import Field, TypeAdapter, ValidationError
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

from server.bots.config import (
    BACKOFF_FIRST_S,
    CLIENT_FAULT_CLOSES,
    FINAL_CLOSES,
    MAX_INCIDENTS,
    MAX_THROTTLED,
    PREVIEW_ASSIGNMENT,
    SANDBOX,
    SANDBOX_ACTION,
    BotConfig,
    BotError,
    BotResult,
    Resync,
    check_loopback,
    close_name,
    retry_after_s,
)
from server.bots.timed import (
    InputLog,
    TimedTrial,
    new_timed_user,
    on_state,
    play_timed,
    send_log,
)
from server.engine import INPUT_NAMES, World, make_user, parse_map
from server.engine.users import Observation, SimulatedUser
from server.study.protocol import (
    Ack,
    ErrorCode,
    ErrorFrame,
    Hello,
    KeyFrame,
    KeyName,
    Logged,
    MapInfo,
    Pong,
    State,
    StepFrame,
)

__all__ = ["Bot", "ServerFrame"]

SLOW_DOWN_MS = 50  # pace after a too_fast / rate_limited whose message names no interval
# Refused keys to slow down for and send again; answers to a hello that end the flow.
RETRY_LATER = frozenset({ErrorCode.TOO_FAST, ErrorCode.RATE_LIMITED})
STALE_ANSWERS = RETRY_LATER | {ErrorCode.WRITE_FAILED, ErrorCode.SEQ_GAP}
HELLO_REFUSALS = frozenset(
    {ErrorCode.BAD_TOKEN, ErrorCode.NOT_PLAYING, ErrorCode.EXCLUDED, ErrorCode.HELLO_FIRST}
)
# What a state of an unfinished study must carry (docs/protocol.md, state fields).
PLAYING_FIELDS = ("episode", "trial", "practice", "map", "goal", "t", "x", "y", "mode", "done")
_INPUT = {name: i for i, name in enumerate(INPUT_NAMES)}
_MS = re.compile(r"(\d+)\s*ms")

_Frames = State | StepFrame | Ack | Logged | ErrorFrame | Pong
ServerFrame = Annotated[_Frames, Field(discriminator="type")]
_SERVER_FRAME: TypeAdapter[_Frames] = TypeAdapter(ServerFrame)


@dataclass
class _Episode:
    """The bot's book of one episode: every key it sent, and what is acknowledged."""

    id: str
    sent: dict[int, str] = field(default_factory=dict)  # seq -> key name
    acked: int = -1  # every seq <= acked is durable
    done: bool = False  # a step (or the state) said the trial is over
    user_ended: bool = False  # the simulated user was told the trial ended
    closed: bool = False  # the server moved on: counted, never re-sent
    # a timed bot's input log, and each key frame's display facts (sent again as first)
    log: InputLog = field(default_factory=InputLog)
    screens: dict[int, dict[str, Any]] = field(default_factory=dict)

    def pending(self) -> list[int]:
        """The keys to keep (and re-send after a ``state``): sent, not acknowledged."""
        return sorted(q for q in self.sent if q > self.acked)


class _Dropped(Exception):
    """Raised inside a session to close the socket on purpose (fault injection)."""


class Bot:
    """One worker. ``await Bot(config, n).run()`` returns its :class:`BotResult`."""

    def __init__(self, config: BotConfig, index: int) -> None:
        self.cfg = config
        self.url = check_loopback(config.url)
        self.index = index
        self.worker_id = f"bot-{config.run_id}-{index}"
        # the resume key this bot proposes at its join (docs/participants.md)
        self.resume_key = secrets.token_urlsafe(32)
        self.result = BotResult(self.worker_id)
        self.rng = np.random.default_rng([config.seed, index])
        # the waits' jitter draws from a stream of its own: the keys a bot presses do not
        # depend on how often the server made it wait
        self.timing_rng = np.random.default_rng([config.seed, index, 1])
        self.user: SimulatedUser = make_user(config.population, **config.user_params)
        self.finished = False  # the server said finished: true
        self.episode: _Episode | None = None  # the one being played
        self.books: dict[str, _Episode] = {}  # every episode seen, by id
        self.world: World | None = None
        self._worlds: dict[str, World] = {}
        self.x = self.y = self.mode = 0
        self.t = 0
        self.last_input = -1
        self.switched = False
        self.timed: TimedTrial | None = None  # a timed bot's trial on its clock
        # the next trial's state, read while a timed bot waited for its last answers
        self.stashed_state: State | None = None
        # a timed bot keeps an input log, so it names its page in every hello, as the
        # page does (docs/protocol.md, "The input log")
        self.page = secrets.token_urlsafe(12) if config.timing is not None else None
        self.pace_s = config.think_ms / 1000.0
        self.last_send = -1e9
        self.acks_seen = 0  # acks received; a reconnect backoff is reset only by an ack
        self.outage_since: float | None = None  # the first failure since the last progress
        self.failures = 0  # failures since the last progress: the backoff's exponent
        self.write_failed_pending = False  # a write_failed came: pause before re-sending
        self.t0 = time.perf_counter()
        self.token = ""
        self.assignment_id = f"{self.worker_id}-A"  # as sent; then as the join answers it
        self.phase = "preview"

    # -- the whole flow ----------------------------------------------------------------
    async def run(self) -> BotResult:
        try:
            async with asyncio.timeout(self.cfg.timeout_s):
                # No keep-alive: every call gets a connection of its own, so a call is never
                # sent on a pooled connection that a killed or restarted server left
                # behind (a join whose answer is lost that way may have been stored).
                async with httpx2.AsyncClient(
                    base_url=self.url,
                    timeout=self.cfg.answer_timeout_s,
                    trust_env=False,
                    limits=httpx2.Limits(max_keepalive_connections=0),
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
            self.result.failure = f"{self.phase}: timed out (timeout_s)"
        except BotError as exc:
            self.result.errors.append(str(exc))
            self.result.failure = exc.reason
        except (httpx2.HTTPError, OSError, ConnectionClosed, InvalidHandshake) as exc:
            self.result.errors.append(f"{self.phase}: {type(exc).__name__}: {exc}")
            self.result.failure = f"{self.phase}: {type(exc).__name__}"
        self.result.completed = self.result.submitted
        self.result.seconds = time.perf_counter() - self.t0
        for book in self.books.values():
            self.result.sent_seqs[book.id] = sorted(book.sent)
            # an ack of seq covers every key of the episode up to seq
            self.result.acked_seqs[book.id] = [q for q in sorted(book.sent) if q <= book.acked]
        self.result.acked_keys = sum(len(v) for v in self.result.acked_seqs.values())
        self.result.keydowns = sum(len(b.log.downs) for b in self.books.values())
        self.result.keydowns_logged = sum(
            len(b.log.logged & b.log.downs.keys()) for b in self.books.values()
        )
        self.result.shown_logged = sum(b.log.shown_logged for b in self.books.values())
        return self.result

    # -- riding out a server that cannot answer ------------------------------------------
    def _progress(self) -> None:
        """The server answered as it should: the outage (if any) is over."""
        if self.outage_since is not None:
            self.result.longest_outage_s = max(
                self.result.longest_outage_s, time.perf_counter() - self.outage_since
            )
        self.outage_since = None
        self.failures = 0

    async def _failed(self, what: str, *, retry_after: float | None = None) -> None:
        """A transient failure (``what``): wait the backoff (or the ``retry_after`` the
        server asked for, if longer, jittered), or raise :class:`BotError` once the server
        has been failing for longer than ``outage_s`` or asks to wait past it."""
        now = time.perf_counter()
        if self.outage_since is None:
            self.outage_since = now
        self.failures += 1
        lasted = now - self.outage_since
        self._incident(what)
        if lasted > self.cfg.outage_s:
            raise BotError(
                f"{self.phase}: the server failed for {lasted:.1f} s (outage_s "
                f"{self.cfg.outage_s:g}), {self.failures} tries; last: {what}",
                reason=f"{self.phase}: server failing past outage_s",
            )
        wait = self._backoff(self.failures)
        if retry_after is not None:
            if lasted + retry_after > self.cfg.outage_s:
                raise BotError(
                    f"{self.phase}: {what}; Retry-After {retry_after:g} s is past what is "
                    f"left of outage_s {self.cfg.outage_s:g} ({lasted:.1f} s failing)",
                    reason=f"{self.phase}: server failing, Retry-After past outage_s",
                )
            wait = max(wait, self._jittered(retry_after))
        await asyncio.sleep(wait)

    def _incident(self, what: str) -> None:
        if len(self.result.incidents) < MAX_INCIDENTS:
            now = time.perf_counter()
            self.result.incidents.append(f"{now - self.t0:.2f} s {self.phase}: {what}")

    def _jittered(self, retry_after: float) -> float:
        """``retry_after`` plus up to a second and a tenth of it, at random, so that bots
        told the same time do not all come back in the same instant."""
        return retry_after + float(self.timing_rng.uniform(0.0, 1.0 + 0.1 * retry_after))

    async def _throttled(
        self, what: str, retry_after: float | None, *, waited: float, tries: int
    ) -> float:
        """The ``tries``-th 429 of one call (``what``; ``waited`` seconds so far on it):
        wait what the server asked (jittered; the backoff without a ``Retry-After``) and
        return the wait, or raise :class:`BotError` if that would pass ``throttle_s``,
        :data:`MAX_THROTTLED` answers or this bot's ``timeout_s``. The server answered:
        no outage."""
        self._progress()
        self.result.throttled += 1
        wait = self._backoff(tries) if retry_after is None else self._jittered(retry_after)
        asked = "no Retry-After" if retry_after is None else f"Retry-After {retry_after:g} s"
        left = self.cfg.timeout_s - (time.perf_counter() - self.t0)
        if waited + wait > self.cfg.throttle_s or tries > MAX_THROTTLED:
            raise BotError(
                f"{self.phase}: {what} ({asked}); waited {waited:.1f} s of this call's "
                f"throttle_s {self.cfg.throttle_s:g}, {tries} answers 429 (at most "
                f"{MAX_THROTTLED}): giving up",
                reason=f"{self.phase}: HTTP 429, retries exhausted",
            )
        if wait > left:
            raise BotError(
                f"{self.phase}: {what} ({asked}): waiting {wait:.1f} s would pass this "
                f"bot's timeout_s {self.cfg.timeout_s:g} ({left:.1f} s left)",
                reason=f"{self.phase}: HTTP 429, Retry-After past timeout_s",
            )
        self._incident(f"{what} ({asked}), waiting {wait:.1f} s")
        self.result.throttled_s += wait
        await asyncio.sleep(wait)
        return wait

    async def _call(
        self, http: httpx2.AsyncClient, method: str, path: str, **kwargs: Any
    ) -> httpx2.Response:
        """One HTTP call, sent again (capped exponential backoff, for up to ``outage_s``)
        while the server cannot answer it: a connection refused or lost, a timeout, a
        5xx (a 503's ``Retry-After`` is waited for if longer than the backoff); and sent
        again after a 429's ``Retry-After`` (:meth:`_throttled`), which a refused join
        never stored. Only calls that are safe to repeat come here (docs/bots.md); a join
        is repeated as it was, and what a repeat answers is checked by the caller."""
        throttled_s, throttled = 0.0, 0
        while True:
            retry_after = None
            try:
                r = await http.request(method, path, **kwargs)
            except httpx2.TransportError as exc:
                what = f"{method} {path}: {type(exc).__name__}: {exc}"
            else:
                what = f"{method} {path}: {r.status_code} {r.text[:120]}"
                retry_after = retry_after_s(r.headers.get("retry-after"), time.time())
                if r.status_code == 429:
                    throttled += 1
                    throttled_s += await self._throttled(
                        what, retry_after, waited=throttled_s, tries=throttled
                    )
                    self.result.http_retries += 1
                    continue
                if r.status_code < 500:
                    self._progress()
                    return r
            await self._failed(what, retry_after=retry_after)
            self.result.http_retries += 1

    async def _preview(self, http: httpx2.AsyncClient) -> None:
        r = await self._call(http, "GET", "/healthz")  # 503 while the database is down
        if r.status_code != 200 or r.json().get("status") != "ok":
            raise BotError(
                f"/healthz answered {r.status_code}: {r.text[:200]}",
                reason=f"preview: /healthz HTTP {r.status_code}",
            )
        r = await self._call(  # a preview is refused whatever happened before: safe
            http,
            "POST",
            "/api/join",
            json={
                "platform": self.cfg.platform,
                "worker_id": self.worker_id,
                "assignment_id": PREVIEW_ASSIGNMENT,
                "hit_id": f"bot-{self.cfg.run_id}-HIT",
            },
        )
        if r.status_code != 409:
            raise BotError(
                f"a preview join must be refused with 409, got {r.status_code}: {r.text[:200]}",
                reason=f"preview: join HTTP {r.status_code}",
            )
        self.result.preview_checked = True

    async def _join(self, http: httpx2.AsyncClient) -> None:
        """Join once; the token is then kept for the whole flow (never a second join:
        a re-join must prove it is the same client). The one repeat is a join whose
        answer never came (a connection lost, a 5xx): it is sent again as it was, with
        the resume key the bot proposed (``new_key``, made before the first send, as the
        study page does), so that if the first one was stored after all, the repeat
        proves itself and resumes the place. A refusal (409, 403) is an error of this
        bot, reported as such."""
        retries = self.result.http_retries
        r = await self._call(
            http,
            "POST",
            "/api/join",
            json={
                "platform": self.cfg.platform,
                "worker_id": self.worker_id,
                "assignment_id": self.assignment_id,
                "hit_id": f"bot-{self.cfg.run_id}-HIT",
                "new_key": self.resume_key,
                "resume_keys": [self.resume_key],
            },
        )
        repeated = self.result.http_retries > retries
        if r.status_code != 201:
            if repeated and r.status_code in (403, 409):
                raise BotError(
                    f"join: a repeat of a join whose answer was lost was refused with "
                    f"{r.status_code} ({r.text[:200]}): the first may have taken the place, "
                    "and the bot has no token or resume key to prove it is the same worker",
                    reason=f"join: repeated join HTTP {r.status_code}",
                )
            raise BotError(
                f"join answered {r.status_code}: {r.text[:200]}",
                reason=f"join: HTTP {r.status_code}",
            )
        body = r.json()
        self.token = body["token"]
        self.result.participant = body.get("participant")
        # the server may normalise the MTurk ids (trimmed, upper-case) and then names them
        # in its answer: the submit's assignment id is checked against that
        self.assignment_id = body.get("assignment_id") or self.assignment_id
        self.result.joined = True
        if repeated and body.get("resumed"):
            self.result.incidents.append("join: the repeated join resumed the place")
        # consenting twice is harmless (docs/api.md): safe to repeat
        r = await self._call(http, "POST", "/api/consent", headers=self._auth())
        if r.status_code != 200 or r.json().get("status") != "consented":
            raise BotError(
                f"consent answered {r.status_code}: {r.text[:200]}",
                reason=f"join: consent HTTP {r.status_code}",
            )

    async def _finish(self, http: httpx2.AsyncClient) -> None:
        # /api/me reads; the survey is an upsert while the status is completed; a submit
        # repeated answers as the first (docs/api.md): all three are safe to repeat
        r = await self._call(http, "GET", "/api/me", headers=self._auth())
        if r.status_code != 200 or r.json().get("status") != "completed":
            raise BotError(
                f"after the trials /api/me says {r.status_code}: {r.text[:200]}",
                reason=f"survey/submit: /api/me HTTP {r.status_code}",
            )
        answers: dict[str, str | int] = {}
        for item in r.json()["survey"]:  # the items asked under this bot's condition
            if item["kind"] == "likert":
                answers[item["id"]] = int(self.rng.integers(1, int(item["scale"] or 7) + 1))
            else:
                answers[item["id"]] = f"headless bot {self.worker_id} ({self.cfg.population})"
        r = await self._call(
            http, "POST", "/api/survey", headers=self._auth(), json={"answers": answers}
        )
        if r.status_code != 200:
            raise BotError(
                f"survey answered {r.status_code}: {r.text[:200]}",
                reason=f"survey/submit: survey HTTP {r.status_code}",
            )
        body: dict[str, Any] = {}
        if self.cfg.platform == "mturk":
            body["turk_submit_to"] = SANDBOX
        r = await self._call(http, "POST", "/api/submit", headers=self._auth(), json=body)
        if r.status_code != 200:
            raise BotError(
                f"submit answered {r.status_code}: {r.text[:200]}",
                reason=f"survey/submit: submit HTTP {r.status_code}",
            )
        out = r.json()
        if out.get("status") != "submitted":
            raise BotError(
                f"submit left the status at {out.get('status')!r}",
                reason="survey/submit: submit left the status",
            )
        if self.cfg.platform == "mturk" and (
            out.get("mturk_action") != SANDBOX_ACTION
            or out.get("assignment_id") != self.assignment_id
        ):
            raise BotError(
                f"submit gave the wrong form target: {out}",
                reason="survey/submit: wrong form target",
            )
        self.result.submitted = True

    def _auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    # -- the websocket -------------------------------------------------------------------
    def _ws_url(self) -> str:
        """``/ws`` with no token: the token goes in ``hello`` (URLs end up in logs)."""
        parts = urlsplit(self.url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        return f"{scheme}://{parts.netloc}{parts.path}/ws"

    async def _play(self) -> None:
        """Connections until the server says ``finished``: reconnect as the page does
        (capped exponential backoff, reset only by an ack), never after 4401, 4403 or
        4409, and give up once the server has failed for longer than ``outage_s``."""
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
            except _Dropped:
                self.result.drops += 1
                await asyncio.sleep(self.cfg.reconnect_delay_ms / 1000.0)
                continue
            except InvalidStatus as exc:  # the server accepts every upgrade (protocol.md)
                if exc.response.status_code < 500:
                    raise BotError(
                        f"websocket upgrade refused: {exc}",
                        reason=f"play: upgrade HTTP {exc.response.status_code}",
                    ) from None
                kind = why = f"upgrade answered {exc.response.status_code}"
            except (ConnectionClosed, OSError, InvalidHandshake, TimeoutError) as exc:
                # not a drop of ours: a close by the server, a refused or lost connection,
                # a handshake cut short, no handshake answer within answer_timeout_s
                if isinstance(exc, ConnectionClosed):
                    code = exc.rcvd.code if exc.rcvd else None
                    why = close_name(code)
                    if code in FINAL_CLOSES or code in CLIENT_FAULT_CLOSES:
                        raise BotError(
                            f"the server closed the socket: {why}", reason=f"play: close {why}"
                        ) from None
                    kind = f"close {why}"
                else:
                    kind = f"connect failed: {type(exc).__name__}"
                    why = f"{kind}: {exc}" if str(exc) else kind
            else:
                continue  # the session ended with finished: true
            self.result.close_codes[kind] = self.result.close_codes.get(kind, 0) + 1
            await self._failed(f"connection lost ({why}), reconnecting")
            self.result.reconnects += 1

    def _backoff(self, failures: int) -> float:
        base = min(self.cfg.backoff_max_s, BACKOFF_FIRST_S * 2.0 ** (failures - 1))
        return base * float(self.timing_rng.uniform(0.5, 1.0))

    async def _session(self, ws: ClientConnection) -> None:
        ep = self.episode
        hello = Hello(
            type="hello",
            token=self.token,
            episode=ep.id if ep else None,
            last_ack=ep.acked if ep else -1,
            reload=self.result.connections == 1,  # the first is a page load; drops are not
            page=self.page,
        )
        await ws.send(hello.model_dump_json())
        self.write_failed_pending = False  # the state to come says what is stored
        state = await self._until_state(ws)
        again = True  # the log not logged goes again after a new socket's state
        while True:
            try:
                self._on_state(state)
                if self.finished:
                    await self._last_logged(ws)
                    return
                if again and self.cfg.timing is not None:
                    for book in self.books.values():
                        await send_log(ws, book, again=True)
                again = False
                await self._play_episode(ws)
                state = await self._until_state(ws)  # the next trial's, after the last ack
            except Resync as resync:
                state = resync.state
                again = True  # and after a failed write's
            if self.write_failed_pending:  # a failed write: wait before re-sending
                self.write_failed_pending = False
                await self._failed("write_failed, re-sending after the state")

    async def _play_episode(self, ws: ClientConnection) -> None:
        """Re-send what the last ``state`` did not acknowledge, then play to the end."""
        ep = self.episode
        assert ep is not None
        if self.cfg.timing is not None:  # its page sends the unacknowledged keys again
            await play_timed(self, ws, ep)
            return
        for seq in ep.pending():  # the client keeps every unacknowledged key
            if ep.done:
                break
            self.result.resent += 1
            await self._key(ws, ep, seq, fresh=False, screen=ep.screens.get(seq))
        while not ep.done:
            if self.result.keys_sent >= self.cfg.max_keys:
                raise BotError(
                    f"key budget of {self.cfg.max_keys} spent", reason="play: key budget spent"
                )
            key = self._choose()
            seq = max(ep.sent, default=-1) + 1
            ep.sent[seq] = key
            self.last_input = _INPUT[key]
            self.result.keys_sent += 1
            drop = self.cfg.drop_every > 0 and self.result.keys_sent % self.cfg.drop_every == 0
            await self._key(ws, ep, seq, fresh=True, drop=drop)

    def _choose(self) -> str:
        assert self.world is not None
        s = self.world.state(self.x, self.y, self.mode)
        obs = Observation(s, self.x, self.y, self.mode, self.switched, self.last_input, self.t)
        return INPUT_NAMES[self.user.act(obs, self.rng)]

    async def _key(
        self,
        ws: ClientConnection,
        ep: _Episode,
        seq: int,
        *,
        fresh: bool,
        drop: bool = False,
        screen: dict[str, Any] | None = None,
    ) -> StepFrame:
        """Send key ``seq`` and read frames up to its ``step`` (its ``ack`` comes later and
        is handled by :meth:`_recv`); after ``too_fast`` or ``rate_limited``, slow down
        and send the same key again. A ``state`` meanwhile raises :class:`Resync`.
        ``screen``: the key frame's display facts and press time (a timed bot's)."""
        while True:
            wait = self.last_send + self.pace_s - time.perf_counter()
            if wait > 0:
                await asyncio.sleep(wait)
            sent_at = self.last_send = time.perf_counter()
            frame = KeyFrame(
                type="key",
                episode=ep.id,
                seq=seq,
                key=cast(KeyName, ep.sent[seq]),  # INPUT_NAMES are the protocol's KEYS
                # the page's Date.now(): milliseconds since 1970 (docs/data.md); a timed
                # bot's screen facts name the press time instead
                **{"client_ms": round(time.time() * 1000.0, 3), **(screen or {})},
            )
            await ws.send(frame.model_dump_json())
            self.result.key_frames += 1
            if drop:  # close before reading the answer: the key may or may not be stored
                self.result.in_flight_at_drop += len(ep.pending())
                await ws.close()
                raise _Dropped
            while True:
                answer = await self._recv(ws)
                if isinstance(answer, StepFrame) and answer.episode == ep.id and answer.seq == seq:
                    if fresh:
                        self.result.rtts.append((time.perf_counter() - sent_at) * 1000.0)
                    return answer
                if isinstance(answer, State):
                    raise Resync(answer)
                if isinstance(answer, ErrorFrame) and _about(answer, ep.id, seq):
                    if answer.code in RETRY_LATER:
                        self._slow_down(answer)
                        break  # wait, then send the same key again
                    if answer.code in (ErrorCode.WRITE_FAILED, ErrorCode.UNREPLAYABLE):
                        continue  # a state follows
                    raise BotError(
                        f"key {seq} of episode {ep.id} refused: {_text(answer)}",
                        reason=f"play: key refused {answer.code.value}",
                    )
                if isinstance(answer, ErrorFrame):
                    self._stray(answer)

    def _slow_down(self, error: ErrorFrame) -> None:
        """After ``too_fast`` or ``rate_limited``: keep keys at least the interval the
        message names (e.g. "30 ms") apart, plus a little; else SLOW_DOWN_MS."""
        m = _MS.search(error.message)
        floor_s = (int(m.group(1)) if m else SLOW_DOWN_MS) / 1000.0 + 0.002
        if error.code is ErrorCode.RATE_LIMITED and not m:
            floor_s = max(floor_s, self.pace_s * 2)
        self.pace_s = max(self.pace_s, floor_s)

    async def _until_state(self, ws: ClientConnection) -> State:
        if self.stashed_state is not None:
            state, self.stashed_state = self.stashed_state, None
            return state
        while True:
            frame = await self._recv(ws)
            if isinstance(frame, State):
                return frame
            if isinstance(frame, ErrorFrame):
                if frame.code in HELLO_REFUSALS:
                    raise BotError(
                        f"hello refused: {_text(frame)}",
                        reason=f"play: hello refused {frame.code.value}",
                    )
                self._stray(frame)

    async def _last_logged(self, ws: ClientConnection) -> None:
        """The study is over: send what the input log still holds, and wait for its
        ``logged`` before the socket closes (the page keeps its socket open for it)."""
        if self.cfg.timing is None:
            return
        for book in self.books.values():
            await send_log(ws, book, again=True)
        while any(book.log.waiting() for book in self.books.values()):
            await self._recv(ws)  # raises BotError after answer_timeout_s

    async def _recv(self, ws: ClientConnection) -> _Frames:
        """The next frame, parsed by the protocol's models; ``step``, ``ack``, ``logged``
        and ``error`` frames update the bot's books first."""
        try:
            raw = await asyncio.wait_for(ws.recv(), self.cfg.answer_timeout_s)
        except TimeoutError:
            raise BotError(
                f"no frame within {self.cfg.answer_timeout_s:g} s",
                reason="play: no frame in time",
            ) from None
        if not isinstance(raw, str):
            raise BotError(
                f"the server sent a binary frame: {raw!r:.200}", reason="play: binary frame"
            )
        try:
            frame = _SERVER_FRAME.validate_json(raw)
        except ValidationError as exc:
            raise BotError(
                f"a server frame the protocol refuses: {raw[:200]!r}: {exc}",
                reason="play: frame the protocol refuses",
            ) from None
        if isinstance(frame, StepFrame):
            self._on_step(frame)
        elif isinstance(frame, Ack):
            self._on_ack(frame)
        elif isinstance(frame, Logged):
            self._on_logged(frame)
        elif isinstance(frame, ErrorFrame):
            self._on_error(frame)
        return frame

    def _on_step(self, step: StepFrame) -> None:
        book = self.books.get(step.episode)
        if book is None or step.seq not in book.sent:
            self.result.acked_mismatch += 1
            self.result.errors.append(f"step for key {step.seq}, never sent ({step.episode})")
            return
        if book is not self.episode:
            return  # a re-sent key of an earlier episode: nothing to show
        self.x, self.y, self.mode = step.x, step.y, "HV".index(step.mode)
        self.switched = step.action == "switch"
        self.t = step.seq + 1
        if step.done:
            book.done = True
            if not book.user_ended:
                book.user_ended = True
                self.user.end_trial(reached=step.reached)

    def _on_ack(self, ack: Ack) -> None:
        book = self.books.get(ack.episode)
        if book is None or ack.seq not in book.sent:
            self.result.acked_mismatch += 1
            self.result.errors.append(f"ack for key {ack.seq}, never sent ({ack.episode})")
            return
        self.acks_seen += 1
        book.acked = max(book.acked, ack.seq)
        self._progress()  # a key is stored: the server works

    def _on_logged(self, logged: Logged) -> None:
        book = self.books.get(logged.episode)
        if book is None or not any(logged.first <= n <= logged.last for n in book.log.downs):
            self.result.errors.append(
                f"logged {logged.first} to {logged.last}, never sent ({logged.episode})"
            )
            return
        book.log.on_logged(logged.first, logged.last)

    def _on_error(self, error: ErrorFrame) -> None:
        if error.code is ErrorCode.TOO_FAST:
            self.result.too_fast += 1
        elif error.code is ErrorCode.RATE_LIMITED:
            self.result.rate_limited += 1
        elif error.code is ErrorCode.WRITE_FAILED:
            if error.seq is None:  # the failure itself (keys refused until its state: seq)
                self.result.write_failed += 1  # not an error of the bot: a state follows
                self.write_failed_pending = True
        elif error.seq is None and error.code not in HELLO_REFUSALS:
            # about the connection, not one key: nobody waits for it (a refused hello is
            # raised by _until_state; a refused key by _key)
            self.result.errors.append(f"error frame {_text(error)}")

    def _stray(self, error: ErrorFrame) -> None:
        """An error about a key the bot is not waiting for. The bot waits for each key's
        step or a state before the next key, so such a key was sent before a ``state``
        that told the bot what to re-send: its ``seq_gap`` (it arrived after the server
        rebuilt the episode) or ``write_failed`` (before) is expected; others are not."""
        if error.seq is not None and error.code not in STALE_ANSWERS:
            self.result.errors.append(f"error frame for key {error.seq}: {_text(error)}")

    def _on_state(self, state: State) -> None:
        """A ``state`` frame: the same episode again (a reconnect, a failed write), the
        next one, or the end. Every other episode is over: its unacknowledged keys are
        lost. The current one's keys up to ``acked`` are stored; the rest are re-sent."""
        new_id = None if state.finished else state.episode
        for book in self.books.values():
            if book.id != new_id and not book.closed:
                self._close_episode(book)
        if state.finished:
            self.episode = None
            self.finished = True
            return
        missing = [f for f in PLAYING_FIELDS if getattr(state, f) is None]
        if missing:
            raise BotError(
                f"a state of an unfinished study without {', '.join(missing)}",
                reason="play: state without its fields",
            )
        episode, rows = cast(str, state.episode), cast(MapInfo, state.map).rows
        book = self.books.get(episode) or _Episode(episode)
        if episode not in self.books:
            self.books[episode] = book
            name = cast(MapInfo, state.map).name
            world = self._worlds.get(name)
            if world is None:
                world = self._worlds[name] = World(parse_map("\n".join(rows)))
            self.world = world
            self.user.begin_trial(world, cast(int, state.goal))
            self.last_input = -1
            if self.cfg.timing is not None:
                self.timed = new_timed_user(self, world, cast(int, state.goal))
        elif state.acked < book.acked:
            self.result.errors.append(
                f"episode {book.id}: state says {state.acked} stored, after an ack of {book.acked}"
            )
        if state.acked >= 0 and state.acked not in book.sent:
            self.result.acked_mismatch += 1
            self.result.errors.append(f"state acks key {state.acked}, never sent ({book.id})")
        book.acked = max(book.acked, state.acked)
        book.done = bool(state.done)
        book.log.count_from(state.presses)
        self.episode = book
        self.x, self.y = cast(int, state.x), cast(int, state.y)
        self.mode = "HV".index(cast(str, state.mode))
        self.t = cast(int, state.t)
        if self.t == 0:
            self.switched = False
        if self.timed is not None:
            on_state(self, state)  # the robot and the plan, for the timed trial's page

    def _close_episode(self, ep: _Episode) -> None:
        """The server moved on from ``ep``: count its keys, stored and lost."""
        ep.closed = True
        if not ep.user_ended:
            ep.user_ended = True
            self.user.end_trial(reached=False)  # its last step was not seen: cannot tell
        lost = ep.pending()
        self.result.lost_steps += len(lost)
        if lost:
            self.result.errors.append(f"episode {ep.id}: keys {lost} never acknowledged")
        self.result.steps += ep.acked + 1
        self.result.episodes += 1


def _about(error: ErrorFrame, episode: str, seq: int) -> bool:
    """Whether ``error`` answers key ``seq`` of ``episode``. The bot has one key in
    flight, so a ``too_fast`` or ``rate_limited`` naming no key is taken as about it."""
    if error.episode not in (None, episode):
        return False
    return error.seq == seq or (error.seq is None and error.code in RETRY_LATER)


def _text(error: ErrorFrame) -> str:
    return f"{error.code.value}: {error.message}"
