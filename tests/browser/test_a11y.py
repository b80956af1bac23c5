"""axe-core on every page a participant or a researcher can see, at two window sizes.

axe-core (vendored in tests/browser/vendor/axe-core/, injected from the file: no
network) runs ``axe.run(document, {resultTypes: ['violations']})`` on each page in the
state a person sees it: the study page's consent, instructions (also an MTurk preview),
the game during a trial, the survey once its answers take input, the done page (MTurk's
"send it again" and, for Prolific and local links, the completion code), the repeat
worker's refusal and the 400 page of an incomplete link; the console's sign-in form
(also with its error) and every page its navigation reaches (live, participants,
episodes, a replay, models, learning curves), and a read-only account's bar. A violation
of impact "serious" or "critical" fails the test, which lists each one with its rule,
impact, help, and the selectors of the elements to fix.

One participant's flow is reused from page to page (one test per window size), so the
module takes about a minute.
"""

from __future__ import annotations

import re
import sqlite3
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from server.admin.users import create_user
from server.bots.local import local_server
from server.bots.runner import run_bots
from server.db import make_engine, session_factory
from tests.browser.conftest import watched_page
from tests.browser.test_console import (
    PASSWORD,
    USER,
    _add_learned_version,
    _add_payments,
    _bots,
)
from tests.browser.test_console import STUDY as CONSOLE_STUDY
from tests.browser.test_flow import (
    READY_OR_SURVEY,
    SANDBOX,
    _answer_the_survey,
    _mturk_url,
    _play_trial,
)

pytestmark = pytest.mark.browser

AXE = Path(__file__).resolve().parent / "vendor" / "axe-core" / "axe.min.js"
BLOCKING = ("serious", "critical")
SIZES = [
    pytest.param({"width": 1280, "height": 720}, id="1280x720"),
    pytest.param({"width": 1024, "height": 640}, id="1024x640"),
]
READER = "grace"  # a second researcher, of scope read
MAX_NODES = 8  # elements listed per violation (the count says how many there are)


# --- axe --------------------------------------------------------------------------------


class Audit:
    """axe's serious and critical violations on the pages seen, named by page."""

    def __init__(self, page: Any, size: dict[str, int]) -> None:
        self.page = page
        self.size = f"{size['width']}x{size['height']}"
        self.pages: list[str] = []
        self.found: list[str] = []

    def check(self, name: str) -> None:
        """axe on the page as it is now (injected once per document)."""
        if not self.page.evaluate("() => typeof window.axe === 'object'"):
            # from the page's own origin (answered here, never by the server): the
            # content security policy allows no inline script, which path= would make
            if not getattr(self, "_routed", False):
                self.page.route(
                    "**/__axe-test__/axe.min.js",
                    lambda route: route.fulfill(path=str(AXE), content_type="text/javascript"),
                )
                self._routed = True
            self.page.add_script_tag(url="/__axe-test__/axe.min.js")
        result = self.page.evaluate("() => axe.run(document, {resultTypes: ['violations']})")
        self.pages.append(name)
        for v in result["violations"]:
            if v["impact"] in BLOCKING:
                self.found.append(_describe(name, self.size, v))

    def assert_clean(self) -> None:
        assert not self.found, (
            f"axe-core found {len(self.found)} serious or critical violation(s) at "
            f"{self.size} (pages checked: {', '.join(self.pages)}):\n\n" + "\n\n".join(self.found)
        )


def _target(node: dict[str, Any]) -> str:
    """A node's selector; in a shadow root or a frame axe gives a list of selectors."""
    parts = [" >> ".join(t) if isinstance(t, list) else str(t) for t in node["target"]]
    return " >> ".join(parts)


def _describe(page_name: str, size: str, v: dict[str, Any]) -> str:
    nodes = v["nodes"]
    lines = [
        f"[{v['impact']}] {v['id']} on {page_name} ({size}): {v['help']}",
        f"    {v['helpUrl']}",
        f"    {len(nodes)} element(s):",
    ]
    for node in nodes[:MAX_NODES]:
        summary = " ".join((node.get("failureSummary") or "").split())
        lines.append(f"      - {_target(node)}")
        if summary:
            lines.append(f"        {summary}")
        html = " ".join((node.get("html") or "").split())
        if html:
            lines.append(f"        html: {html[:160]}")
    if len(nodes) > MAX_NODES:
        lines.append(f"      ... and {len(nodes) - MAX_NODES} more")
    return "\n".join(lines)


