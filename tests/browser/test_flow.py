"""The participant's whole flow in a real headless Chromium (issue 3, Must show).

A real ``assistlab serve`` (conftest.py) with a small study: the map ``tiny``
(``S..1 / .#.. / ...2``), one practice trial and one scored trial in ``direct``. The
game is played with the keyboard only; the page's ``#game`` element exposes the state
the test needs as data attributes (goal, x, y, mode, episode, ready, steps).
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import pytest

from server.bots.local import local_server
from tests.browser.conftest import STUDY

pytestmark = pytest.mark.browser

SANDBOX = "https%3A%2F%2Fworkersandbox.mturk.com"
SCREENSHOT = os.environ.get("ASSISTLAB_GAME_SCREENSHOT")

READY_OR_SURVEY = """() => document.body.dataset.view === 'survey'
    || document.querySelector('#game').dataset.ready === '1'
    || (!document.querySelector('#trial-end').hidden
        && !document.querySelector('#trial-end-button').disabled)"""
BREAK_READY = """() => !document.querySelector('#trial-end').hidden
    && !document.querySelector('#trial-end-button').disabled"""


def _mturk_url(server: dict[str, Any], worker: str, assignment: str) -> str:
    return (
        f"{server['url']}/?workerId={worker}&assignmentId={assignment}&hitId=H1"
        f"&turkSubmitTo={SANDBOX}"
    )


def _game(page: Any) -> dict[str, str]:
    data: dict[str, str] = page.eval_on_selector("#game", "e => ({...e.dataset})")
    return data


def _next_key(d: dict[str, str]) -> str:
    """The keys to ``tiny``'s goals from anywhere on the path the test takes: down the
    left column (vertical mode), then right along the goal's row (horizontal mode)."""
    x, y, gy = int(d["x"]), int(d["y"]), int(d["goalY"])
    if y != gy:
        assert x == 0, d
        return "ArrowDown" if d["mode"] == "V" else "Space"
    return "ArrowRight" if d["mode"] == "H" else "Space"


def _press(page: Any, key: str) -> None:
    """Press ``key`` and wait until its step has been animated."""
    before = int(_game(page)["steps"])
    page.keyboard.press(key)
    page.wait_for_function(
        "n => Number(document.querySelector('#game').dataset.steps) > n", arg=before
    )


def _play_trial(page: Any, keys: int | None = None, go_on: bool = True) -> str:
    """Play the current trial to its goal (or only ``keys`` keys); returns ``next`` when
    the next trial shows, ``survey`` after the last one, ``paused`` after ``keys``, and
    ``break`` on the trial's end screen when not ``go_on``."""
    page.wait_for_function(READY_OR_SURVEY)
    episode = _game(page)["episode"]
    for pressed in range(40):
        page.wait_for_function(READY_OR_SURVEY)
        if page.evaluate("document.body.dataset.view") == "survey":
            return "survey"
        if page.evaluate(BREAK_READY):
            if not go_on:
                return "break"
            last = _go_on(page)
            return "survey" if last else "next"
        d = _game(page)
        if d["episode"] != episode:
            return "next"
        if keys is not None and pressed == keys:
            return "paused"
        _press(page, _next_key(d))
    raise AssertionError(f"the goal was not reached: {_game(page)}")


def _go_on(page: Any) -> bool:
    """On a trial's end screen, press Enter once it takes it; True if it was the last
    trial's (the survey follows)."""
    page.wait_for_function(BREAK_READY)
    last = "questions" in page.inner_text("#trial-end-button")
    page.keyboard.press("Enter")
    page.wait_for_function("() => document.querySelector('#trial-end').hidden")
    return last


def _consent_with_the_keyboard(page: Any) -> None:
    page.wait_for_selector("#screen-consent:not([hidden])")
    assert page.evaluate("document.activeElement.id") == "consent-check"
    page.keyboard.press("Space")
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") == "consent-button"
    page.keyboard.press("Enter")
    page.wait_for_selector("#screen-instructions:not([hidden])")
    assert page.evaluate("document.activeElement.id") == "start-button"
    page.keyboard.press("Enter")
    page.wait_for_selector("#screen-game:not([hidden])")


