"""The researcher's console in real browsers: sign in, watch bots play live, replay an
episode with the keyboard, and read the learning curves (issue 7).

One ``assistlab serve`` for the module on an SQLite file with a small study (map
``open``, conditions ``direct`` and ``learned``, the trainer off). Headless bots play it
in three batches; between them the test stores accepted ``learned`` model versions
(``dagger_round`` 1, then 2) straight into the database, as the trainer would, so that
the episodes fall in three rounds (0: the prior, 1, 2). Screenshots of every page go to
``ASSISTLAB_CONSOLE_SHOTS`` (default: the test's temporary directory) as
``console-*.png``.

Chromium runs every page; Firefox ESR (over tests/browser/_bidi.py) signs in, watches
the live page and steps through a replay.
"""

from __future__ import annotations

import os
import re
import sqlite3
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
from server.requester.ledger import request_token
from server.study.models.base import utcnow
from server.study.models.payment import Payment
from server.study.models.study import Participant
from server.study.models.training import ModelVersion
from tests.browser._bidi import Tab
from tests.browser.test_firefox import firefox, tab  # noqa: F401  (fixtures)

pytestmark = pytest.mark.browser

STUDY = """
id = "console-test"
name = "Console test study"
maps = ["open"]
conditions = ["direct", "learned"]
trials_per_participant = 2
practice_trials = 1

[training]
enabled = false
include_bots = true  # the curves page counts the bots by default, as a rehearsal would
"""
USER, PASSWORD = "ada", "a long console password"


def _shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    where = os.environ.get("ASSISTLAB_CONSOLE_SHOTS")
    path = Path(where) if where else tmp_path_factory.mktemp("console-shots")
    path.mkdir(parents=True, exist_ok=True)
    return path


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _shots(tmp_path_factory)


def _add_learned_version(url: str, version: int, dagger_round: int) -> None:
    """An accepted learned version as the trainer stores one (theta nonzero, so the
    learned condition's assistant really differs from the prior's)."""
    engine = make_engine(url)
    try:
        with session_factory(engine).begin() as s:
            base = s.get(ModelVersion, ("console-test", 0))
            assert base is not None
            n = len(base.features)
            s.add(
                ModelVersion(
                    study_id="console-test",
                    version=version,
                    kind="learned",
                    features=list(base.features),
                    memory=base.memory,
                    theta=[0.3 * ((i % 3) - 1) * version for i in range(n)],
                    lambda_=1e-3,
                    prior=dict(base.prior),
                    n_steps=200 * version,
                    heldout_nll=1.0 - 0.1 * version,
                    note="stored by tests/browser/test_console.py",
                    status="accepted",
                    reason=f"held-out NLL {1.0 - 0.1 * version:.3f} <= active {1.05:.3f}",
                    parent_version=version - 1,
                    dagger_round=dagger_round,
                    n_episodes=10 * version,
                    train_nll=0.9 - 0.1 * version,
                    heldout_nll_active=1.05 - 0.05 * version,
                    heldout_steps=80,
                    fit_seconds=1.5,
                    code_version="test",
                    activated_at=utcnow(),
                )
            )
    finally:
        engine.dispose()


