"""Run N headless bots against a server on this machine and summarise them (docs/bots.md).

``run_bots(url, n, population, ...)`` returns one JSON-ready dict; ``assistlab bots``
prints it and exits 1 unless its ``ok`` is true (every bot completed, no error, no key
lost); ``failures`` counts why the others did not complete. At most ``concurrency``
bots play at a time (an ``asyncio.Semaphore``); each has its own HTTP client and
websocket. Only loopback URLs are accepted.
"""

from __future__ import annotations

import asyncio
import secrets
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from server.engine.timing import TimingModel
from server.engine.users import resolve_population

from .client import Bot
from .config import BACKOFF_MAX_S, OUTAGE_S, THROTTLE_S, BotConfig, BotResult, check_loopback

__all__ = ["run_bots", "run_bots_async", "summarise"]

ERROR_SAMPLES = 5
INCIDENT_SAMPLES = 10


def run_bots(url: str, n: int, population: str, **options: Any) -> dict[str, Any]:
    """Play ``n`` bots of ``population`` against the server at ``url``; the summary.

    ``options`` are :func:`run_bots_async`'s keyword arguments (concurrency, user_params,
    seed, drop_every, timeout_s, max_keys, think_ms, reconnect_delay_ms, platform, run_id,
    outage_s, backoff_max_s, throttle_s, timing). ``timing``: bots in time (a
    :class:`~server.engine.timing.TimingModel`: human typing speed, the page's drawing and a
    link of ``timing.rtt_ms``; docs/bots.md, "In time"). ValueError (before any traffic) for
    a URL that is not on this machine, an unknown population or bad parameters. Every bot
    stops by itself after ``timeout_s`` seconds or ``max_keys`` keys. ``drop_every`` > 0
    closes each bot's socket after every N-th key, before its answer (fault injection).
    ``think_ms`` is the least time between two keys of a bot; a bot also slows down by
    itself when the server answers ``too_fast`` or ``rate_limited``. A bot rides out a
    server that cannot answer (refused or lost connections, HTTP 5xx, failed writes) for up
    to ``outage_s`` seconds, retrying with an exponential backoff capped at
    ``backoff_max_s``. A 429 (too many joins from this address, docs/settings.md) is sent
    again after its ``Retry-After``, jittered, for at most ``throttle_s`` seconds of waiting
    per call.
    """
    return asyncio.run(run_bots_async(url, n, population, **options))


