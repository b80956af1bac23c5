"""What the worker saw, in a real headless Chromium through a 150 ms delayed link
(issue 25, Must show).

A real ``assistlab serve`` with the map ``tiny`` (``S..1 / .#.. / ...2``) under
``timeopt``, reached through tests/helpers/delay.py (75 ms each way). From the start,
Space, Down, Down: on the second Down the assistant switches the robot back to
horizontal (its turn takes 550 ms on screen). While it turns, the test taps Right twice:
both keys are typed ahead of the switch. The stored steps must say so (``seen``,
``typed_ahead``), and each step's stored display time must match when the test itself
saw the step's end pose drawn: a hook the test installs on the canvas records the
robot's pose at every frame (``CanvasRenderingContext2D.rotate``, which the page calls
once per frame for the robot), with the page's clock (``Date.now()``) at that frame.

The tolerance: the page stamps a step's display in the frame that draws its end pose
(the first frame at or after ``planStep(...).end``), and a state's in the first frame
that draws it, so the stamp and the test's observation are the same frame; but the
frame just before the end may already draw the end pose to the hundredth of a pixel
(the easing's last fraction of a millisecond), one frame (16.7 ms at 60 Hz) earlier.
The test allows one frame and 8 ms (``TOLERANCE_MS``), as docs/data.md says.
"""

from __future__ import annotations

import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
import sqlalchemy as sa

from server.admin.timing import derived_step_columns
from server.admin.users import create_user
from server.bots.local import local_server
from server.db import make_engine, session_factory
from server.study.models.base import Base
from tests.browser.conftest import watched_page
from tests.helpers.delay import DelayProxy

pytestmark = pytest.mark.browser

RTT_MS = 150.0
USER, PASSWORD = "grace", "a long console password"
SHOTS = os.environ.get("ASSISTLAB_DISPLAY_SHOTS")  # a directory for the console's screenshots
FRAME_MS = 1000 / 60
TOLERANCE_MS = FRAME_MS + 8.0
STUDY = """
id = "display-test"
name = "What the worker saw"
maps = ["tiny"]
conditions = ["timeopt"]
trials_per_participant = 1
practice_trials = 0
completion_code = "SEEN-OK"
# every key applied as it comes, so that the switch this test types ahead of is made
# (price would hold it for a worker with no decision history yet)
typed_ahead = "apply"

[training]
unseen = "response"
"""
# Every call of the robot's rotate on the game's canvas: the page's clock, the robot's
# centre (the transform's translation) and its angle. The page draws the robot once per
# animation frame, so this is what each frame showed.
HOOK = """
(() => {
  const frames = [];
  window.__frames = frames;
  const rotate = CanvasRenderingContext2D.prototype.rotate;
  CanvasRenderingContext2D.prototype.rotate = function (angle) {
    if (this.canvas && this.canvas.id === "game-canvas") {
      const m = this.getTransform();
      frames.push([Date.now(), Math.round(m.e * 100) / 100, Math.round(m.f * 100) / 100,
                   Math.round(angle * 1e6) / 1e6]);
    }
    return rotate.call(this, angle);
  };
})();
"""
READY = "() => document.querySelector('#game').dataset.ready === '1'"


@pytest.fixture(scope="module")
def delayed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The study's server, and a proxy in front of it that delays every byte 75 ms each
    way: the URL the browser uses is the proxy's."""
    tmp = tmp_path_factory.mktemp("display")
    (tmp / "study.toml").write_text(STUDY)
    db = tmp / "d.db"
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_ENV": "test"}
    with local_server(
        tmp / "study.toml", f"sqlite:///{db}", tmp / "server.log", settings=settings
    ) as url:
        engine = make_engine(f"sqlite:///{db}")
        try:
            with session_factory(engine).begin() as s:
                create_user(s, USER, PASSWORD)
        finally:
            engine.dispose()
        port = urlsplit(url).port
        assert port is not None
        with DelayProxy(port, rtt_ms=RTT_MS) as proxy:
            yield {"url": proxy.url, "direct": url, "db": db, "proxy": proxy, "tmp": tmp}


def _game(page: Any) -> dict[str, str]:
    data: dict[str, str] = page.eval_on_selector("#game", "e => ({...e.dataset})")
    return data


def _press_and_wait(page: Any, key: str) -> None:
    """Press ``key`` once the page would send it at once; wait until its step is drawn."""
    page.wait_for_function(READY)
    before = int(_game(page)["steps"])
    page.keyboard.press(key)
    page.wait_for_function(
        "n => Number(document.querySelector('#game').dataset.steps) > n", arg=before
    )