def _consent_and_start(page: Any, server: dict[str, Any], worker: str, assignment: str) -> str:
    """Open the study as a sandbox worker, consent, start; the instructions' line on
    what a reload does (read before starting)."""
    page.goto(_mturk_url(server, worker, assignment))
    page.wait_for_selector("#screen-consent:not([hidden])")
    page.check("#consent-check")
    page.click("#consent-button")
    policy: str = page.inner_text("#refresh-policy")
    page.click("#start-button")
    return policy


def _answer_the_survey(page: Any) -> None:
    page.wait_for_selector("#screen-survey:not([hidden])")
    # the answers take no input for a second (game keys must not answer them); a click
    # before that is lost, as a worker's would be
    page.wait_for_function("() => !document.querySelector('#survey-form').inert")
    # the study is `direct`: the item on the automatic switches is not asked
    asked = page.evaluate("() => [...new FormData(document.querySelector('#survey-form'))]")
    assert asked == [["comments", ""]]  # no radio chosen yet; the text box is empty
    names = "() => [...document.querySelectorAll('#survey-form input')].map(e => e.name)"
    assert set(page.evaluate(names)) == {"control", "frustration"}
    for name, value in (("control", 5), ("frustration", 2)):
        page.check(f"input[name='{name}'][value='{value}']")
    page.fill("textarea[name='comments']", "fine & <dandy>")
    page.click("#survey-submit")


def _answers(db: Path, worker: str) -> dict[str, str]:
    """The survey answers stored for ``worker`` (some of them: those the test gave)."""
    with sqlite3.connect(db) as conn:
        rows = conn.execute(
            "SELECT a.item, a.value FROM survey_answer a JOIN participant p"
            " ON a.participant_id = p.id WHERE upper(p.worker_id) = upper(?)",
            (worker,),
        ).fetchall()
    stored = dict(rows)
    return {k: stored[k] for k in ("control", "comments") if k in stored}


def _steps(db: Path, worker: str) -> list[tuple[int, int, int]]:
    with sqlite3.connect(db) as conn:
        rows = conn.execute(
            "SELECT e.trial_index, s.seq, s.key FROM step s JOIN episode e ON s.episode_id = e.id"
            " JOIN participant p ON e.participant_id = p.id WHERE upper(p.worker_id) = upper(?)"
            " ORDER BY e.trial_index, s.seq",
            (worker,),
        ).fetchall()
    return [tuple(r) for r in rows]


def test_a_worker_plays_the_study_and_the_form_goes_to_the_sandbox(
    page: Any, server: dict[str, Any], tmp_path: Path
) -> None:
    posted: list[dict[str, Any]] = []

    def mturk(route: Any) -> None:
        req = route.request
        posted.append({"url": req.url, "method": req.method, "body": req.post_data or ""})
        route.fulfill(status=200, content_type="text/html", body="<p id='mturk'>received</p>")

    page.route("https://workersandbox.mturk.com/**", mturk)
    page.goto(_mturk_url(server, "W1", "A1"))
    _consent_with_the_keyboard(page)

    page.wait_for_function(READY_OR_SURVEY)
    assert _game(page)["practice"] == "1"
    assert page.inner_text("#trial-counter") == "Practice"
    # the canvas is an image described in words, for a screen reader
    assert page.get_attribute("#game-canvas", "role") == "img"
    d = _game(page)
    said = page.text_content("#game-text")
    assert said.startswith(f"Robot at column {int(d['x']) + 1}, row {int(d['y']) + 1}, in ")
    assert f"Your goal is number {int(d['goal']) + 1}" in said
    _press(page, _next_key(d))
    assert page.text_content("#game-text") != said  # it follows the robot
    assert _play_trial(page) == "next"

    page.wait_for_function(READY_OR_SURVEY)
    d = _game(page)
    assert d["practice"] == "0"
    assert page.inner_text("#trial-counter") == "Trial 1 of 1"
    assert _play_trial(page, keys=1) == "paused"
    page.screenshot(path=SCREENSHOT or str(tmp_path / "game.png"))
    assert _play_trial(page) == "survey"

    _answer_the_survey(page)
    page.wait_for_selector("#mturk")
    assert len(posted) == 1
    assert posted[0]["url"] == "https://workersandbox.mturk.com/mturk/externalSubmit"
    assert posted[0]["method"] == "POST"
    form = parse_qs(posted[0]["body"])
    # the assignment and a flag only: the answers stay here (issue 10)
    assert form == {"assignmentId": ["A1"], "completed": ["1"]}
    assert _answers(server["db"], "W1") == {"control": "5", "comments": "fine & <dandy>"}
    # every key pressed is one step row: none lost, none doubled
    steps = _steps(server["db"], "W1")
    assert [s[0] for s in steps].count(0) >= 3
    assert len(steps) == len(set((t, s) for t, s, _ in steps))