async def run_bots_async(
    url: str,
    n: int,
    population: str,
    *,
    concurrency: int = 10,
    user_params: dict[str, Any] | None = None,
    seed: int = 0,
    drop_every: int = 0,
    timeout_s: float = 120.0,
    max_keys: int = 5000,
    think_ms: float = 0.0,
    reconnect_delay_ms: float = 50.0,
    platform: str = "mturk",
    run_id: str | None = None,
    outage_s: float = OUTAGE_S,
    backoff_max_s: float = BACKOFF_MAX_S,
    throttle_s: float = THROTTLE_S,
    timing: TimingModel | None = None,
) -> dict[str, Any]:
    """:func:`run_bots` inside a running event loop."""
    url = check_loopback(url)
    for name, value, low in (
        ("n", n, 1),
        ("concurrency", concurrency, 1),
        ("drop_every", drop_every, 0),
        ("max_keys", max_keys, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    for name, seconds in (
        ("timeout_s", timeout_s),
        ("outage_s", outage_s),
        ("backoff_max_s", backoff_max_s),
        ("throttle_s", throttle_s),
    ):
        if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not seconds > 0:
            raise ValueError(f"{name} must be a number > 0, got {seconds!r}")
    for name, ms in (("think_ms", think_ms), ("reconnect_delay_ms", reconnect_delay_ms)):
        if isinstance(ms, bool) or not isinstance(ms, int | float) or not ms >= 0:
            raise ValueError(f"{name} must be a number >= 0, got {ms!r}")
    if timing is not None and drop_every:
        raise ValueError("drop_every needs untimed bots: a timed bot's clock does not survive it")
    if platform not in ("mturk", "bot"):
        raise ValueError(f"platform must be 'mturk' or 'bot', got {platform!r}")
    params = dict(user_params or {})
    resolve_population(population)(**params)  # fail now, with the engine's message
    config = BotConfig(
        url=url,
        population=population,
        user_params=params,
        seed=seed,
        run_id=run_id or secrets.token_hex(4),
        platform=platform,
        drop_every=drop_every,
        think_ms=think_ms,
        reconnect_delay_ms=reconnect_delay_ms,
        timeout_s=timeout_s,
        max_keys=max_keys,
        outage_s=float(outage_s),
        backoff_max_s=float(backoff_max_s),
        throttle_s=float(throttle_s),
        timing=timing,
    )
    gate = asyncio.Semaphore(concurrency)

    async def one(i: int) -> BotResult:
        async with gate:
            return await Bot(config, i).run()

    t0 = time.perf_counter()
    results = await asyncio.gather(*(one(i) for i in range(n)))
    seconds = time.perf_counter() - t0
    summary = summarise(results, seconds)
    summary.update(
        url=url,
        run_id=config.run_id,
        population=population,
        user_params=params,
        concurrency=concurrency,
        drop_every=drop_every,
        seed=seed,
        outage_s=outage_s,
        backoff_max_s=backoff_max_s,
        throttle_s=throttle_s,
    )
    return summary


def summarise(results: Sequence[BotResult], seconds: float) -> dict[str, Any]:
    """The JSON summary of a run's bot results (docs/bots.md lists the fields)."""
    rtts = np.asarray([r for b in results for r in b.rtts], dtype=np.float64)

    def pct(q: float) -> float | None:
        return round(float(np.percentile(rtts, q)), 3) if rtts.size else None

    errors = [f"{b.worker_id}: {e}" for b in results for e in b.errors]
    incidents = [f"{b.worker_id}: {e}" for b in results for e in b.incidents]
    keys = sum(b.keys_sent for b in results)
    closes: dict[str, int] = {}
    for b in results:
        for code, count in b.close_codes.items():
            closes[code] = closes.get(code, 0) + count
    failures: dict[str, int] = {}
    for b in results:
        if not b.completed:
            why = b.failure or "ended without submitting"
            failures[why] = failures.get(why, 0) + 1
    completed = sum(1 for b in results if b.completed)
    lost = sum(b.lost_steps for b in results)
    return {
        # every bot completed, and nothing went wrong on the way (`assistlab bots` exits 1
        # otherwise)
        "ok": completed == len(results) and not errors and lost == 0,
        "participants": sum(1 for b in results if b.joined),
        "previews_refused": sum(1 for b in results if b.preview_checked),
        "bots": len(results),
        "completed": completed,
        "failures": dict(sorted(failures.items())),
        "episodes": sum(b.episodes for b in results),
        "steps": sum(b.steps for b in results),
        "keys_sent": keys,
        "resent": sum(b.resent for b in results),
        "in_flight_at_drop": sum(b.in_flight_at_drop for b in results),
        "lost_steps": lost,
        "acked_mismatch": sum(b.acked_mismatch for b in results),
        "drops": sum(b.drops for b in results),
        "connections": sum(b.connections for b in results),
        "too_fast": sum(b.too_fast for b in results),
        "rate_limited": sum(b.rate_limited for b in results),
        "write_failed": sum(b.write_failed for b in results),
        "errors": len(errors),
        "error_samples": errors[:ERROR_SAMPLES],
        "rtt_samples": int(rtts.size),
        "rtt_ms_p50": pct(50),
        "rtt_ms_p90": pct(90),
        "rtt_ms_p99": pct(99),
        "rtt_ms_max": round(float(rtts.max()), 3) if rtts.size else None,
        "keys_per_s": round(keys / seconds, 1) if seconds > 0 else None,
        "seconds": round(seconds, 3),
        "key_frames": sum(b.key_frames for b in results),
        "acked_keys": sum(b.acked_keys for b in results),
        "keydowns": sum(b.keydowns for b in results),
        "keydowns_logged": sum(b.keydowns_logged for b in results),
        "shown_logged": sum(b.shown_logged for b in results),
        "predicted": sum(len(v) for b in results for v in b.predicted.values()),
        "reconnects": sum(b.reconnects for b in results),
        "http_retries": sum(b.http_retries for b in results),
        "throttled": sum(b.throttled for b in results),
        "throttled_s": round(sum(b.throttled_s for b in results), 3),
        "close_codes": dict(sorted(closes.items())),
        "longest_outage_s": round(max((b.longest_outage_s for b in results), default=0.0), 3),
        "incident_samples": incidents[:INCIDENT_SAMPLES],
        "per_bot": [_per_bot(b) for b in results],
    }


def _per_bot(b: BotResult) -> dict[str, Any]:
    """One bot's counts and, per episode id, the seqs it sent and those acknowledged."""
    return {
        "worker_id": b.worker_id,
        "participant": b.participant,
        "completed": b.completed,
        "failure": b.failure,
        "keys_sent": b.keys_sent,
        "resent": b.resent,
        "key_frames": b.key_frames,
        "acked_keys": b.acked_keys,
        "steps": b.steps,
        "reconnects": b.reconnects,
        "http_retries": b.http_retries,
        "throttled": b.throttled,
        "throttled_s": round(b.throttled_s, 3),
        "write_failed": b.write_failed,
        "close_codes": dict(sorted(b.close_codes.items())),
        "longest_outage_s": round(b.longest_outage_s, 3),
        "errors": list(b.errors),
        "incidents": list(b.incidents),
        "episodes": {
            ep: {"sent": b.sent_seqs[ep], "acked": b.acked_seqs.get(ep, [])} for ep in b.sent_seqs
        },
        "predicted": {ep: dict(sorted(steps.items())) for ep, steps in b.predicted.items()},
    }