# --- pages --------------------------------------------------------------------------------


def _sized_page(browser: Any, size: dict[str, int]) -> Any:
    """A fresh context at ``size``: conftest's watched page (script errors fail the
    test, except those let through by ``_expected``)."""
    return watched_page(browser, size)


@contextmanager
def _expected(page: Any, status: int) -> Iterator[None]:
    """Chromium logs "Failed to load resource: ... status of N" for a response of status
    N (a 400 page, a refused join, the sign-in form's 401): those are let through."""
    before = len(page.errors)
    yield
    page.errors[before:] = [e for e in page.errors[before:] if f"status of {status}" not in e]


def _stub_platforms(page: Any) -> None:
    """MTurk's externalSubmit answers with a stub page (the network is closed)."""
    page.route(
        "https://workersandbox.mturk.com/**",
        lambda route: route.fulfill(
            status=200, content_type="text/html", body="<p id='mturk'>received</p>"
        ),
    )


def _survey_ready(page: Any) -> None:
    """The survey once its one-second pause is over (the form no longer inert)."""
    page.wait_for_selector("#screen-survey:not([hidden])")
    page.wait_for_function("() => !document.querySelector('#survey-form').inert")
    # and once its fade-in (opacity 0.5 to 1 over 0.3 s) is over: what the worker reads
    page.wait_for_function(
        "() => getComputedStyle(document.querySelector('#survey-form')).opacity === '1'"
    )


def _recovery_code(server: dict[str, Any], worker: str, assignment: str) -> str:
    """``assistlab admin recovery-code`` for the attempt, as a researcher runs it."""
    out = subprocess.run(
        [
            sys.executable, "-m", "server.cli", "admin", "recovery-code",
            "--database-url", f"sqlite:///{server['db']}",
            "--worker", worker, "--assignment", assignment,
        ],
        capture_output=True, text=True, check=True, timeout=60,
    )  # fmt: skip
    return out.stdout.strip()


def _a_submitted_bot(url: str, run_id: str) -> str:
    """A bot (platform ``bot``: not MTurk, so its done page shows the completion code)
    plays the whole study and submits; its worker id. In a thread of its own, because
    Playwright's sync API keeps an event loop running in this one."""
    out: list[dict[str, Any]] = []
    player = threading.Thread(
        target=lambda: out.append(
            run_bots(url, 1, "boltzmann", seed=1, platform="bot", run_id=run_id)
        ),
        daemon=True,
    )
    player.start()
    player.join(timeout=60)
    assert out, "the bot did not finish in 60 s"
    assert out[0]["completed"] == 1, out[0]
    return f"bot-{run_id}-0"