def _add_payments(url: str, study_id: str = "console-test") -> list[int]:
    """Ledger rows for the first three participants, as the requester commands leave
    them: one bonus paid on Prolific, one sent and never confirmed (uncertain), one
    pending in MTurk's sandbox after a refusal."""
    engine = make_engine(url)
    now = utcnow()
    kinds: list[dict[str, Any]] = [
        {
            "platform": "prolific",
            "environment": "live",
            "status": "paid",
            "attempts": 1,
            "sent_at": now,
            "paid_at": now,
            "external_id": "6571f0c2bb1e4d0a9f3e2d11",
        },
        {
            "platform": "prolific",
            "environment": "live",
            "status": "pending",
            "attempts": 1,
            "sent_at": now,
            "external_id": "6571f0c2bb1e4d0a9f3e2d12",
            "error": "no answer from Prolific (POST .../pay/): ReadTimeout",
        },
        {
            "platform": "mturk",
            "environment": "sandbox",
            "status": "pending",
            "attempts": 1,
            "error": "MTurk refused SendBonus: insufficient funds",
        },
    ]
    try:
        with session_factory(engine).begin() as s:
            people = (
                s.query(Participant)
                .filter_by(study_id=study_id)
                .order_by(Participant.created_at)
                .limit(len(kinds))
                .all()
            )
            rows = []
            for i, (p, kind) in enumerate(zip(people, kinds, strict=False)):
                row = Payment(
                    study_id=study_id,
                    participant_id=p.id,
                    kind="bonus",
                    worker_id=p.worker_id,
                    assignment_id=p.assignment_id,
                    amount_cents=85 + 15 * i,
                    fee_cents=28 + 5 * i,
                    token=request_token(study_id, p.id, "bonus", kind["environment"]),
                    reason="A bonus for efficient play in the robot game.",
                    rule={"bonus_usd": (85 + 15 * i) / 100},
                    **kind,
                )
                s.add(row)
                rows.append(row)
            s.flush()
            return [r.id for r in rows]
    finally:
        engine.dispose()


def _bots(url: str, n: int, seed: int, think_ms: float = 0.0) -> dict[str, Any]:
    """``n`` bots play the whole study; in a thread of their own, because Playwright's
    sync API keeps an event loop running in this one."""
    out: list[dict[str, Any]] = []
    player = threading.Thread(
        target=lambda: out.append(
            run_bots(
                url, n, "boltzmann", concurrency=n, seed=seed, think_ms=think_ms, platform="bot"
            )
        ),
        daemon=True,
    )
    player.start()
    player.join(timeout=180)
    assert out, "the bots did not finish in 180 s"
    summary = out[0]
    assert summary["errors"] == 0, summary["error_samples"]
    assert summary["completed"] == n, summary
    return summary


