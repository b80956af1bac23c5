"""The input log, the controls check and the idle prompt in a real headless Chromium
(issue 9, Must show); the input log's test runs in Firefox too (test_firefox.py).

A study like conftest.py's (the map ``tiny``, one practice and one scored trial in
``direct``) with the attention options on: a controls check with two tries, "are you
still there?" after 3 s without a key and the end of the part after 6 s.
"""

from __future__ import annotations

import time
from typing import Any

import pytest

from tests.browser.test_flow import READY_OR_SURVEY, _game, _mturk_url
from tests.helpers.records import keydowns as _logged
from tests.helpers.records import rows as _rows
from tests.helpers.records import steps as _pressed

pytestmark = pytest.mark.browser

RIGHT = {"lying": 0, "space": 1, "slow": 1}  # server/study/comprehension.py


def four_taps_are_four_logged_keydowns(page: Any, server: dict[str, Any], worker: str) -> None:
    """Four arrow taps 70 ms apart into the practice round: four keydowns are stored, and
    the steps that name them plus the keydowns ignored are all four, each once; the
    stored inputs are the keys pressed, in order. (Shared with test_firefox.py: ``page``
    is a Playwright page or a BiDi tab.)"""
    page.wait_for_function(READY_OR_SURVEY)
    assert _game(page)["x"] == "0"
    taps = ["ArrowLeft", "ArrowRight", "ArrowLeft", "ArrowRight"]  # tiny: none ends the trial
    for key in taps:
        page.keyboard.press(key)
        time.sleep(0.07)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        logged = _logged(server["db"], worker, 0)
        steps = _pressed(server["db"], worker, 0)
        if len(logged) == 4 and len(steps) + sum(o == "ignored" for _, _, o, _ in logged) == 4:
            break
        time.sleep(0.1)
    assert [n for n, *_ in logged] == [0, 1, 2, 3], logged
    applied = {press for _, _, press in steps}
    ignored = {n for n, _, outcome, _ in logged if outcome == "ignored"}
    assert applied.isdisjoint(ignored)
    assert applied | ignored == {0, 1, 2, 3}, (logged, steps)
    assert logged[0][2] == "sent"
    # the policy: one in flight, three may wait, so a burst of four is all played
    assert ignored == set(), logged
    assert [key for _, key, _ in steps] == [0, 1, 0, 1]  # left, right, left, right
    assert [press for _, _, press in steps] == [0, 1, 2, 3]


def _start(page: Any, server: dict[str, Any], worker: str) -> None:
    page.goto(_mturk_url(server, worker, f"A-{worker}"))
    page.wait_for_selector("#screen-consent:not([hidden])")
    page.check("#consent-check")
    page.click("#consent-button")
    page.wait_for_selector("#screen-instructions:not([hidden])")


def _answer(page: Any, answers: dict[str, int]) -> None:
    for question, choice in answers.items():
        page.check(f"#check-form input[name='{question}'][value='{choice}']")
    page.click("#check-submit")


def test_four_taps_70_ms_apart_are_four_logged_keydowns(page: Any, server: dict[str, Any]) -> None:
    page.goto(_mturk_url(server, "W-taps", "A-taps"))
    page.wait_for_selector("#screen-consent:not([hidden])")
    page.check("#consent-check")
    page.click("#consent-button")
    # a direct participant reads nothing about an assistant
    page.wait_for_selector("#screen-instructions:not([hidden])")
    assert not page.is_visible("#assist-note")
    assert not page.is_visible("#assist-control")
    page.click("#start-button")
    four_taps_are_four_logged_keydowns(page, server, "W-taps")


def _within(page: Any, source: str, seconds: float) -> None:
    """``wait_for_function`` with a timeout in seconds (Playwright counts in ms, the
    Firefox harness of _bidi.py in seconds)."""
    bidi = type(page).__name__ == "Tab"
    page.wait_for_function(source, timeout=seconds if bidi else seconds * 1000)


def _shown(selector: str) -> str:
    return f"() => !document.querySelector({selector!r}).hidden"


def controls_check_lets_a_second_try_pass(page: Any, server: dict[str, Any], worker: str) -> None:
    """One wrong answer: marked, in words too, with the tries left; then all right: the
    game starts. Two tries stored. (Shared with test_firefox.py.)"""
    _start(page, server, worker)
    page.click("#start-button")
    page.wait_for_selector("#screen-check:not([hidden])")
    assert page.inner_text("#check-error") == "You have 2 tries."
    _answer(page, {**RIGHT, "space": 0})  # one wrong
    page.wait_for_function(
        "() => document.querySelector('#check-error').textContent.startsWith('Not quite')"
    )
    assert "1 answer is not right" in page.inner_text("#check-error")
    assert "1 try left" in page.inner_text("#check-error")
    wrong = page.evaluate(
        "() => [...document.querySelectorAll('#check-form fieldset.wrong')]"
        ".map(e => e.dataset.question)"
    )
    assert wrong == ["space"]
    assert "(not right: try again)" in page.inner_text("fieldset[data-question='space'] legend")
    # "Read the instructions again" costs no try: the instructions, then the check afresh
    page.click("#check-form button[type='button']")
    page.wait_for_selector("#screen-instructions:not([hidden])")
    page.click("#start-button")
    page.wait_for_selector("#screen-check:not([hidden])")
    assert page.inner_text("#check-error") == "You have 1 try."
    fresh = page.evaluate(
        "() => [document.querySelectorAll('#check-form input:checked').length,"
        " document.querySelectorAll('#check-form fieldset.wrong').length]"
    )
    assert fresh == [0, 0]
    _answer(page, RIGHT)
    page.wait_for_selector("#screen-game:not([hidden])")
    page.wait_for_function(READY_OR_SURVEY)
    events = _rows(
        server["db"],
        "SELECT json_extract(e.payload, '$.passed') FROM event e JOIN participant p"
        " ON e.participant_id = p.id WHERE upper(p.worker_id) = upper(?)"
        " AND e.kind = 'comprehension'"
        " ORDER BY e.id",
        worker,
    )
    assert [passed for (passed,) in events] == [0, 1]