def _toward_the_goal(d: dict[str, str]) -> str:
    """From the bottom row of tiny, in any mode: right to the last column, then up to
    the goal's row if it is the top one (the assistant may switch on the way)."""
    x, y, gy, mode = int(d["x"]), int(d["y"]), int(d["goalY"]), d["mode"]
    if y == gy:
        return "ArrowRight" if mode == "H" else "Space"
    if x < 3:
        return "ArrowRight" if mode == "H" else "Space"
    return "ArrowUp" if mode == "V" else "Space"


def _rest_poses(frames: list[list[float]]) -> list[tuple[float, tuple[float, float, float]]]:
    """The poses the robot rested in, in order, with the page's clock at the first frame
    that drew each: runs of identical frames lasting 100 ms or more (an animation changes
    the pose every frame; a rest lasts at least a round trip of the link)."""
    runs: list[list[Any]] = []  # [first ms, last ms, pose]
    for ms, x, y, angle in frames:
        pose = (x, y, angle)
        if runs and runs[-1][2] == pose:
            runs[-1][1] = ms
        else:
            runs.append([ms, ms, pose])
    return [(first, pose) for first, last, pose in runs if last - first >= 100]


def _stored(db: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The participant's episode and its steps with their derived display facts, as the
    export computes them (server/admin/timing.py)."""
    engine = sa.create_engine(f"sqlite:///{db}")
    step, episode = Base.metadata.tables["step"], Base.metadata.tables["episode"]
    try:
        with engine.connect() as conn:
            (ep,) = conn.execute(sa.select(episode)).mappings().all()
            rows = conn.execute(
                sa.select(step, *derived_step_columns())
                .where(step.c.episode_id == ep["id"])
                .order_by(step.c.seq)
            ).mappings()
            return dict(ep), [dict(r) for r in rows]
    finally:
        engine.dispose()


def test_taps_typed_ahead_of_a_switch_are_stored_with_what_was_on_the_screen(
    browser: Any, delayed: dict[str, Any]
) -> None:
    with watched_page(browser, {"width": 1000, "height": 900}) as page:
        page.add_init_script(HOOK)
        page.goto(f"{delayed['url']}/?workerId=SEEN1&assignmentId=A1")
        page.wait_for_selector("#screen-consent:not([hidden])")
        page.check("#consent-check")
        page.click("#consent-button")
        page.click("#start-button")
        page.wait_for_selector("#screen-game:not([hidden])")
        page.wait_for_function(READY)
        start = _game(page)
        assert (start["x"], start["y"], start["mode"]) == ("0", "0", "H")
        _press_and_wait(page, "Space")  # step 0: rotate to V
        _press_and_wait(page, "ArrowDown")  # step 1: (0, 1)
        page.keyboard.press("ArrowDown")  # step 2: (0, 2), and the assistant switches to H
        # the step is back (the page shows its mode at once) and its switch is turning
        page.wait_for_function("() => document.querySelector('#game').dataset.mode === 'H'")
        assert _game(page)["steps"] == "2", "the switch is still being drawn"
        page.keyboard.press("ArrowRight")  # typed ahead: step 3
        page.keyboard.press("ArrowRight")  # and step 4
        assert _game(page)["steps"] == "2", "both taps went down while the robot turned"
        page.wait_for_function("() => Number(document.querySelector('#game').dataset.steps) >= 5")
        # then on to the goal, each key after the step before it was drawn
        for _ in range(10):
            page.wait_for_function(
                "() => document.querySelector('#game').dataset.ready === '1'"
                " || !document.querySelector('#trial-end').hidden"
                " || document.body.dataset.view === 'survey'"
            )
            if page.evaluate("document.querySelector('#game').dataset.ready") != "1":
                break
            _press_and_wait(page, _toward_the_goal(_game(page)))
        else:
            raise AssertionError(f"the goal was not reached: {_game(page)}")
        # the trial's end screen shows: its last step's display goes with the input log
        # (sent within its batch of a second); wait until it is stored
        for _ in range(100):
            ep, steps = _stored(delayed["db"])
            if ep["final_shown_ms"] is not None:
                break
            page.wait_for_timeout(100)
        else:
            raise AssertionError(f"the last step's display was never stored: {ep}")
        frames: list[list[float]] = page.evaluate("window.__frames")

    assert delayed["proxy"].connections > 0  # the page went through the delayed link
    assert [s["seq"] for s in steps] == list(range(len(steps)))
    assert [s["action"] for s in steps[:3]] == [0, 0, 1]  # step 2 switched
    # the two taps: pressed while step 2 (the switch) was being drawn, so the last step
    # on screen was step 1; typed ahead of step 2 and of step 3
    assert [(s["seq"], s["seen"], s["typed_ahead"]) for s in steps[3:5]] == [
        (3, 1, True),
        (4, 1, True),
    ]
    assert steps[3]["since_shown_ms"] < 0  # pressed before step 2 had finished drawing
    assert steps[3]["queued"] == 1  # key 4 waited behind key 3 when it was sent
    # the keys before and after were pressed after the step before them was drawn
    assert all(s["typed_ahead"] is False for s in steps[:3] + steps[5:]), steps
    assert all(s["since_shown_ms"] >= 0 for s in steps[:3] + steps[5:])
    # every key knew what was on screen; each (but the first) its predecessor's round trip
    for s in steps:
        assert s["seen"] is not None
        assert s["prev_shown_ms"] is not None
        assert s["client_time_ms"] is not None
    for s in steps[1:]:
        assert RTT_MS <= s["prev_rtt_ms"] < RTT_MS + 1000, s
    assert ep["final_rtt_ms"] is not None
    assert ep["final_rtt_ms"] >= RTT_MS
    # the keydowns say the same seen
    with sqlite3.connect(delayed["db"]) as conn:
        logged = dict(
            conn.execute("SELECT n, seen FROM keydown WHERE episode_id = ?", (ep["id"],)).fetchall()
        )
    for s in steps:
        assert logged[s["press"]] == s["seen"]

    # each step's stored display time against the frame the test saw it drawn in
    rests = _rest_poses(frames)
    assert len(rests) == len(steps) + 1, (len(rests), len(steps))  # the start, every step
    shown = [s["shown_ms"] for s in steps]
    assert shown[-1] == ep["final_shown_ms"]
    assert shown[:-1] == [s["prev_shown_ms"] for s in steps[1:]]
    # the trial's start: stamped by the frame that first drew it
    assert steps[0]["prev_shown_ms"] == pytest.approx(rests[0][0], abs=TOLERANCE_MS)
    gaps = [seen_at - stored for (seen_at, _), stored in zip(rests[1:], shown, strict=True)]
    _the_console_shows_it(browser, delayed, ep["id"], steps)
    if os.environ.get("ASSISTLAB_SHOW_GAPS"):
        print("display gaps (ms), seen minus stored:", [round(g, 1) for g in gaps])
    assert all(abs(g) <= TOLERANCE_MS for g in gaps), gaps


def _the_console_shows_it(
    browser: Any, delayed: dict[str, Any], episode: str, steps: list[dict[str, Any]]
) -> None:
    """The console's replay marks the typed-ahead keys; its participants page shows the
    round trips and the share typed ahead (docs/console.md). Screenshots at 1280x800."""
    shots = Path(SHOTS) if SHOTS else delayed["tmp"]
    with watched_page(browser, {"width": 1280, "height": 800}) as page:
        page.goto(delayed["direct"] + "/admin/participants")  # the console: no delay
        page.wait_for_selector("#login-form")
        page.errors[:] = [e for e in page.errors if "status of 401" not in e]
        page.fill("#username", USER)
        page.fill("#password", PASSWORD)
        page.click("#sign-in")
        page.wait_for_function("() => document.querySelector('#list').dataset.loaded === '1'")
        cells = page.eval_on_selector_all(
            "#list tbody tr td", "tds => tds.map(td => td.textContent.trim())"
        )
        ahead = sum(bool(s["typed_ahead"]) for s in steps[1:])
        assert f"{round(100 * ahead / (len(steps) - 1))}%" in cells, cells
        rtt = next(c for c in cells if " / " in c)  # "median / p95", in ms
        median, p95 = (float(v) for v in rtt.split(" / "))
        assert RTT_MS <= median <= p95, rtt
        page.screenshot(path=str(shots / "display-participants.png"))
        page.goto(f"{delayed['direct']}/admin/episodes/{episode}")
        page.wait_for_function("() => document.querySelector('#replay').dataset.ready === '1'")
        marks = page.eval_on_selector_all(
            "#key-strip .key-mark", "ms => ms.map(m => m.dataset.ahead)"
        )
        assert marks == ["1" if s["typed_ahead"] else "0" for s in steps]
        page.click("#key-strip .key-mark[data-step='4']")  # step 4 is seq 3, typed ahead
        page.wait_for_function("() => document.querySelector('#replay').dataset.step === '4'")
        assert page.eval_on_selector("#replay", "e => e.dataset.typedAhead") == "1"
        assert page.is_visible("#step-ahead")
        said = page.inner_text("#step-seen")
        assert said.startswith("step 2: typed ahead of step 3 ("), said
        assert page.inner_text("#step-rtt").endswith(" ms")
        page.screenshot(path=str(shots / "display-replay.png"))
        page.click("#key-strip .key-mark[data-step='2']")
        page.wait_for_function("() => document.querySelector('#replay').dataset.step === '2'")
        assert page.eval_on_selector("#replay", "e => e.dataset.typedAhead") == "0"
        assert not page.is_visible("#step-ahead")