@pytest.mark.parametrize("size", SIZES)
def test_the_participant_s_pages_have_no_serious_violations(
    browser: Any, server: dict[str, Any], size: dict[str, int]
) -> None:
    tag = f"{size['width']}x{size['height']}"
    submitted_worker = _a_submitted_bot(server["url"], f"a11y{size['width']}")
    worker = f"W-a11y-{tag}"
    with _sized_page(browser, size) as page:
        audit = Audit(page, size)
        _stub_platforms(page)

        page.goto(
            f"{server['url']}/?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE&hitId=H1"
            f"&turkSubmitTo={SANDBOX}"
        )
        page.wait_for_selector("#screen-instructions:not([hidden])")
        page.wait_for_selector("#preview-notice:not([hidden])")
        audit.check("instructions (MTurk preview)")

        page.goto(_mturk_url(server, worker, f"A-a11y-{tag}"))
        page.wait_for_selector("#screen-consent:not([hidden])")
        audit.check("consent")
        page.check("#consent-check")
        page.click("#consent-button")
        page.wait_for_selector("#screen-instructions:not([hidden])")
        audit.check("instructions")
        page.click("#start-button")
        page.wait_for_selector("#screen-game:not([hidden])")
        assert _play_trial(page, go_on=False) == "break"  # the practice's end screen
        audit.check("game (a trial's end screen)")
        assert _play_trial(page) == "next"
        assert _play_trial(page, keys=1) == "paused"  # one key into the scored trial
        page.wait_for_function(READY_OR_SURVEY)
        audit.check("game (a trial playing)")
        assert _play_trial(page, go_on=False) == "break"
        audit.check("game (the last trial's end screen)")
        assert _play_trial(page) == "survey"
        _survey_ready(page)
        audit.check("survey")
        _answer_the_survey(page)
        page.wait_for_selector("#mturk")  # the form went to (the stub of) MTurk

        # the same link again: the work is saved, a button sends it to MTurk again
        page.goto(_mturk_url(server, worker, f"A-a11y-{tag}"))
        page.wait_for_selector("#screen-done:not([hidden])")
        page.wait_for_selector("#done-button:not([hidden])")
        audit.check("done (MTurk, send again)")

        # the same worker on another assignment: refused, in plain words
        with _expected(page, 403):
            page.goto(_mturk_url(server, worker, f"A-a11y-{tag}-2"))
            page.wait_for_selector("#screen-message:not([hidden])")
        assert page.inner_text("#message-title") == "You cannot take part in this study"
        audit.check("message (repeat worker)")

        # a link without its assignmentId: the 400 page
        with _expected(page, 400):
            response = page.goto(f"{server['url']}/?workerId={worker}&hitId=H1")
            assert response.status == 400
        audit.check("400 (link missing its ids)")

        # a participant who has submitted (a bot played the study) opens the link in this
        # browser, which never held the attempt's resume key: asked for a recovery code
        done = submitted_worker
        with _expected(page, 409):
            page.goto(f"{server['url']}/?workerId={done}&assignmentId={done}-A")
            page.wait_for_selector("#screen-recovery:not([hidden])")
        audit.check("recovery (started in another browser)")
        with _expected(page, 409):  # a wrong code: said so, and the form stays
            page.fill("#recovery-code", "x" * 43)
            page.click("#recovery-form button")
            page.wait_for_function("() => document.querySelector('#recovery-error').textContent")
        assert "does not fit" in page.inner_text("#recovery-error")
        # the researcher's code moves the attempt here: the done page with the
        # participant's own completion code (a local link's; Prolific's is the study's)
        page.fill("#recovery-code", _recovery_code(server, done, f"{done}-A"))
        page.click("#recovery-form button")
        page.wait_for_selector("#screen-done:not([hidden])")
        page.wait_for_selector("#done-code-line:not([hidden])")
        assert re.fullmatch(r"[2-9A-HJKMNP-Z]{12}", page.inner_text("#done-code"))
        audit.check("done (completion code)")

        audit.assert_clean()


# --- the researcher's console -------------------------------------------------------------


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """test_console's study with two researcher accounts (one of scope read, whose
    pages carry a "read only" badge), three bots' episodes and a learned version after
    them (so that every page has rows, charts and a replay to show)."""
    tmp = tmp_path_factory.mktemp("a11y-console")
    (tmp / "study.toml").write_text(CONSOLE_STUDY)
    db = tmp / "console.db"
    url = f"sqlite:///{db}"
    settings = {
        "ASSISTLAB_MIN_KEY_INTERVAL_MS": "0",
        "ASSISTLAB_MAX_FRAMES_PER_SECOND": "1000",
        "ASSISTLAB_ENV": "test",
        "ASSISTLAB_TRAINER": "off",
    }
    with local_server(tmp / "study.toml", url, tmp / "server.log", settings=settings) as base:
        engine = make_engine(url)
        try:
            with session_factory(engine).begin() as s:
                create_user(s, USER, PASSWORD)
                create_user(s, READER, PASSWORD, scope="read")
        finally:
            engine.dispose()
        _bots(base, 3, seed=1)
        _add_learned_version(url, 1, 1)
        _add_payments(url)
        yield {"url": base, "db": db}


def _a_replay(db: Path) -> tuple[str, int | None]:
    """A scored episode that reached its goal, with switches if one has any, and the
    step (1-based, as the replay counts) that shows its first switch."""
    with sqlite3.connect(db) as conn:
        row = conn.execute(
            "SELECT id FROM episode WHERE NOT practice AND outcome = 'reached'"
            " ORDER BY n_switches DESC, n_steps DESC LIMIT 1"
        ).fetchone()
        assert row is not None
        first = conn.execute(
            "SELECT min(seq) FROM step WHERE episode_id = ? AND action = 1", (row[0],)
        ).fetchone()[0]
    return str(row[0]), None if first is None else int(first) + 1


def _sign_in(page: Any, base: str, user: str, password: str, audit: Audit | None) -> None:
    """The sign-in form (401 for an anonymous request), checked with ``audit``; a wrong
    password first (the form again with its error), then the right one."""
    with _expected(page, 401):
        response = page.goto(base + "/admin")
        assert response.status == 401
        page.wait_for_selector("#login-form")
        if audit:
            audit.check("console sign-in")
            page.fill("#username", user)
            page.fill("#password", "not the password")
            page.click("#sign-in")
            page.wait_for_selector("#login-error")
            audit.check("console sign-in (wrong password)")
    page.fill("#username", user)
    page.fill("#password", password)
    page.click("#sign-in")
    page.wait_for_selector("#signed-in-user")
    assert page.inner_text("#signed-in-user") == user