def controls_check_ends_the_task_politely(page: Any, server: dict[str, Any], worker: str) -> None:
    """Two wrong tries: the polite end, ``screened_out``; a reload does not get round it.
    (Shared with test_firefox.py.)"""
    _start(page, server, worker)
    page.click("#start-button")
    page.wait_for_selector("#screen-check:not([hidden])")
    _answer(page, {"lying": 1, "space": 1, "slow": 1})
    page.wait_for_function(
        "() => document.querySelector('#check-error').textContent.includes('1 try left')"
    )
    _answer(page, {"lying": 1, "space": 1, "slow": 1})
    page.wait_for_selector("#screen-message:not([hidden])")
    assert page.inner_text("#message-title") == "Thank you for your interest"
    assert "Please return the HIT" in page.inner_text("#message-text")
    status = _rows(
        server["db"], "SELECT status FROM participant WHERE upper(worker_id) = upper(?)", worker
    )
    assert status == [("screened_out",)]
    page.reload()
    page.wait_for_selector("#screen-message:not([hidden])")
    assert page.inner_text("#message-title") == "Thank you for your interest"


def idle_prompt_and_timeout_behave_as_configured(
    page: Any, server: dict[str, Any], worker: str
) -> None:
    """ "Are you still there?" after 3 s without a key; a key answers it without moving
    the robot; 6 s after that key the part ends (abandoned), with its events and the key
    logged as ``paused``. (Shared with test_firefox.py.)"""
    _start(page, server, worker)
    page.click("#start-button")
    page.wait_for_selector("#screen-check:not([hidden])")
    _answer(page, RIGHT)
    page.wait_for_function(READY_OR_SURVEY)
    assert not page.evaluate(_shown("#idle-prompt"))
    assert _game(page)["idle"] == "0"
    _within(page, _shown("#idle-prompt"), 5)  # after 3 s
    assert _game(page)["idle"] == "1"  # the documented signal (docs/game.md)
    page.keyboard.press("ArrowRight")  # answers the prompt: not a move
    _within(page, f"() => !({_shown('#idle-prompt')})()", 2)
    assert _game(page)["idle"] == "0"
    assert _game(page)["steps"] == "0"
    # no key again: the prompt, then the end of the part 6 s after the last key
    _within(page, _shown("#screen-message"), 12)
    assert page.inner_text("#message-title") == "Your part in this study has ended"
    # idle_timeout_minutes = 0.1: said in seconds, not as a fraction of a minute
    assert "saw no key for 6 seconds, so" in page.inner_text("#message-text")
    db = server["db"]
    status = _rows(db, "SELECT status FROM participant WHERE upper(worker_id) = upper(?)", worker)
    assert status == [("abandoned",)]
    phases = _rows(
        db,
        "SELECT json_extract(e.payload, '$.phase') FROM event e JOIN participant p"
        " ON e.participant_id = p.id WHERE upper(p.worker_id) = upper(?)"
        " AND e.kind = 'idle' ORDER BY e.id",
        worker,
    )
    # the page's own events come over the game socket, in order; `abandoned` is stored
    # by POST /api/abandon, sent at the same moment as the socket's `timeout`, and the
    # two channels commit in either order (Firefox's run had `abandoned` first, by id)
    got = [p for (p,) in phases]
    assert got[:3] == ["prompt", "back", "prompt"], got
    assert sorted(got[3:]) == ["abandoned", "timeout"], got
    outcomes = _rows(
        db,
        "SELECT e.outcome FROM episode e JOIN participant p ON e.participant_id = p.id"
        " WHERE upper(p.worker_id) = upper(?)",
        worker,
    )
    assert outcomes == [("abandoned",)]
    assert _logged(db, worker, 0) == [(0, 1, "ignored", "paused")]


def test_the_controls_check_lets_a_second_try_pass(page: Any, attentive: dict[str, Any]) -> None:
    controls_check_lets_a_second_try_pass(page, attentive, "W-check")


def test_the_controls_check_ends_the_task_politely_after_its_tries(
    page: Any, attentive: dict[str, Any]
) -> None:
    controls_check_ends_the_task_politely(page, attentive, "W-fail")


def test_idle_prompt_and_timeout_behave_as_configured(page: Any, attentive: dict[str, Any]) -> None:
    idle_prompt_and_timeout_behave_as_configured(page, attentive, "W-idle")
