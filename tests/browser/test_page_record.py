"""The page's own record, exact (issue 25, point 5), in a real headless Chromium.

- A tab that another tab took over ("The game stopped") still logs the game keys
  pressed on it, ``ignored`` ``stopped``, over ``POST /api/inputs``; the two tabs'
  keydown numbers never meet (the server hands them out: docs/protocol.md, "The input
  log"), so every key pressed in either tab is stored.
- While "Connection problem" shows and the socket is still open, every key waits
  (``queued`` ``offline``), the first one too, and goes once the server answers again.
- On the small maps (9x9 ``open``, 15x15 ``swamps``) a trial's end screen lies within
  the grid's frame, at 1280x800, a small laptop's 1366x768 and 1024x640.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

from server.bots.local import local_server
from server.engine.maps import load_map
from tests.browser.conftest import STUDY, watched_page
from tests.browser.test_flow import (
    BREAK_READY,
    PROBLEM_SHOWN,
    READY_OR_SURVEY,
    _game,
    _mturk_url,
    _press,
)
from tests.helpers.blackhole import Blackhole
from tests.helpers.records import keydowns as _keydowns
from tests.helpers.records import steps as _steps

pytestmark = pytest.mark.browser

SHOTS = os.environ.get("ASSISTLAB_END_SCREENSHOTS")  # a directory: keep the screenshots


def _until(what: Any, seconds: float = 10.0) -> Any:
    """Poll ``what()`` until it is truthy (the database catches up); its last value."""
    deadline = time.monotonic() + seconds
    while True:
        got = what()
        if got or time.monotonic() > deadline:
            return got
        time.sleep(0.1)


def _start(page: Any, url: str) -> None:
    page.goto(url)
    page.wait_for_selector("#screen-consent:not([hidden])")
    page.check("#consent-check")
    page.click("#consent-button")
    page.click("#start-button")
    page.wait_for_function(READY_OR_SURVEY)


# --- a tab taken over ---------------------------------------------------------------------


def test_a_tab_taken_over_logs_its_keys_stopped_and_the_two_tabs_numbers_never_meet(
    page: Any, server: dict[str, Any]
) -> None:
    worker = "W-tabs"
    _start(page, _mturk_url(server, worker, "A-tabs"))
    for key in ("ArrowRight", "ArrowLeft"):  # tiny, from the start: neither ends the trial
        _press(page, key)
    # a second tab of the same session (window.open copies sessionStorage: the same
    # token, the first tab's unsent log and its counts): it takes the game over
    with page.context.expect_page() as opened:
        page.evaluate("() => { window.open(location.href); }")
    second = opened.value
    second.set_default_timeout(15_000)
    second.wait_for_function(READY_OR_SURVEY)
    page.wait_for_selector("#screen-message:not([hidden])")
    assert page.inner_text("#message-title") == "The game stopped"
    assert "another tab or window" in page.inner_text("#message-text")
    assert _game(page)["phase"] == "stopped"
    # keys on the stopped tab: logged, never played
    for key in ("ArrowRight", " ", "ArrowDown"):
        page.keyboard.press(key)
        time.sleep(0.05)
    # keys on the tab that took over: played
    for key in ("ArrowRight", "ArrowLeft"):
        _press(second, key)

    def stored() -> list[tuple[int, int, str, str | None]]:
        rows = _keydowns(server["db"], worker, 0)
        return rows if len(rows) == 7 else []

    rows = _until(stored)
    assert len(rows) == 7, _keydowns(server["db"], worker, 0)  # none lost to a collision
    first = [n for n, *_ in rows[:2]]
    stopped = [(n, key, outcome, reason) for n, key, outcome, reason in rows[2:5]]
    took_over = [n for n, *_ in rows[5:]]
    assert first == [0, 1]
    assert stopped == [
        (2, 1, "ignored", "stopped"),
        (3, 4, "ignored", "stopped"),
        (4, 3, "ignored", "stopped"),
    ]
    # the tab that took over started past whatever the first one could still log
    assert took_over == [1002, 1003], rows
    assert [outcome for _, _, outcome, _ in rows[5:]] == ["sent", "sent"]
    # the steps are the four keys played, each naming its own tab's keydown
    assert _steps(server["db"], worker, 0) == [(0, 1, 0), (1, 0, 1), (2, 1, 1002), (3, 0, 1003)]
    assert _game(second)["phase"] == "playing"
    second.close()


# --- "Connection problem" with the socket open --------------------------------------------


@pytest.fixture
def hole(server: dict[str, Any]) -> Iterator[Blackhole]:
    """A ``Blackhole`` (tests/helpers/blackhole.py) in front of the module's server: a
    dead link the browser does not know of (no ``offline`` event, the socket stays open)."""
    target = urlsplit(server["url"])
    assert target.hostname is not None
    assert target.port is not None
    with Blackhole((target.hostname, target.port)) as proxy:
        yield proxy


def test_under_connection_problem_the_first_key_waits_like_the_next_ones(
    page: Any, server: dict[str, Any], hole: Blackhole
) -> None:
    worker = "W-banner"
    _start(page, _mturk_url({**server, "url": hole.url}, worker, "A-banner"))
    _press(page, "ArrowRight")  # key 0, on a live link: sent
    page.wait_for_function("() => document.querySelector('#game').dataset.acked === '0'")
    page.wait_for_function(READY_OR_SURVEY)
    connections = hole.accepted
    hole.offline()
    went = time.monotonic()
    # the page's next heartbeat goes unanswered: the banner, within about 2 s
    page.wait_for_function(PROBLEM_SHOWN, timeout=3000)
    assert _game(page)["link"] == "suspect", "the socket is still open: no reconnect yet"
    assert _game(page)["ready"] == "0", "a key pressed now would not go at once"
    for key in ("ArrowLeft", "ArrowRight", "ArrowLeft"):
        page.keyboard.press(key)
        time.sleep(0.05)
    assert _game(page)["steps"] == "1"
    assert time.monotonic() - went < 4.0, "before the stall (5 s): the same socket goes on"
    hole.online()  # the link was only slow: what it held flows, and the banner clears
    page.wait_for_function("() => document.querySelector('#game').dataset.steps === '4'")
    assert page.inner_text("#status-line").startswith("Connected")
    assert hole.accepted == connections, "the same socket went on: no reconnect"

    def logged() -> list[tuple[int, int, str, str | None]]:
        rows = _keydowns(server["db"], worker, 0)
        return rows if len(rows) == 4 else []

    assert _until(logged) == [
        (0, 1, "sent", None),
        (1, 0, "queued", "offline"),  # the first key under the banner: as the next ones
        (2, 1, "queued", "offline"),
        (3, 0, "queued", "offline"),
    ]
    assert _until(lambda: len(_steps(server["db"], worker, 0)) == 4)
    assert _steps(server["db"], worker, 0) == [(0, 1, 0), (1, 0, 1), (2, 1, 2), (3, 0, 3)]


# --- the end screens on small maps ---------------------------------------------------------

SMALL_MAPS = """
maps = ["open", "swamps"]
trials_per_participant = 2