def _live_loaded(page: Any) -> None:
    page.wait_for_function(
        "() => Number(document.querySelector('#live-tiles').dataset.refreshes) >= 1"
    )


@pytest.mark.parametrize("size", SIZES)
def test_the_console_s_pages_have_no_serious_violations(
    browser: Any, console: dict[str, Any], size: dict[str, int]
) -> None:
    base = console["url"]
    with _sized_page(browser, size) as page:
        audit = Audit(page, size)
        _sign_in(page, base, USER, PASSWORD, audit)
        _live_loaded(page)
        audit.check("console live")

        links = page.eval_on_selector_all("nav a", "as => as.map(a => a.getAttribute('href'))")
        assert links == [
            "/admin",
            "/admin/participants",
            "/admin/episodes",
            "/admin/models",
            "/admin/curves",
            "/admin/payments",
        ], links  # a new page in the nav bar: check it below too

        for path in ("participants", "episodes"):
            page.goto(f"{base}/admin/{path}")
            page.wait_for_function("() => document.querySelector('#list').dataset.loaded === '1'")
            assert page.locator("#list tbody tr").count() >= 1
            audit.check(f"console {path}")

        episode, switch_step = _a_replay(console["db"])
        page.goto(f"{base}/admin/episodes/{episode}")
        page.wait_for_function("() => document.querySelector('#replay').dataset.ready === '1'")
        audit.check("console replay (start)")
        # a step that switched (or step 1): its key, choice, Q-values and belief shown
        step = switch_step or 1
        page.eval_on_selector(
            "#slider",
            "(e, n) => { e.value = String(n); e.dispatchEvent(new Event('input')); }",
            step,
        )
        page.wait_for_function(
            "n => document.querySelector('#replay').dataset.step === String(n)"
            " && document.querySelector('#replay').dataset.animating === '0'",
            arg=step,
        )
        if switch_step is not None:
            assert page.eval_on_selector("#replay", "e => e.dataset.choice") == "switch"
        audit.check(f"console replay (step {step}{', a switch' if switch_step else ''})")

        page.goto(f"{base}/admin/models")
        page.wait_for_function(
            "() => Number(document.querySelector('#versions').dataset.count) >= 2"
        )
        audit.check("console models")

        page.goto(f"{base}/admin/curves")
        page.wait_for_function("() => document.body.dataset.loaded === '1'")
        audit.check("console learning curves")

        page.goto(f"{base}/admin/payments")
        page.wait_for_function("() => document.querySelector('#payments').dataset.loaded === '1'")
        assert page.locator("#payments tbody tr").count() == 3
        audit.check("console payments")

        # an account of scope read: its bar carries a "read only" badge
        page.click("#sign-out")
        page.wait_for_selector("#login-form")
        _sign_in(page, base, READER, PASSWORD, None)
        _live_loaded(page)
        audit.check("console live (read-only account)")

        audit.assert_clean()


def test_the_controls_check_and_the_idle_prompt_have_no_serious_violations(
    browser: Any, attentive: dict[str, Any]
) -> None:
    size = {"width": 1024, "height": 640}
    with _sized_page(browser, size) as page:
        audit = Audit(page, size)
        page.goto(_mturk_url(attentive, "W-a11y-check", "A-a11y-check"))
        page.wait_for_selector("#screen-consent:not([hidden])")
        page.check("#consent-check")
        page.click("#consent-button")
        page.wait_for_selector("#screen-instructions:not([hidden])")
        page.click("#start-button")
        page.wait_for_selector("#screen-check:not([hidden])")
        audit.check("controls check")
        page.check("#check-form input[name='lying'][value='1']")
        page.click("#check-submit")
        page.wait_for_selector("#check-form fieldset.wrong")
        audit.check("controls check (a wrong try)")
        for question, choice in {"lying": 0, "space": 1, "slow": 1}.items():
            page.check(f"#check-form input[name='{question}'][value='{choice}']")
        page.click("#check-submit")
        page.wait_for_function(READY_OR_SURVEY)
        page.wait_for_selector("#idle-prompt:not([hidden])", timeout=5000)
        audit.check("game (are you still there?)")
        audit.assert_clean()