def test_arrow_keys_pressed_through_the_end_of_the_game_leave_the_survey_untouched(
    page: Any, server: dict[str, Any]
) -> None:
    page.route(
        "https://workersandbox.mturk.com/**",
        lambda route: route.fulfill(
            status=200, content_type="text/html", body="<p id='mturk'>received</p>"
        ),
    )
    keys_through_the_end_leave_the_survey_untouched(page, server, "W-keys", "A-keys")


def keys_through_the_end_leave_the_survey_untouched(
    page: Any, server: dict[str, Any], worker: str, assignment: str
) -> None:
    """The last trial's final key, then the game's keys held on (16 presses 250 ms apart,
    as a worker still steering does) through the trial's end and the survey's arrival:
    no answer is chosen, focus is on no answer, and the survey then works as usual.
    (Shared with test_firefox.py; the caller intercepts the final POST.)"""
    page.goto(_mturk_url(server, worker, assignment))
    page.wait_for_selector("#screen-consent:not([hidden])")
    page.check("#consent-check")
    page.click("#consent-button")
    page.click("#start-button")
    assert _play_trial(page) == "next"
    page.wait_for_function(READY_OR_SURVEY)
    while True:  # the scored trial, up to its last key
        page.wait_for_function(READY_OR_SURVEY)
        d = _game(page)
        if int(d["y"]) == int(d["goalY"]) and d["mode"] == "H":
            if int(d["x"]) + 1 == int(d["goalX"]):
                break
        _press(page, _next_key(d))
    page.keyboard.press("ArrowRight")  # reaches the goal: the game ends
    seen = []
    keys = ["ArrowRight", "ArrowLeft", "ArrowDown", "Space"] * 2
    for key in keys:  # on the last trial's end screen: arrows and Space do not go on
        page.keyboard.press(key)
        seen.append(page.evaluate("() => document.body.dataset.view"))
        time.sleep(0.25)
    assert seen == ["game"] * len(keys), seen
    assert _go_on(page), "the last end screen leads to the survey"
    for key in keys:  # and on into the survey's first seconds
        page.keyboard.press(key)
        seen.append(page.evaluate("() => document.body.dataset.view"))
        time.sleep(0.25)
    assert seen[-4:] == ["survey"] * 4, seen
    checked = page.evaluate("() => document.querySelectorAll('#survey-form input:checked').length")
    assert checked == 0
    focused = page.evaluate("() => document.activeElement.id || document.activeElement.tagName")
    assert focused == "survey-title"
    _answer_the_survey(page)  # a click reaches the answers once the pause is over
    page.wait_for_selector("#mturk")


PROBLEM_SHOWN = """() => document.querySelector('#status-line').textContent
    .startsWith('Connection problem')"""