[payment]
base_usd = 1.50
bonus_cap_usd = 1.00
bonus_per_point_usd = 0.01
reference_cost = 180
"""


@pytest.fixture(scope="module")
def small_maps(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """``assistlab serve`` with the practice round and the first trial on the 9x9 map
    ``open``, the second on the 15x15 ``swamps``, and a bonus (the longest end screens)."""
    tmp = tmp_path_factory.mktemp("small-maps")
    study = STUDY.replace('maps = ["tiny"]\n', "").replace("trials_per_participant = 1\n", "")
    (tmp / "study.toml").write_text(study + SMALL_MAPS)
    db = tmp / "s.db"
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_ENV": "test"}
    with local_server(
        tmp / "study.toml", f"sqlite:///{db}", tmp / "server.log", settings=settings
    ) as url:
        yield {"url": url, "db": db, "log": tmp / "server.log"}


def _route(rows: list[str], x: int, y: int, mode: str, goal: tuple[int, int]) -> list[str]:
    """The keys (Playwright's names) from cell (x, y) in ``mode`` to ``goal``: a breadth
    first search over cells and modes (fewest keys, not least time)."""
    moves = {"ArrowLeft": (-1, 0, "H"), "ArrowRight": (1, 0, "H")}
    moves |= {"ArrowUp": (0, -1, "V"), "ArrowDown": (0, 1, "V")}
    start = (x, y, mode)
    came: dict[tuple[int, int, str], tuple[tuple[int, int, str], str] | None] = {start: None}
    todo = deque([start])
    while todo:
        here = todo.popleft()
        if here[:2] == goal:
            keys = []
            while (back := came[here]) is not None:
                here, key = back
                keys.append(key)
            return keys[::-1]
        cx, cy, m = here
        steps = [((cx, cy, "V" if m == "H" else "H"), " ")]
        for key, (dx, dy, needs) in moves.items():
            nx, ny = cx + dx, cy + dy
            if m == needs and 0 <= ny < len(rows) and 0 <= nx < len(rows[0]):
                if rows[ny][nx] != "#":
                    steps.append(((nx, ny, m), key))
        for there, key in steps:
            if there not in came:
                came[there] = (here, key)
                todo.append(there)
    raise AssertionError(f"no route to {goal}")


CARD_AND_GRID = """() => {
    const box = (s) => document.querySelector(s).getBoundingClientRect();
    const [card, grid, frame] = [box('#trial-end'), box('#game-canvas'), box('#game')];
    return {card: [card.left, card.top, card.right, card.bottom],
            grid: [grid.left, grid.top, grid.right, grid.bottom],
            frame: [frame.left, frame.top, frame.right, frame.bottom],
            page: [document.documentElement.scrollWidth, window.innerWidth]};
}"""


@pytest.mark.parametrize(
    "viewport", [(1280, 800), (1366, 768), (1024, 640)], ids=lambda v: f"{v[0]}x{v[1]}"
)
def test_the_end_screens_lie_within_the_grid_on_the_small_maps(
    browser: Any, small_maps: dict[str, Any], viewport: tuple[int, int]
) -> None:
    width, height = viewport
    worker = f"W-small-{width}"
    with watched_page(browser, {"width": width, "height": height}) as page:
        _start(page, _mturk_url(small_maps, worker, f"A-small-{width}"))
        for trial, name in enumerate(["open", "open", "swamps"]):
            page.wait_for_function(READY_OR_SURVEY)
            d = _game(page)
            assert (d["map"], d["trial"]) == (name, str(trial))
            rows = [r for r in load_map(name).to_text().splitlines() if not r.startswith(";")]
            goal = (int(d["goalX"]), int(d["goalY"]))
            for key in _route(rows, int(d["x"]), int(d["y"]), d["mode"], goal):
                _press(page, key)
            page.wait_for_function(BREAK_READY)
            assert _game(page)["endScreen"] == "ready"  # the documented signal
            boxes = page.evaluate(CARD_AND_GRID)
            if SHOTS:
                page.screenshot(path=str(Path(SHOTS) / f"end-{width}x{height}-trial{trial}.png"))
            card, grid = boxes["card"], boxes["grid"]
            # within the grid's frame (the canvas) on every side, to the pixel
            inside = [
                card[0] >= grid[0] - 0.5,
                card[1] >= grid[1] - 0.5,
                card[2] <= grid[2] + 0.5,
                card[3] <= grid[3] + 0.5,
            ]
            assert all(inside), boxes
            assert boxes["frame"] == boxes["grid"], "the frame did not have to grow"
            assert boxes["page"][0] <= boxes["page"][1], "no sideways scrolling"
            text = page.inner_text("#trial-end")
            assert "point" not in text, text
            assert "a cost of" in text, text
            assert "(lower is better)" in text, text
            page.keyboard.press("Enter")
            page.wait_for_function("() => document.querySelector('#trial-end').hidden")
            assert _game(page)["endScreen"] in ("none", "")
        page.wait_for_selector("#screen-survey:not([hidden])")
