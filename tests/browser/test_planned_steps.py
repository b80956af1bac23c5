"""Planned steps in a real headless Chromium through a 150 ms delayed link (docs/protocol.md,
"Planned steps"): in a study with ``planned_steps = true`` the page draws a key's step,
the assistant's planned switch included, the moment the key is pressed, a round trip
before the server's step could be back, and the server then applies the key the same.

A real ``assistlab serve`` with the map ``tiny`` under ``timeopt``, reached through
tests/helpers/delay.py (75 ms each way). Each key's effect must be on the page (its
``#game`` data attributes, set when the step starts to be drawn) as soon as the key
press returns, must not change when the server's step comes, and must be what the
database stores for that step.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
import sqlalchemy as sa

from server.bots.local import local_server
from server.engine.screen import PAGE
from server.study.models.base import Base
from tests.browser.conftest import watched_page
from tests.browser.test_display_facts import HOOK, TOLERANCE_MS
from tests.helpers.delay import DelayProxy

pytestmark = pytest.mark.browser

RTT_MS = 150.0
STUDY = """
id = "planned-test"
name = "Planned steps"
maps = ["tiny"]
conditions = ["timeopt"]
trials_per_participant = 1
practice_trials = 0
completion_code = "PLAN-OK"
planned_steps = true
typed_ahead = "apply"

