"""Three seconds of a dead network in Firefox ESR: test_flow.py's offline test, in Firefox.

Playwright's ``context.set_offline`` has no BiDi twin in _bidi.py, so the outage is made
outside the browser: the page is loaded through a ``Blackhole`` proxy
(tests/helpers/blackhole.py) in front of the test server, its WebSocket goes through it
too (the page opens ``ws://{location.host}/ws``), and the proxy is switched offline:
the socket stays open and carries nothing either way, as a dead Wi-Fi's would. Firefox
itself sees no outage, so the window's ``offline`` and ``online`` events never fire
and the page learns of it only from its heartbeat (static/game/protocol.js): a key
unanswered for SUSPECT_MS (1 s) shows "Connection problem"; only after STALL_MS (5 s)
without a frame would the socket be dropped and replaced with backoff. Three seconds
offline are less than that, so the socket survives: when the proxy is back online the
key held in it reaches the server and its ack comes back at once, with no reconnect.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import pytest

from tests.browser._bidi import Tab
from tests.browser.test_firefox import firefox, tab  # noqa: F401  (fixtures)
from tests.browser.test_flow import (
    PROBLEM_SHOWN,
    READY_OR_SURVEY,
    _game,
    _mturk_url,
    _next_key,
    _play_trial,
    _press,
    _steps,
)
from tests.helpers.blackhole import Blackhole

pytestmark = pytest.mark.browser

OFFLINE_S = 3.0
BANNER_WITHIN_S = 2.0  # docs/game.md: the worker sees it within 2 s of the last frame
RECOVERY_WITHIN_S = 1.5  # "within about a second of the network's return"

# What the page did, in its own clock: the link's phases, the acks, the status line's
# texts and the game's keys, each as [performance.now(), what, value].
WATCH = """() => {
    if (window.__watch) return true;
    const log = window.__watch = [];
    const game = document.querySelector('#game');
    const status = document.querySelector('#status-line');
    new MutationObserver(() => {
        const last = log.filter(e => e[1] === 'link').pop();
        if (!last || last[2] !== game.dataset.link) {
            log.push([performance.now(), 'link', game.dataset.link]);
        }
        const ack = log.filter(e => e[1] === 'acked').pop();
        if (!ack || ack[2] !== game.dataset.acked) {
            log.push([performance.now(), 'acked', game.dataset.acked]);
        }
    }).observe(game, {attributes: true, attributeFilter: ['data-link', 'data-acked']});
    new MutationObserver(() => log.push([performance.now(), 'status', status.textContent]))
        .observe(status, {childList: true, characterData: true, subtree: true});
    window.addEventListener('keydown', e => log.push([performance.now(), 'key', e.key]), true);
    window.addEventListener('online', () => log.push([performance.now(), 'event', 'online']));
    window.addEventListener('offline', () => log.push([performance.now(), 'event', 'offline']));
    return true;
}"""


@pytest.fixture
def hole(server: dict[str, Any]) -> Iterator[Blackhole]:
    """A ``Blackhole`` in front of the module's test server (online; closed after)."""
    target = urlsplit(server["url"])
    assert target.hostname is not None
    assert target.port is not None
    with Blackhole((target.hostname, target.port)) as proxy:
        yield proxy


def _page_now(page: Tab) -> float:
    now: float = page.evaluate("() => performance.now()")
    return now


def test_three_seconds_offline_in_firefox_show_the_problem_and_lose_no_key(
    tab: Tab,  # noqa: F811
    server: dict[str, Any],
    hole: Blackhole,
) -> None:
    """The link goes dead for 3 s with a key on its way: the status line says so within
    2 s, the key is kept, and within about a second of the network's return it is
    acknowledged, the status line says "Connected", it is stored once and play goes on."""
    proxied = {**server, "url": hole.url}
    tab.goto(_mturk_url(proxied, "F-off", "FA-off"))
    tab.wait_for_selector("#screen-consent:not([hidden])")
    tab.check("#consent-check")
    tab.click("#consent-button")
    tab.click("#start-button")
    tab.wait_for_function(READY_OR_SURVEY)
    tab.evaluate(WATCH)
    _press(tab, _next_key(_game(tab)))
    tab.wait_for_function("() => document.querySelector('#game').dataset.acked === '0'")
    tab.wait_for_function(READY_OR_SURVEY)  # key 1 goes out at once, not queued
    connections = hole.accepted

    hole.offline()
    went = time.monotonic()
    page_went = _page_now(tab)
    tab.keyboard.press(_next_key(_game(tab)))  # key 1, into the dead link
    tab.wait_for_function(PROBLEM_SHOWN, timeout=BANNER_WITHIN_S)
    banner = time.monotonic() - went
    assert banner <= BANNER_WITHIN_S, banner
    time.sleep(max(0.0, OFFLINE_S - (time.monotonic() - went)))
    assert tab.evaluate(PROBLEM_SHOWN) or "reconnecting" in tab.inner_text("#status-line")
    assert _game(tab)["acked"] == "0"  # nothing got through: the outage was real

    page_back = _page_now(tab)
    hole.online()
    back = time.monotonic()
    tab.wait_for_function("() => document.querySelector('#game').dataset.acked === '1'")
    recovery = time.monotonic() - back
    status = tab.inner_text("#status-line")
    log: list[list[Any]] = tab.evaluate("() => window.__watch")
    timeline = [(round(t - page_went), what, value) for t, what, value in log if t >= page_went]
    print(
        f"\nbanner {banner:.3f} s after offline, key 1 acked {recovery:.3f} s after online"
        f" (page clock: offline at 0, online at {page_back - page_went:.0f} ms);"
        f" connections: {hole.accepted - connections} new forwarded, {hole.held} held"
        f"\npage timeline (ms since offline): {timeline}"
    )
    assert recovery <= RECOVERY_WITHIN_S, (recovery, timeline)
    assert status.startswith("Connected"), (status, timeline)
    # the page learnt of it by its heartbeat alone: Firefox saw no network event
    assert not [e for e in log if e[1] == "event"], timeline

    assert _play_trial(tab) == "next"  # the practice goes on to its end
    steps = [(t, seq) for t, seq, _ in _steps(server["db"], "F-off") if t == 0]
    assert [seq for _, seq in steps] == list(range(len(steps)))  # none lost, none doubled
    assert len(steps) >= 3
    # everything went through the proxy, the WebSocket too (BiDi names its handshake by
    # its http: URL); ``data:`` is no request (Firefox's list-bullet font)
    assert not [u for u in tab.requests if not u.startswith((hole.url + "/", "data:"))]
    assert hole.url + "/ws" in tab.requests
