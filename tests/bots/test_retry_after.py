"""The bot as a well-behaved HTTP client (docs/bots.md, "Too many requests"): a 429 or a
503 is sent again after its ``Retry-After`` (seconds or an HTTP date), jittered, within
a cap on the wait per call and on the answers; past it the bot ends with a reason the
summary counts. Against ``httpx2.MockTransport`` (no server); the real join limit is in
test_bots.py."""

from __future__ import annotations

import asyncio
import email.utils
import json
import time
from collections.abc import Callable
from typing import Any

import httpx2
import pytest

from server.bots import client as bot_client
from server.bots import summarise
from server.bots.client import Bot
from server.bots.config import BotConfig, BotError, retry_after_s

from .test_client_protocol import _http_bot

Handler = Callable[[httpx2.Request], httpx2.Response]
JOIN = {"platform": "mturk", "worker_id": "W", "assignment_id": "A"}


def _http_date(unix: float) -> str:
    return email.utils.formatdate(unix, usegmt=True)


@pytest.fixture
def sleeps(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    """The seconds the bots asked to sleep; each sleep takes no time."""
    asked: list[float] = []
    real = asyncio.sleep

    async def sleep(seconds: float) -> None:
        asked.append(seconds)
        await real(0)

    monkeypatch.setattr(bot_client.asyncio, "sleep", sleep)
    return asked


def _call(bot: Bot, handler: Handler, path: str = "/api/join") -> httpx2.Response:
    async def go() -> httpx2.Response:
        transport = httpx2.MockTransport(handler)
        async with httpx2.AsyncClient(base_url=bot.url, transport=transport) as http:
            return await bot._call(http, "POST", path, json=JOIN)

    return asyncio.run(go())


def _answers(*responses: httpx2.Response) -> tuple[Handler, list[httpx2.Request]]:
    """A handler answering with ``responses`` in turn (the last one for ever after)."""
    seen: list[httpx2.Request] = []

    def handler(request: httpx2.Request) -> httpx2.Response:
        seen.append(request)
        return responses[min(len(seen), len(responses)) - 1]

    return handler, seen


def _bot(**config: Any) -> Bot:
    return Bot(BotConfig(url="http://127.0.0.1:9", **config), 0)


def test_retry_after_reads_seconds_and_http_dates() -> None:
    now = time.time()
    assert retry_after_s("7", now) == 7.0
    assert retry_after_s(" 0 ", now) == 0.0
    assert retry_after_s(_http_date(now + 30), now) == pytest.approx(30, abs=1.0)
    assert retry_after_s(_http_date(now - 300), now) == 0.0  # already past: go now
    for junk in (None, "", "soon", "-5", "1.5", "Wed, 99 Foo 2026"):
        assert retry_after_s(junk, now) is None


def test_a_429_is_sent_again_after_its_retry_after_seconds_or_date(
    sleeps: list[float],
) -> None:
    handler, seen = _answers(
        httpx2.Response(429, headers={"Retry-After": "2"}, json={"detail": "too many"}),
        httpx2.Response(429, headers={"Retry-After": _http_date(time.time() + 4)}),
        httpx2.Response(201, json={"token": "t"}),
    )
    bot = _bot()
    r = _call(bot, handler)
    assert r.status_code == 201
    assert len(seen) == 3
    assert all(json.loads(q.content) == JOIN for q in seen)  # the same call, unchanged
    first, second = sleeps
    assert 2.0 <= first <= 2.0 + 1.2  # Retry-After plus a jitter of at most 1 s + 10 %
    assert 3.0 - 0.5 <= second <= 4.0 + 1.4  # an HTTP date has whole seconds
    res = bot.result
    assert (res.throttled, res.http_retries) == (2, 2)
    assert res.throttled_s == pytest.approx(first + second)
    assert res.longest_outage_s == 0  # a 429 is an answer, not an outage
    assert len(res.incidents) == 2
    assert "Retry-After 2 s" in res.incidents[0]


def test_bots_told_the_same_retry_after_come_back_at_different_times() -> None:
    waits = [Bot(BotConfig(url="http://127.0.0.1:9"), i)._jittered(40.0) for i in range(60)]
    assert all(40.0 <= w <= 45.0 for w in waits)
    assert len(set(waits)) == 60
    assert max(waits) - min(waits) > 2.5  # spread over the jitter's 5 s, not one instant


def test_a_retry_after_past_the_wait_cap_ends_the_bot_at_once(
    monkeypatch: pytest.MonkeyPatch, sleeps: list[float]
) -> None:
    """A join refused for an hour (``300/hour`` spent): the bot does not sleep an hour,
    nor give up silently; its failure names the step and the status."""
    joins = 0

    def handler(request: httpx2.Request) -> httpx2.Response:
        nonlocal joins
        if request.url.path == "/healthz":
            return httpx2.Response(200, json={"status": "ok"})
        if json.loads(request.content)["assignment_id"] == bot_client.PREVIEW_ASSIGNMENT:
            return httpx2.Response(409, json={"detail": "this is a preview"})
        joins += 1
        return httpx2.Response(429, headers={"Retry-After": "3600"}, json={"detail": "later"})

    bot = _http_bot(monkeypatch, handler)
    r = asyncio.run(bot.run())
    assert joins == 1
    assert sleeps == []
    assert (r.joined, r.completed, r.throttled) == (False, False, 1)
    assert r.failure == "join: HTTP 429, retries exhausted"
    assert len(r.errors) == 1
    assert "Retry-After 3600 s" in r.errors[0]
    assert "throttle_s 120" in r.errors[0]
    s = summarise([r], 1.0)
    assert s["ok"] is False
    assert s["failures"] == {"join: HTTP 429, retries exhausted": 1}
    assert s["per_bot"][0]["failure"] == r.failure


def test_429s_without_retry_after_back_off_and_are_bounded(
    monkeypatch: pytest.MonkeyPatch, sleeps: list[float]
) -> None:
    monkeypatch.setattr(bot_client, "MAX_THROTTLED", 3)
    handler, seen = _answers(httpx2.Response(429))
    bot = _bot(backoff_max_s=0.5)
    bot.phase = "join"
    with pytest.raises(BotError, match="4 answers 429 \\(at most 3\\)") as info:
        _call(bot, handler)
    assert info.value.reason == "join: HTTP 429, retries exhausted"
    assert len(seen) == 4
    assert len(sleeps) == 3
    assert all(0 < w <= 0.5 for w in sleeps)  # the capped backoff


def test_a_wait_past_the_bots_timeout_ends_it_at_once(sleeps: list[float]) -> None:
    handler, seen = _answers(httpx2.Response(429, headers={"Retry-After": "30"}))
    bot = _bot(timeout_s=10.0)
    bot.phase = "join"
    with pytest.raises(BotError, match="would pass this bot's timeout_s 10") as info:
        _call(bot, handler)
    assert info.value.reason == "join: HTTP 429, Retry-After past timeout_s"
    assert (len(seen), sleeps) == (1, [])


def test_a_503_waits_its_retry_after_inside_the_outage_limit(sleeps: list[float]) -> None:
    handler, seen = _answers(
        httpx2.Response(503, headers={"Retry-After": "3"}, json={"status": "unavailable"}),
        httpx2.Response(200, json={"status": "ok"}),
    )
    bot = _bot(backoff_max_s=0.5)
    assert _call(bot, handler, "/healthz").status_code == 200
    assert len(seen) == 2
    assert 3.0 <= sleeps[0] <= 3.0 + 1.3  # longer than the backoff: the server's word
    assert bot.result.http_retries == 1
    assert bot.result.throttled == 0

    handler, seen = _answers(httpx2.Response(503, headers={"Retry-After": "100"}))
    bot = _bot(outage_s=30.0)
    with pytest.raises(BotError, match="past what is left of outage_s 30") as info:
        _call(bot, handler, "/healthz")
    assert info.value.reason == "preview: server failing, Retry-After past outage_s"
    assert len(seen) == 1


def test_a_join_refused_with_another_4xx_is_not_retried(
    monkeypatch: pytest.MonkeyPatch, sleeps: list[float]
) -> None:
    joins = 0

    def handler(request: httpx2.Request) -> httpx2.Response:
        nonlocal joins
        if request.url.path == "/healthz":
            return httpx2.Response(200, json={"status": "ok"})
        if json.loads(request.content)["assignment_id"] == bot_client.PREVIEW_ASSIGNMENT:
            return httpx2.Response(409, json={"detail": "this is a preview"})
        joins += 1
        return httpx2.Response(403, json={"detail": "this worker took part before"})

    r = asyncio.run(_http_bot(monkeypatch, handler).run())
    assert (joins, r.http_retries, sleeps) == (1, 0, [])
    assert r.failure == "join: HTTP 403"
    assert "took part before" in r.errors[0]
