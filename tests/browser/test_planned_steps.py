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

from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
import sqlalchemy as sa

from server.bots.local import local_server
from server.study.models.base import Base
from tests.browser.conftest import watched_page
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


@pytest.fixture(scope="module")
def delayed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("planned")
    (tmp / "study.toml").write_text(STUDY)
    db = tmp / "p.db"
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_ENV": "test"}
    with local_server(
        tmp / "study.toml", f"sqlite:///{db}", tmp / "server.log", settings=settings
    ) as url:
        port = urlsplit(url).port
        assert port is not None
        with DelayProxy(port, rtt_ms=RTT_MS) as proxy:
            yield {"url": proxy.url, "db": db, "proxy": proxy}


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


def test_a_planned_key_is_drawn_when_it_is_pressed(browser: Any, delayed: dict[str, Any]) -> None:
    with watched_page(browser, {"width": 1000, "height": 900}) as page:
        page.goto(f"{delayed['url']}/?workerId=PLAN1&assignmentId=A1")
        page.wait_for_selector("#screen-consent:not([hidden])")
        page.check("#consent-check")
        page.click("#consent-button")
        page.click("#start-button")
        page.wait_for_selector("#screen-game:not([hidden])")
        page.wait_for_function("() => document.querySelector('#game').dataset.ready === '1'")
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