@pytest.fixture(scope="module")
def console_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The server, a researcher account, and episodes of rounds 0, 1 and 2."""
    tmp = tmp_path_factory.mktemp("console")
    (tmp / "study.toml").write_text(STUDY)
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
        finally:
            engine.dispose()
        _bots(base, 4, seed=1)  # round 0: the prior
        _add_learned_version(url, 1, 1)
        _bots(base, 4, seed=2)  # round 1
        _add_learned_version(url, 2, 2)
        _bots(base, 4, seed=3)  # round 2
        yield {"url": base, "db": db, "database_url": url, "log": tmp / "server.log"}


@contextmanager
def _expected_401(page: Any) -> Iterator[None]:
    """Chromium logs "Failed to load resource: ... 401" for a page served with 401 (the
    sign-in form of an anonymous request, a wrong password); the ``page`` fixture fails
    a test on console errors, so the ones logged inside this block are let through."""
    errors = getattr(page, "errors", None)  # a BiDi tab's is a method: Firefox logs none
    before = len(errors) if isinstance(errors, list) else 0
    yield
    if isinstance(errors, list):
        errors[before:] = [e for e in errors[before:] if "status of 401" not in e]


def _sign_in(page: Any, server: dict[str, Any], path: str = "/admin") -> None:
    """Open ``path`` anonymously (the sign-in form, 401), sign in, land on ``path``."""
    with _expected_401(page):
        page.goto(server["url"] + path)
        page.wait_for_selector("#login-form")
    page.fill("#username", USER)
    page.fill("#password", PASSWORD)
    page.click("#sign-in")
    page.wait_for_selector("#signed-in-user")
    assert page.inner_text("#signed-in-user") == USER


def _episode_with_switches(db: Path) -> tuple[str, int]:
    """A scored learned episode of round 2 in which the assistant switched at least
    once, with its number of steps (the longest such)."""
    with sqlite3.connect(db) as conn:
        row = conn.execute(
            "SELECT id, n_steps FROM episode WHERE condition = 'learned' AND NOT practice"
            " AND outcome = 'reached' AND model_version = 2 AND n_switches > 0"
            " ORDER BY n_steps DESC LIMIT 1"
        ).fetchone()
        if row is None:
            row = conn.execute(
                "SELECT id, n_steps FROM episode WHERE condition = 'learned'"
                " AND outcome = 'reached' ORDER BY n_steps DESC LIMIT 1"
            ).fetchone()
    assert row is not None
    return str(row[0]), int(row[1])


def _replay_state(page: Any) -> dict[str, Any]:
    state: dict[str, Any] = page.evaluate(
        """() => {
          const r = document.querySelector('#replay');
          return {step: Number(r.dataset.step), key: r.dataset.key, choice: r.dataset.choice,
                  belief: document.querySelector('#belief').dataset.values,
                  title: document.querySelector('#step-title').innerText,
                  shownKey: document.querySelector('#step-key').innerText,
                  shownChoice: document.querySelector('#step-choice').innerText,
                  qkeep: document.querySelector('#step-qkeep').innerText};
        }"""
    )
    return state


def test_the_sign_in_page_refuses_a_wrong_password(
    page: Any, console_server: dict[str, Any], shots: Path
) -> None:
    with _expected_401(page):
        response = page.goto(console_server["url"] + "/admin/models")
        assert response.status == 401
        page.fill("#username", USER)
        page.fill("#password", "not the password")
        page.click("#sign-in")
        page.wait_for_selector("#login-error")
    assert page.inner_text("#login-error") == "Wrong username or password."
    assert page.input_value("#username") == USER
    assert page.input_value("#password") == ""
    page.screenshot(path=str(shots / "console-login.png"))
    page.fill("#password", PASSWORD)
    page.click("#sign-in")
    page.wait_for_selector("#signed-in-user")
    assert page.url.endswith("/admin/models")  # back where it was going


def test_the_live_page_shows_bots_playing(
    page: Any, console_server: dict[str, Any], shots: Path
) -> None:
    _sign_in(page, console_server)
    page.wait_for_function(
        "() => Number(document.querySelector('#live-tiles').dataset.refreshes) >= 1"
    )
    ended_before = int(page.inner_text("#tile-ended"))
    assert ended_before >= 12 * 3  # 12 bots x 3 episodes each
    assert page.inner_text("#tile-learned") == "v2"
    assert "nobody is playing" in page.inner_text("#playing").lower()

    done: list[dict[str, Any]] = []
    players = threading.Thread(
        target=lambda: done.append(_bots(console_server["url"], 3, seed=9, think_ms=250)),
        daemon=True,
    )
    players.start()
    try:
        page.wait_for_function(
            "() => Number(document.querySelector('#playing').dataset.count) >= 1", timeout=20_000
        )
        # A later refresh shows someone further on: the page follows them. Any
        # participant, compared refresh to refresh by (trial, keys): following one
        # chosen row raced its episode's end (keys restart at 0) and its last trial (the
        # row goes), and timed out under load. The row must show a stored key: one seen
        # just after its trial moved on has none yet (0 keys, "no key yet").
        cells = page.wait_for_function(
            """() => {
              const seen = (window.__seen = window.__seen || {});
              const tiles = document.querySelector('#live-tiles').dataset.refreshes;
              let found = null;
              for (const row of document.querySelectorAll('#playing tbody tr')) {
                const cells = [...row.querySelectorAll('td')].map(td => td.innerText);
                const who = row.dataset.participant;
                const now = [parseInt(cells[2]), Number(cells[4]), tiles];
                const then = seen[who];
                if (then && then[2] !== tiles && now[1] > 0 &&
                    (now[0] > then[0] || (now[0] === then[0] && now[1] > then[1]))) {
                  found = cells;
                }
                seen[who] = now;
              }
              return found;
            }""",
            timeout=30_000,
            polling=200,
        ).json_value()
        assert cells[1] in ("direct", "learned")
        assert re.fullmatch(r"[123] / 3( practice)?", cells[2].strip()), cells[2]
        assert cells[3] == "open"
        assert cells[5].endswith("ago") or cells[5] == "just now", cells[5]
        assert float(page.inner_text("#tile-keys")) > 0
        assert int(page.inner_text("#tile-running")) >= 1
        page.screenshot(path=str(shots / "console-live.png"), full_page=True)
    finally:
        players.join(timeout=120)
    assert done, "the live bots did not finish"
    page.wait_for_function(
        "n => Number(document.querySelector('#tile-ended').innerText) >= n + 9",
        arg=ended_before,
        timeout=10_000,
    )


def test_the_fit_button_queues_a_manual_run(page: Any, console_server: dict[str, Any]) -> None:
    _sign_in(page, console_server)
    page.click("#fit-now")
    page.wait_for_function("() => document.querySelector('#fit-result').dataset.run")
    run = int(page.eval_on_selector("#fit-result", "e => e.dataset.run"))
    assert "requested" in page.inner_text("#fit-result")
    with sqlite3.connect(console_server["db"]) as conn:
        row = conn.execute(
            "SELECT trigger, status, requested_by FROM trainer_run WHERE id = ?", (run,)
        ).fetchone()
    assert row == ("manual", "requested", f"user:{USER}")


def test_participants_and_episodes_pages_filter_and_link(
    page: Any, console_server: dict[str, Any], shots: Path
) -> None:
    _sign_in(page, console_server, "/admin/participants")
    page.wait_for_function("() => document.querySelector('#list').dataset.loaded === '1'")
    with sqlite3.connect(console_server["db"]) as conn:
        total = conn.execute("SELECT count(*) FROM participant").fetchone()[0]
        learned = conn.execute(
            "SELECT count(*) FROM participant WHERE condition = 'learned'"
        ).fetchone()[0]
    assert int(page.eval_on_selector("#list", "e => e.dataset.total")) == total
    assert page.locator("#list tbody tr").count() == total
    page.screenshot(path=str(shots / "console-participants.png"), full_page=True)
    page.fill("input[name='condition']", "learned")
    page.click("#filters button[type='submit']")
    page.wait_for_function(
        "n => document.querySelector('#list').dataset.total === String(n)", arg=learned
    )
    assert "condition=learned" in page.url
    assert page.locator("#list tbody tr").count() == learned

    page.locator("#list tbody tr").first.locator("td").first.locator("a").click()
    page.wait_for_url("**/admin/episodes?participant=*")
    page.wait_for_function("() => document.querySelector('#list').dataset.loaded === '1'")
    assert int(page.eval_on_selector("#list", "e => e.dataset.total")) == 3  # 1 + 2 trials
    page.screenshot(path=str(shots / "console-episodes.png"), full_page=True)
    page.locator("a.replay-link").first.click()
    page.wait_for_url("**/admin/episodes/*")
    page.wait_for_function("() => document.querySelector('#replay').dataset.ready === '1'")


def test_a_replay_steps_with_the_keys(
    page: Any, console_server: dict[str, Any], shots: Path
) -> None:
    episode, n_steps = _episode_with_switches(console_server["db"])
    assert n_steps >= 3
    _sign_in(page, console_server, f"/admin/episodes/{episode}")
    page.wait_for_function("() => document.querySelector('#replay').dataset.ready === '1'")
    start = _replay_state(page)
    assert start["step"] == 0
    assert start["title"] == f"Start (step 0 of {n_steps})"
    with sqlite3.connect(console_server["db"]) as conn:
        steps = conn.execute(
            "SELECT key, action, belief, q_keep FROM step WHERE episode_id = ? ORDER BY seq",
            (episode,),
        ).fetchall()
    assert len(steps) == n_steps
    keys = ["left", "right", "up", "down", "rotate"]

    page.keyboard.press("ArrowRight")
    one = _replay_state(page)
    assert one["step"] == 1
    assert one["title"] == f"Step 1 of {n_steps}"
    assert one["key"] == keys[steps[0][0]]
    assert one["choice"] == ("switch" if steps[0][1] == 1 else "keep")
    assert one["belief"] != start["belief"]  # the uniform start vs the stored belief

    page.keyboard.press("End")
    last = _replay_state(page)
    assert last["step"] == n_steps
    assert last["key"] == keys[steps[-1][0]]
    page.keyboard.press("ArrowLeft")
    assert _replay_state(page)["step"] == n_steps - 1
    page.keyboard.press("Home")
    assert _replay_state(page)["step"] == 0

    # every step's choice and belief as stored
    seen_switch = False
    for i, (_key, action, _belief, q_keep) in enumerate(steps, start=1):
        page.keyboard.press("ArrowRight")
        s = _replay_state(page)
        assert s["step"] == i
        assert s["choice"] == ("switch" if action == 1 else "keep")
        assert s["shownChoice"].startswith("switch to" if action == 1 else "keep")
        if q_keep is None:
            assert "not compared" in s["qkeep"]
        else:
            assert abs(float(s["qkeep"]) - q_keep) < 1e-3
        if action == 1 and not seen_switch:
            seen_switch = True
            page.wait_for_function(
                "() => document.querySelector('#replay').dataset.animating === '0'"
            )
            page.screenshot(path=str(shots / "console-replay.png"), full_page=True)
    if not seen_switch:
        page.screenshot(path=str(shots / "console-replay.png"), full_page=True)

    # Space plays from the start to the end by itself, fast
    page.select_option("#speed", "8")
    page.keyboard.press("Home")
    page.locator("#board").focus()
    page.keyboard.press("Space")
    assert page.eval_on_selector("#replay", "e => e.dataset.playing") == "1"
    page.wait_for_function(
        "n => document.querySelector('#replay').dataset.step === String(n)"
        " && document.querySelector('#replay').dataset.playing === '0'",
        arg=n_steps,
        timeout=20_000,
    )
    # the slider jumps
    page.eval_on_selector("#slider", "e => { e.value = '2'; e.dispatchEvent(new Event('input')); }")
    assert _replay_state(page)["step"] == 2


def test_the_models_page_marks_the_active_versions(
    page: Any, console_server: dict[str, Any], shots: Path
) -> None:
    _sign_in(page, console_server, "/admin/models")
    page.wait_for_function("() => Number(document.querySelector('#versions').dataset.count) >= 3")
    active = page.locator("#versions tr.active-version")
    kinds = sorted(active.nth(i).get_attribute("data-kind") or "" for i in range(active.count()))
    assert kinds == ["learned", "prior"]
    assert page.locator("#versions tr[data-version='2']").get_attribute("class") == (
        "active-version"
    )
    assert "learned v2" in page.inner_text("#models-active")
    assert page.locator("#runs tbody tr").count() >= 1
    page.screenshot(path=str(shots / "console-models.png"), full_page=True)


def test_the_learning_curves_are_drawn_per_round(
    page: Any, console_server: dict[str, Any], shots: Path
) -> None:
    _sign_in(page, console_server, "/admin/curves")
    page.wait_for_function("() => document.body.dataset.loaded === '1'")
    for chart in ("#chart-cost", "#chart-fights", "#chart-nll"):
        assert page.locator(f"{chart} .uplot canvas").count() == 1, chart
        assert int(page.eval_on_selector(chart, "e => e.dataset.points")) >= 2, chart
    assert int(page.eval_on_selector("#chart-cost", "e => e.dataset.series")) == 2
    rounds = page.evaluate(
        "() => [...document.querySelectorAll('#results tbody tr td:first-child')]"
        ".map(td => td.innerText)"
    )
    assert {"0", "1", "2"} <= set(rounds)
    nll_versions = int(page.eval_on_selector("#chart-nll", "e => e.dataset.points"))
    assert nll_versions >= 2  # v1 and v2 have held-out NLLs
    page.screenshot(path=str(shots / "console-curves.png"), full_page=True)
    # without the bots nothing is left to count (every participant here is a bot)
    page.uncheck("#include-bots")
    page.wait_for_function("() => document.body.dataset.loaded === '1'")
    assert "include_bots=false" in page.url
    assert page.eval_on_selector("#chart-cost", "e => e.dataset.points") == "0"
    assert "No scored episodes yet" in page.inner_text("#chart-cost")
    page.check("#include-bots")
    page.wait_for_function("() => document.body.dataset.loaded === '1'")
    assert int(page.eval_on_selector("#chart-cost", "e => e.dataset.points")) >= 2


def test_sign_out_ends_the_session(page: Any, console_server: dict[str, Any]) -> None:
    _sign_in(page, console_server)
    page.click("#sign-out")
    page.wait_for_selector("#login-form")
    assert page.url.endswith("/admin/login")
    with _expected_401(page):
        response = page.goto(console_server["url"] + "/admin")
        page.wait_for_selector("#login-form")
    assert response.status == 401


# --- Firefox ESR -----------------------------------------------------------------------


def test_firefox_signs_in_watches_live_and_steps_a_replay(
    tab: Tab,  # noqa: F811
    console_server: dict[str, Any],
    shots: Path,
) -> None:
    _sign_in(tab, console_server)
    tab.wait_for_function(
        "() => Number(document.querySelector('#live-tiles').dataset.refreshes) >= 2"
    )
    assert int(tab.inner_text("#tile-ended")) >= 36
    assert tab.inner_text("#tile-learned") == "v2"
    tab.screenshot(shots / "console-firefox-live.png")
    # the list pages load in Firefox too (the tab fixture fails on any script error)
    for path, table in (("participants", "#list"), ("episodes", "#list")):
        tab.goto(f"{console_server['url']}/admin/{path}")
        tab.wait_for_function(f"() => document.querySelector('{table}').dataset.loaded === '1'")
        assert int(tab.eval_on_selector(table, "e => e.dataset.total")) >= 12
    tab.goto(f"{console_server['url']}/admin/models")
    tab.wait_for_function("() => Number(document.querySelector('#versions').dataset.count) >= 3")
    tab.goto(f"{console_server['url']}/admin/curves")
    tab.wait_for_function("() => document.body.dataset.loaded === '1'")
    assert tab.evaluate("() => document.querySelectorAll('.uplot canvas').length") == 3
    tab.screenshot(shots / "console-firefox-curves.png")

    episode, n_steps = _episode_with_switches(console_server["db"])
    tab.goto(f"{console_server['url']}/admin/episodes/{episode}")
    tab.wait_for_function("() => document.querySelector('#replay').dataset.ready === '1'")
    assert _replay_state(tab)["step"] == 0
    tab.keyboard.press("ArrowRight")
    tab.wait_for_function("() => document.querySelector('#replay').dataset.step === '1'")
    one = _replay_state(tab)
    assert one["key"] in ("left", "right", "up", "down", "rotate")
    tab.keyboard.press("ArrowRight")
    tab.wait_for_function("() => document.querySelector('#replay').dataset.step === '2'")
    tab.keyboard.press("ArrowLeft")
    tab.wait_for_function("() => document.querySelector('#replay').dataset.step === '1'")
    tab.screenshot(shots / "console-firefox-replay.png")
    assert tab.eval_on_selector("#board", "e => e.width") > 100
    with sqlite3.connect(console_server["db"]) as conn:
        signed = conn.execute(
            "SELECT count(*) FROM login_attempt WHERE username = ? AND succeeded",
            (USER,),
        ).fetchone()[0]
    assert signed >= 1
    assert n_steps >= 2


def test_the_payments_page_shows_the_ledger_and_its_totals(
    page: Any, console_server: dict[str, Any], shots: Path
) -> None:
    ids = _add_payments(console_server["database_url"])
    _sign_in(page, console_server, "/admin/payments")
    page.wait_for_function("() => document.querySelector('#payments').dataset.loaded === '1'")
    assert page.locator("#payments tbody tr").count() == len(ids) == 3
    assert page.inner_text("#tile-paid") == "$0.85"
    assert page.inner_text("#tile-pending") == "$2.15"
    assert page.inner_text("#tile-uncertain") == "1"
    uncertain = page.locator(f"#payments tr[data-payment='{ids[1]}']")
    assert "uncertain" in uncertain.inner_text()
    assert "ReadTimeout" in uncertain.inner_text()
    assert page.locator("#payment-summary tbody tr").count() == 3
    assert page.get_attribute("nav a[aria-current='page']", "href") == "/admin/payments"
    page.screenshot(path=str(shots / "console-payments.png"), full_page=True)
    page.select_option("#payment-filters select[name=platform]", "mturk")
    page.click("#payment-filters button[type=submit]")
    page.wait_for_function(
        "() => document.querySelector('#payments').dataset.loaded === '1'"
        " && document.querySelector('#payments').dataset.count === '1'"
    )
    assert page.url.endswith("/admin/payments?platform=mturk")
    assert page.inner_text("#tile-paid") == "$0.00"