def test_three_seconds_offline_show_the_problem_and_lose_no_key(
    page: Any, server: dict[str, Any]
) -> None:
    """The browser goes offline for 3 s with a key on its way: the status line says so
    within 2 s (not "Connected"), the key is kept, and within a second of the network's
    return the game reconnects, the key is stored once and play goes on."""
    page.goto(_mturk_url(server, "W-off", "A-off"))
    page.wait_for_selector("#screen-consent:not([hidden])")
    page.check("#consent-check")
    page.click("#consent-button")
    page.click("#start-button")
    page.wait_for_function(READY_OR_SURVEY)
    _press(page, _next_key(_game(page)))
    page.wait_for_function("() => document.querySelector('#game').dataset.acked === '0'")
    page.context.set_offline(True)
    went = time.monotonic()
    page.keyboard.press(_next_key(_game(page)))  # key 1, into the dead link
    page.wait_for_function(PROBLEM_SHOWN, timeout=2000)
    assert time.monotonic() - went <= 2.0
    time.sleep(max(0.0, 3.0 - (time.monotonic() - went)))
    assert page.evaluate(PROBLEM_SHOWN) or "reconnecting" in page.inner_text("#status-line")
    page.context.set_offline(False)
    back = time.monotonic()
    page.wait_for_function("() => document.querySelector('#game').dataset.acked === '1'")
    assert time.monotonic() - back <= 1.5, "key 1 stored within a second or so of the return"
    assert page.inner_text("#status-line").startswith("Connected")
    assert _play_trial(page) == "next"  # the practice goes on to its end
    steps = [(t, seq) for t, seq, _ in _steps(server["db"], "W-off") if t == 0]
    assert [seq for _, seq in steps] == list(range(len(steps)))  # none lost, none doubled
    assert len(steps) >= 3


def test_a_repeat_worker_reads_why_in_plain_words(page: Any, server: dict[str, Any]) -> None:
    """The same worker on another assignment is refused with a page that says why in
    the platform's words, not the server's internal reason (which names study ids)."""
    page.goto(_mturk_url(server, "W-rep", "A-rep1"))
    page.wait_for_selector("#screen-consent:not([hidden])")
    page.goto(_mturk_url(server, "W-rep", "A-rep2"))
    page.wait_for_selector("#screen-message:not([hidden])")
    assert page.inner_text("#message-title") == "You cannot take part in this study"
    text = page.inner_text("#message-text")
    assert "already taken part in this study" in text
    assert "Please return the HIT; thank you for your interest." in text
    assert "browser-test" not in text  # the study's id
    # the browser logs the refused request (403) itself: that is the expected refusal
    assert all("403" in e for e in page.errors), page.errors
    page.errors.clear()


def test_a_reload_in_the_middle_of_a_trial_resumes_it(page: Any, server: dict[str, Any]) -> None:
    reload_mid_trial_resumes(page, server, "W2", "A2")


def reload_mid_trial_resumes(
    page: Any, server: dict[str, Any], worker: str, assignment: str
) -> None:
    """Two keys into the scored trial, reload: the same episode, position and mode come
    back, the trial finishes with steps 0, 1, 2, ... and the events say what happened.
    ``page`` is a Playwright page or test_firefox's BiDi tab (the same calls)."""
    _consent_and_start(page, server, worker, assignment)
    assert _play_trial(page) == "next"  # the practice
    assert _play_trial(page, keys=2) == "paused"  # two keys into the scored trial
    before = _game(page)
    page.wait_for_function("() => document.querySelector('#game').dataset.acked === '1'")

    page.reload()
    page.wait_for_selector("#screen-game:not([hidden])")  # no consent, no instructions
    page.wait_for_function(READY_OR_SURVEY)
    after = _game(page)
    for key in ("episode", "x", "y", "mode", "goal", "trial"):
        assert after[key] == before[key], key
    assert page.inner_text("#trial-counter") == "Trial 1 of 1"

    assert _play_trial(page) == "survey"
    steps = _steps(server["db"], worker)
    scored = [s for t, s, _ in steps if t == 1]
    assert scored == list(range(len(scored)))  # 0, 1, 2, ...: none lost or doubled
    with sqlite3.connect(server["db"]) as conn:
        events = conn.execute(
            "SELECT ev.kind, ev.payload FROM event ev JOIN participant p"
            " ON ev.participant_id = p.id WHERE upper(p.worker_id) = upper(?)",
            (worker,),
        ).fetchall()
    assert {"reload", "reconnect", "disconnect"} <= {kind for kind, _ in events}
    reloads = [json.loads(payload)["reload"] for kind, payload in events if kind == "reconnect"]
    assert reloads == [True]  # the page said it was reloaded; the study's policy: resume