[training]
unseen = "response"
"""


# catch-up: a straight run down the first column of `corridors` (mode V at the start),
# under `direct`, so that every key moves the robot and none is switched
RUN_STUDY = (
    STUDY.replace('id = "planned-test"', 'id = "catch-up-test"')
    .replace('maps = ["tiny"]', 'maps = ["corridors"]')
    .replace('conditions = ["timeopt"]', 'conditions = ["direct"]')
)


@contextmanager
def _serve(tmp: Path, study: str) -> Iterator[dict[str, Any]]:
    """``study`` served on SQLite in ``tmp``, behind a link of RTT_MS."""
    (tmp / "study.toml").write_text(study)
    db = tmp / "p.db"
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_ENV": "test"}
    with local_server(
        tmp / "study.toml", f"sqlite:///{db}", tmp / "server.log", settings=settings
    ) as url:
        port = urlsplit(url).port
        assert port is not None
        with DelayProxy(port, rtt_ms=RTT_MS) as proxy:
            yield {"url": proxy.url, "db": db, "proxy": proxy}


@pytest.fixture(scope="module")
def delayed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    with _serve(tmp_path_factory.mktemp("planned"), STUDY) as served:
        yield served


@pytest.fixture(scope="module")
def run_study(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    with _serve(tmp_path_factory.mktemp("catch-up"), RUN_STUDY) as served:
        yield served


def _game(page: Any) -> dict[str, str]:
    data: dict[str, str] = page.eval_on_selector("#game", "e => ({...e.dataset})")
    return data


def _stored_poses(db: Path) -> list[tuple[int, int, str]]:
    """(x, y, mode) after each stored step of the one episode, in seq order."""
    engine = sa.create_engine(f"sqlite:///{db}")
    step = Base.metadata.tables["step"]
    try:
        with engine.connect() as conn:
            rows = conn.execute(sa.select(step.c.state_after).order_by(step.c.seq)).all()
    finally:
        engine.dispose()
    width = 4  # tiny: S..1 / .#.. / ...2; a state is (y * width + x) * 2 + mode
    return [((s // 2) % width, (s // 2) // width, "HV"[s % 2]) for (s,) in rows]


def _start(page: Any, url: str, worker: str) -> None:
    page.goto(f"{url}/?workerId={worker}&assignmentId=A1")
    page.wait_for_selector("#screen-consent:not([hidden])")
    page.check("#consent-check")
    page.click("#consent-button")
    page.click("#start-button")
    page.wait_for_selector("#screen-game:not([hidden])")
    page.wait_for_function("() => document.querySelector('#game').dataset.ready === '1'")


def test_a_planned_key_is_drawn_when_it_is_pressed(browser: Any, delayed: dict[str, Any]) -> None:
    with watched_page(browser, {"width": 1000, "height": 900}) as page:
        _start(page, delayed["url"], "PLAN1")
        assert (_game(page)["x"], _game(page)["mode"]) == ("0", "H")
        shown = []
        for key in ("ArrowRight", "ArrowRight", "Space"):
            before = page.evaluate("performance.now()")
            page.keyboard.press(key)
            now = _game(page)
            took = page.evaluate("performance.now()") - before
            # the press and the read took less than the link's round trip: the step on
            # the page cannot be the server's
            assert took < RTT_MS * 0.8, f"the press took {took:.0f} ms: no test of drawing first"
            shown.append((int(now["x"]), int(now["y"]), now["mode"]))
            page.wait_for_timeout(2 * RTT_MS + 600)  # the step is back, its drawing done
            after = _game(page)
            assert (int(after["x"]), int(after["y"]), after["mode"]) == shown[-1]
        assert shown[0][0] == 1, "the first Right moved the robot at once"
        for _ in range(50):
            stored = _stored_poses(delayed["db"])
            if len(stored) >= 3:
                break
            page.wait_for_timeout(100)
    assert delayed["proxy"].connections > 0
    assert stored[:3] == shown


def _arrivals(frames: list[list[float]], n: int) -> dict[int, float]:
    """From the canvas hook's frames (tests/browser/test_display_facts.py HOOK: the page's
    clock and the robot's centre at every frame that drew it), when the robot, moving
    down a column, first stood on row ``k`` (k = 0 .. n): the frame that drew step
    ``k - 1``'s end pose. The rows' spacing is the start's and the end's apart / n."""
    ys = [f[2] for f in frames]
    top, bottom = ys[0], ys[-1]
    cell = (bottom - top) / n
    at: dict[int, float] = {}
    for ms, _x, y, _angle in frames:
        for k in range(n + 1):
            if k not in at and y >= top + k * cell - 0.01:
                at[k] = ms
    return at


def test_a_fast_run_is_drawn_caught_up_and_stamped_when_seen(
    browser: Any, run_study: dict[str, Any]
) -> None:
    """Eight Down keys 50 ms apart through the 150 ms link: each step can be drawn only
    once the plan for it is back (a round trip after the key before went), so without
    catch-up the page draws 140 ms a move and trails the keys; with it the moves that
    have keys behind them are drawn faster, and the run is on screen well before eight
    full moves. Each stored display time is the frame the test saw that step's end pose
    drawn in (a hook on the canvas, as tests/browser/test_display_facts.py), within its
    tolerance."""
    n, gap_ms = 8, 50
    with watched_page(browser, {"width": 1000, "height": 900}) as page:
        page.add_init_script(HOOK)
        _start(page, run_study["url"], "RUN1")
        assert (_game(page)["x"], _game(page)["y"], _game(page)["mode"]) == ("0", "0", "V")
        first = page.evaluate("Date.now()")
        for _ in range(n):
            page.keyboard.press("ArrowDown")
            page.wait_for_timeout(gap_ms)
        page.wait_for_function(f"() => document.querySelector('#game').dataset.steps === '{n}'")
        page.wait_for_timeout(100)  # a few frames at rest at the end
        frames: list[list[float]] = page.evaluate("window.__frames")
    at = _arrivals(frames, n)
    assert sorted(at) == list(range(n + 1)), at
    run_ms = at[n] - first
    full_ms = n * PAGE.fast_ms  # the page that draws every move in full, keys or not
    assert run_ms < 0.8 * full_ms, f"the run took {run_ms:.0f} ms to draw, {full_ms:.0f} in full"
    gaps = [at[k + 1] - at[k] for k in range(1, n)]
    assert min(gaps) < 0.75 * PAGE.fast_ms, f"no move drawn faster than in full: {gaps}"
    # every key's display of the step before: in its frame, or (sent before that step was
    # drawn) told by the input log a batch later (docs/protocol.md, `drawn`)
    for _ in range(100):
        stored = _stored_keys(run_study["db"])
        if len(stored) >= n and all(shown is not None for _, _, shown, _ in stored[1:]):
            break
        time.sleep(0.1)
    assert [y for y, _, _, _ in stored] == list(range(1, n + 1)), "every key a move down"
    assert any(late for _, _, _, late in stored), "no key went before the step before it"
    # (seq 0's is the trial's start, drawn before this recorder's first count)
    for _, seq, shown, _ in stored[1:]:  # key seq's: when step seq - 1 finished drawing
        assert shown is not None, (seq, stored)
        assert abs(shown - at[seq]) <= TOLERANCE_MS, (seq, shown, at[seq])


def _stored_keys(db: Path) -> list[tuple[int, int, float | None, bool]]:
    """(y after the step, seq, when step seq - 1 was drawn, whether the input log told
    it late) of the one episode, in seq order."""
    engine = sa.create_engine(f"sqlite:///{db}")
    c = Base.metadata.tables["step"].c
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                sa.select(c.state_after, c.seq, c.prev_shown_ms, c.prev_shown_late_ms).order_by(
                    c.seq
                )
            ).all()
    finally:
        engine.dispose()
    width = 13  # corridors
    return [
        ((s // 2) // width, seq, shown if shown is not None else late, late is not None)
        for s, seq, shown, late in rows
    ]
