"""The browser's limits against the server's: one place per setting.

What the server may change per deployment reaches the page in its data
(``templates/study.html``'s ``page-data``, key ``limits``, filled by
``server/study/pages.py``): the key interval, the resume keys a browser keeps, the length
of a survey answer. What the game's modules must hold as constants (they run in Node
without a page: tests/js/) is read here from their source and compared with the server's
value, so that a change on either side alone fails:

- equal: the keys and their order, the keydowns in one ``inputs`` frame, the keydowns of
  one episode's log, the re-send spacing at the default key interval, the backoff the
  bots copy from the page;
- bounded: the largest ``inputs`` frame the page builds fits the server's default frame
  size and parses; the page's heartbeat keeps a live socket under the server's idle
  timeout; the events the page sends after a hello fit the server's per-minute budget; a
  ``rate_limited`` key waits at least for the budget to refill.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.bots import config as bots
from server.config import Settings
from server.db import upgrade
from server.study import api, identity, protocol

STATIC = Path(__file__).resolve().parents[1] / "static"


def js_number(module: str, name: str, src: str | None = None) -> float:
    """``export const NAME = <number>;`` of static/game/``module``."""
    text = (STATIC / "game" / module).read_text() if src is None else src
    match = re.search(rf"^export const {name} = ([\d_.]+);", text, re.M)
    assert match, f"static/game/{module} has no `export const {name} = <number>;`"
    return float(match.group(1).replace("_", ""))


def js_strings(module: str, name: str) -> tuple[str, ...]:
    """``export const NAME = Object.freeze([...strings])`` of static/game/``module``."""
    text = (STATIC / "game" / module).read_text()
    match = re.search(rf"^export const {name} = Object\.freeze\(\[(.*?)\]\);", text, re.M | re.S)
    assert match, f"static/game/{module} has no `export const {name} = Object.freeze([...])`"
    return tuple(re.findall(r'"([^"]*)"', match.group(1)))


def default(name: str) -> Any:
    return Settings.model_fields[name].default


# --- equal --------------------------------------------------------------------------------


def equalities(src: dict[str, str] | None = None) -> list[tuple[str, float, float]]:
    """(what, the page's value, the server's) for each limit the page holds a copy of;
    ``src`` replaces a module's text (by file name), for the test that a change fails."""
    src = src or {}

    def n(module: str, name: str) -> float:
        return js_number(module, name, src.get(module))

    interval = default("min_key_interval_ms")
    return [
        (
            "inputlog.js LOG_FRAME_KEYS = MAX_INPUTS",
            n("inputlog.js", "LOG_FRAME_KEYS"),
            protocol.MAX_INPUTS,
        ),
        (
            "inputlog.js LOG_MAX_N = MAX_KEYDOWNS",
            n("inputlog.js", "LOG_MAX_N"),
            protocol.MAX_KEYDOWNS,
        ),
        # a page stays below what the server's next page starts from (the input log)
        (
            "inputlog.js PRESS_RESERVE = PRESS_RESERVE",
            n("inputlog.js", "PRESS_RESERVE"),
            protocol.PRESS_RESERVE,
        ),
        # at the default interval (the page is told another one: keys.js follows it)
        (
            "keys.js KEY_GAP_MS = min_key_interval_ms + 10",
            n("keys.js", "KEY_GAP_MS"),
            interval + 10,
        ),
        (
            "keys.js TOO_FAST_RESEND_MS = 2 min_key_interval_ms",
            n("keys.js", "TOO_FAST_RESEND_MS"),
            2 * interval,
        ),
        (
            "screen.js MAX_RTT_MS = MAX_RTT_MS",
            n("screen.js", "MAX_RTT_MS"),
            protocol.MAX_RTT_MS,
        ),
        # the bots reconnect as the page does (server/bots/client.py)
        (
            "link.js BACKOFF_MIN_MS = bots' BACKOFF_FIRST_S",
            n("link.js", "BACKOFF_MIN_MS"),
            1000 * bots.BACKOFF_FIRST_S,
        ),
        (
            "link.js BACKOFF_MAX_MS = bots' BACKOFF_MAX_S",
            n("link.js", "BACKOFF_MAX_MS"),
            1000 * bots.BACKOFF_MAX_S,
        ),
    ]


def test_the_page_copies_the_server_limits_exactly() -> None:
    wrong = [
        f"{what}: page {page:g}, server {server:g}"
        for what, page, server in equalities()
        if page != server
    ]
    assert not wrong, "\n".join(wrong)


def test_the_page_keys_are_the_protocol_keys_in_order() -> None:
    assert js_strings("keys.js", "KEYS") == protocol.KEYS


