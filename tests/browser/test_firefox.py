"""The participant's flow in Debian's Firefox ESR, headless (``apt-get install firefox-esr``).

The same study, server and moves as test_flow.py (whose helpers play here too), in
``/usr/bin/firefox-esr`` or ``/usr/lib/firefox-esr/firefox-esr`` (another binary via
``ASSISTLAB_FIREFOX``); never a downloaded browser build. Playwright 1.65 cannot open a
page in Firefox 153 ESR over WebDriver BiDi (``emulation.setMediaFeaturesOverride``:
unknown command), so _bidi.py drives it over BiDi itself: trusted key and mouse input,
request interception, console messages, request bodies.

Firefox gets a fresh profile whose proxy is a trap on 127.0.0.1: any connection to a
host other than loopback would land there, and the test fails if one does; telemetry,
updates, Remote Settings, Safe Browsing and the captive-portal check are switched off.

Without Firefox these tests skip, saying so. They are ``browser`` tests: under CI's
``ASSISTLAB_REQUIRE_BROWSER=1`` (tests/conftest.py) a skip is a failure, and ``.ci/run``
installs ``firefox-esr`` as it installs ``chromium``.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import pytest

from server.engine import INPUT_NAMES
from tests.browser._bidi import Firefox, NetworkTrap, Route, Tab, launch, quiet_prefs
from tests.browser.test_flow import (
    READY_OR_SURVEY,
    _answer_the_survey,
    _consent_with_the_keyboard,
    _game,
    _mturk_url,
    _play_trial,
    _steps,
    keys_through_the_end_leave_the_survey_untouched,
    reload_mid_trial_resumes,
)
from tests.browser.test_keys_and_attention import (
    controls_check_ends_the_task_politely,
    controls_check_lets_a_second_try_pass,
    four_taps_are_four_logged_keydowns,
    idle_prompt_and_timeout_behave_as_configured,
)

SUBMIT = "https://workersandbox.mturk.com/mturk/externalSubmit"
# the key pressed -> the input the server stores (INPUT_NAMES[step.key])
GAME_KEY = {
    "ArrowLeft": "left",
    "ArrowRight": "right",
    "ArrowUp": "up",
    "ArrowDown": "down",
    "Space": "rotate",
}


def _firefox_executable() -> str | None:
    """``ASSISTLAB_FIREFOX`` if set, else Debian's firefox-esr; None if not executable."""
    chosen = os.environ.get("ASSISTLAB_FIREFOX")
    candidates = (
        [chosen] if chosen else ["/usr/bin/firefox-esr", "/usr/lib/firefox-esr/firefox-esr"]
    )
    for path in candidates:
        found = shutil.which(path)
        if found:
            return found
    return None


FIREFOX = _firefox_executable()
pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def firefox(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Firefox, NetworkTrap]]:
    """Headless Firefox on a fresh profile and the trap its off-loopback traffic goes to."""
    if FIREFOX is None:
        where = os.environ.get("ASSISTLAB_FIREFOX") or "/usr/bin/firefox-esr"
        msg = f"{where} is missing: apt-get install firefox-esr (or set ASSISTLAB_FIREFOX)"
        pytest.skip(msg)
    trap = NetworkTrap()
    try:
        profile = tmp_path_factory.mktemp("firefox") / "profile"
        with launch(FIREFOX, profile, quiet_prefs(trap.port)) as browser:
            yield browser, trap
    finally:
        trap.close()


@pytest.fixture
def tab(firefox: tuple[Firefox, NetworkTrap]) -> Iterator[Tab]:
    """A tab in a fresh user context; fails the test on any script error or warning, on
    any connection Firefox tried to a host other than loopback, on a failed command."""
    browser, trap = firefox
    with browser.new_tab() as t:
        yield t
        errors = t.errors()
    assert not errors, errors
    assert not trap.hits, f"Firefox tried to reach the network: {trap.hits}"
    assert not browser.session.failures, browser.session.failures


def _only_loopback(tab: Tab, server: dict[str, Any]) -> None:
    """Every request of the page went to the test server or was the intercepted POST
    (``data:`` is no request: Firefox's own stylesheet loads its list-bullet font so)."""
    mine = (server["url"] + "/", server["url"].replace("http:", "ws:") + "/", SUBMIT, "data:")
    others = [u for u in tab.requests if not u.startswith(mine)]
    assert not others, others