def _policy_server(
    tmp_path_factory: pytest.TempPathFactory, policy: str
) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp(f"browser-{policy}")
    study = STUDY.replace('id = "browser-test"', f'id = "browser-{policy.replace("_", "-")}"')
    (tmp / "study.toml").write_text(study + f'refresh_policy = "{policy}"\n')
    db = tmp / "p.db"
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_ENV": "test"}
    with local_server(
        tmp / "study.toml", f"sqlite:///{db}", tmp / "server.log", settings=settings
    ) as url:
        yield {"url": url, "db": db}


@pytest.fixture(scope="module")
def restart_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The same study with ``refresh_policy = "restart_trial"``."""
    yield from _policy_server(tmp_path_factory, "restart_trial")


@pytest.fixture(scope="module")
def exclude_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The same study with ``refresh_policy = "exclude"``."""
    yield from _policy_server(tmp_path_factory, "exclude")


def test_under_exclude_a_reload_mid_trial_ends_the_part_with_a_clear_page(
    page: Any, exclude_server: dict[str, Any]
) -> None:
    policy = _consent_and_start(page, exclude_server, "W6", "A6")
    assert "your part in the study ends" in policy
    assert _play_trial(page) == "next"  # the practice
    assert _play_trial(page, keys=2) == "paused"  # two keys into the scored trial
    page.wait_for_function("() => document.querySelector('#game').dataset.acked === '1'")

    page.reload()
    page.wait_for_selector("#screen-message:not([hidden])")
    assert "You reloaded the page during a trial" in page.inner_text("#message-text")
    page.reload()  # and again: the session has ended, the page says so
    page.wait_for_selector("#screen-message:not([hidden])")
    assert page.inner_text("#message-title") == "Your part in this study has ended"
    with sqlite3.connect(exclude_server["db"]) as conn:
        status = conn.execute("SELECT status FROM participant WHERE worker_id = 'W6'").fetchone()
        outcomes = conn.execute(
            "SELECT trial_index, outcome FROM episode ORDER BY trial_index"
        ).fetchall()
    assert status == ("abandoned",)
    assert outcomes == [(0, "reached"), (1, "excluded")]


def test_under_restart_trial_a_reload_starts_the_trial_again(
    page: Any, restart_server: dict[str, Any]
) -> None:
    policy = _consent_and_start(page, restart_server, "W5", "A5")
    assert "that trial starts again" in policy
    page.wait_for_function(READY_OR_SURVEY)
    start = _game(page)
    assert _play_trial(page, keys=2) == "paused"  # two keys into the practice round
    page.wait_for_function("() => document.querySelector('#game').dataset.acked === '1'")

    page.reload()
    page.wait_for_function(READY_OR_SURVEY)
    again = _game(page)
    assert again["episode"] != start["episode"]  # a new attempt of the same trial
    for key in ("x", "y", "mode", "goal", "trial"):
        assert again[key] == start[key], key
    assert _play_trial(page) == "next"
    with sqlite3.connect(restart_server["db"]) as conn:
        rows = conn.execute(
            "SELECT trial_index, attempt, outcome, n_steps FROM episode"
            " ORDER BY trial_index, attempt"
        ).fetchall()
    assert rows[0] == (0, 0, "restarted", 2)
    assert rows[1][:3] == (0, 1, "reached")


def test_a_preview_cannot_start(page: Any, server: dict[str, Any]) -> None:
    api_calls: list[str] = []
    page.on("request", lambda req: api_calls.append(req.url) if "/api/" in req.url else None)
    preview = "ASSIGNMENT_ID_NOT_AVAILABLE"
    page.goto(f"{server['url']}/?assignmentId={preview}&hitId=H1&turkSubmitTo={SANDBOX}")
    page.wait_for_selector("#screen-instructions:not([hidden])")
    assert page.is_disabled("#start-button")
    assert page.is_visible("#preview-notice")
    assert "accept the HIT to start" in page.inner_text("#preview-notice")
    page.keyboard.press("Enter")
    page.keyboard.press("Space")
    page.wait_for_timeout(300)
    assert page.is_visible("#screen-instructions")
    assert api_calls == []