def test_a_change_on_either_side_alone_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    """The comparison reads the live values: the page's constant edited, or the server's
    constant changed, each makes a mismatch."""
    text = (STATIC / "game" / "inputlog.js").read_text()
    edited = text.replace("export const LOG_FRAME_KEYS = 32;", "export const LOG_FRAME_KEYS = 33;")
    assert edited != text
    page = {what: (p, s) for what, p, s in equalities({"inputlog.js": edited})}
    assert page["inputlog.js LOG_FRAME_KEYS = MAX_INPUTS"] == (33, 32)
    monkeypatch.setattr(protocol, "MAX_KEYDOWNS", 50_000)
    server = {what: (p, s) for what, p, s in equalities()}
    assert server["inputlog.js LOG_MAX_N = MAX_KEYDOWNS"] == (100_000, 50_000)
    monkeypatch.setattr(bots, "BACKOFF_MAX_S", 16.0)
    server = {what: (p, s) for what, p, s in equalities()}
    assert server["link.js BACKOFF_MAX_MS = bots' BACKOFF_MAX_S"] == (8000, 16000)


# --- bounded ------------------------------------------------------------------------------


def _largest_inputs_frame() -> str:
    """The longest ``inputs`` frame inputlog.js builds: LOG_FRAME_KEYS keydowns with the
    longest names, the longest episode id, a far-future Date.now() (as JSON.stringify)."""
    longest = {
        "key": max(protocol.KEYS, key=len),
        "client_ms": 9_999_999_999_999,
        "repeat": False,
        "outcome": max(protocol.KEYDOWN_OUTCOMES, key=len),
        "reason": max(protocol.KEYDOWN_REASONS, key=len),
        "seen": protocol.MAX_SEQ,
    }
    n = int(js_number("inputlog.js", "LOG_FRAME_KEYS"))
    frame = {
        "type": "inputs",
        "episode": "e" * protocol.MAX_ID,
        "first": int(js_number("inputlog.js", "LOG_MAX_N")) - n,
        "keys": [longest] * n,
        # the last step's display (screen.js shownOf): a far-future time, a long round trip
        "shown": {
            "seq": protocol.MAX_SEQ,
            "client_ms": 9_999_999_999_999.123,
            "rtt_ms": js_number("screen.js", "MAX_RTT_MS") - 0.123,
        },
    }
    return json.dumps(frame, separators=(",", ":"))


def test_the_largest_inputs_frame_fits_the_server_frame_size_and_parses() -> None:
    text = _largest_inputs_frame()
    assert len(text.encode()) <= default("max_frame_bytes"), len(text.encode())
    frame = protocol.parse_client_frame(text)
    assert isinstance(frame, protocol.Inputs)


def test_a_live_page_is_never_closed_as_idle() -> None:
    """The page sends a ping PING_QUIET_MS after the last frame it got; an unanswered one
    stalls after STALL_MS and a new socket says hello: the server's idle timeout (no
    frame from the client) is far beyond both."""
    quiet = js_number("link.js", "PING_QUIET_MS") + js_number("link.js", "STALL_MS")
    assert 2 * quiet <= 1000 * default("idle_timeout_seconds")


def test_the_page_budgets_fit_the_server_budgets() -> None:
    # the events queued while disconnected go in one burst after the hello
    assert js_number("link.js", "MAX_QUEUED_EVENTS") <= default("max_events_per_minute")
    # the keys waiting behind a key on the page are within what a key frame's `queued` takes
    assert js_number("keys.js", "MAX_QUEUED_KEYS") <= protocol.MAX_QUEUED
    # a rate_limited key goes again no sooner than one frame's budget refills
    assert js_number("keys.js", "RATE_LIMITED_RESEND_MS") >= 1000 / default("max_frames_per_second")


# --- sent in the page's data ---------------------------------------------------------------


@pytest.fixture
def client(tmp_path: Path) -> Any:
    url = f"sqlite:///{tmp_path / 'limits.db'}"
    upgrade(url)
    settings = Settings(env="test", database_url=url, min_key_interval_ms=77)
    with TestClient(create_app(settings)) as c:
        yield c


def test_the_page_data_carries_the_server_limits(client: TestClient) -> None:
    r = client.get("/?workerId=W1&assignmentId=A1")
    assert r.status_code == 200
    match = re.search(
        r'<script type="application/json" id="page-data">(.*?)</script>', r.text, re.S
    )
    assert match
    assert json.loads(match.group(1))["limits"] == {
        "min_key_interval_ms": 77,  # this server's setting, not the default
        "max_resume_keys": identity.MAX_KEYS,
        "max_answer_chars": api.MAX_ANSWER_CHARS,
    }


def test_the_page_scripts_use_the_limits_and_copy_none() -> None:
    """study.js reads every limit from the page data and writes none of their values."""
    study = (STATIC / "study.js").read_text()
    for name in ("min_key_interval_ms", "max_resume_keys", "max_answer_chars"):
        assert f"limits.{name}" in study, f"static/study.js does not use limits.{name}"
    for copy in (r"slice\(-1[56]\)", r"maxLength = \d", r"minKeyIntervalMs: \d"):
        assert not re.search(copy, study), f"static/study.js copies a limit: {copy}"