def test_a_worker_plays_the_study_in_firefox_and_the_form_goes_to_the_sandbox(
    tab: Tab, server: dict[str, Any], tmp_path: Path
) -> None:
    """The form POST to MTurk is intercepted before it leaves Firefox (BiDi's
    ``network.addIntercept``), answered by the test, and its body read back
    (``network.getData``)."""
    posted: list[Route] = []

    def mturk(route: Route) -> None:
        posted.append(route)
        route.fulfill(200, "text/html", "<p id='mturk'>received</p>")

    tab.collect_request_bodies()
    tab.route(r"https://workersandbox\.mturk\.com/.*", "workersandbox.mturk.com", mturk)
    tab.goto(_mturk_url(server, "F1", "FA1"))
    _consent_with_the_keyboard(tab)
    tab.keyboard.pressed.clear()

    tab.wait_for_function(READY_OR_SURVEY)
    assert _game(tab)["practice"] == "1"
    assert tab.inner_text("#trial-counter") == "Practice"
    assert _play_trial(tab) == "next"

    tab.wait_for_function(READY_OR_SURVEY)
    assert _game(tab)["practice"] == "0"
    assert tab.inner_text("#trial-counter") == "Trial 1 of 1"
    assert _play_trial(tab, keys=1) == "paused"
    assert tab.screenshot(tmp_path / "firefox-game.png").startswith(b"\x89PNG")
    assert _play_trial(tab) == "survey"
    pressed = list(tab.keyboard.pressed)

    _answer_the_survey(tab)
    tab.wait_for_selector("#mturk")
    assert len(posted) == 1
    assert posted[0].url == SUBMIT
    assert posted[0].method == "POST"
    assert posted[0].headers["content-type"] == "application/x-www-form-urlencoded"
    body = tab.request_body(posted[0])
    form = parse_qs(body)
    # the assignment and a flag only: the answers stay here (issue 10)
    assert form == {"assignmentId": ["FA1"], "completed": ["1"]}
    with sqlite3.connect(server["db"]) as conn:
        answers = dict(
            conn.execute(
                "SELECT a.item, a.value FROM survey_answer a JOIN participant p"
                " ON a.participant_id = p.id WHERE p.worker_id = 'F1'"
            ).fetchall()
        )
    assert answers["control"] == "5"
    assert "helpfulness" not in answers  # a `direct` participant is not asked about switches
    assert answers["frustration"] == "2"
    assert answers["comments"] == "fine & <dandy>"
    _only_loopback(tab, server)

    # one step row per key pressed, in order: none lost, none doubled, none reordered
    steps = _steps(server["db"], "F1")
    # (Enter goes on from a trial's end screen: not a game key)
    assert [INPUT_NAMES[key] for _, _, key in steps] == [
        GAME_KEY[k] for k in pressed if k != "Enter"
    ]
    for trial in (0, 1):
        seqs = [seq for t, seq, _ in steps if t == trial]
        assert seqs == list(range(len(seqs))), (trial, seqs)
        assert seqs, trial


def test_keys_through_the_end_of_the_game_leave_the_survey_untouched_in_firefox(
    tab: Tab, server: dict[str, Any]
) -> None:
    tab.route(
        r"https://workersandbox\.mturk\.com/.*",
        "workersandbox.mturk.com",
        lambda route: route.fulfill(200, "text/html", "<p id='mturk'>received</p>"),
    )
    keys_through_the_end_leave_the_survey_untouched(tab, server, "F-keys", "FA-keys")
    _only_loopback(tab, server)


def test_a_reload_in_firefox_resumes_the_trial(tab: Tab, server: dict[str, Any]) -> None:
    """Firefox closes the game's socket when the page unloads; the reloaded page finds
    its token in sessionStorage and rejoins the episode where it was."""
    reload_mid_trial_resumes(tab, server, "F2", "FA2")
    _only_loopback(tab, server)


def test_four_taps_70_ms_apart_are_four_logged_keydowns_in_firefox(
    tab: Tab, server: dict[str, Any]
) -> None:
    tab.goto(_mturk_url(server, "W-ff-taps", "A-ff-taps"))
    tab.wait_for_selector("#screen-consent:not([hidden])")
    tab.click("#consent-check")
    tab.click("#consent-button")
    tab.wait_for_selector("#screen-instructions:not([hidden])")
    tab.click("#start-button")
    four_taps_are_four_logged_keydowns(tab, server, "W-ff-taps")


def test_the_controls_check_lets_a_second_try_pass_in_firefox(
    tab: Tab, attentive: dict[str, Any]
) -> None:
    controls_check_lets_a_second_try_pass(tab, attentive, "W-ff-check")


def test_the_controls_check_ends_the_task_politely_in_firefox(
    tab: Tab, attentive: dict[str, Any]
) -> None:
    controls_check_ends_the_task_politely(tab, attentive, "W-ff-fail")


def test_idle_prompt_and_timeout_behave_as_configured_in_firefox(
    tab: Tab, attentive: dict[str, Any]
) -> None:
    idle_prompt_and_timeout_behave_as_configured(tab, attentive, "W-ff-idle")
