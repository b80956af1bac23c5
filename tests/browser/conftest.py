"""Fixtures of the browser tests: a real ``assistlab serve`` and Debian's Chromium.

The tests drive ``/usr/bin/chromium`` (``apt-get install chromium``; another binary via
``ASSISTLAB_CHROMIUM``) with Playwright's Python package (``pip install playwright``;
``playwright install`` is never needed). Without either they skip, saying which is
missing. CI sets ``ASSISTLAB_REQUIRE_BROWSER=1``: then a skipped ``browser`` test is a
failure, and so is a run in which no ``browser`` test passed (tests/conftest.py).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from server.bots.local import local_server

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = os.environ.get("ASSISTLAB_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]

STUDY = """
id = "browser-test"
name = "Browser test study"
maps = ["tiny"]
conditions = ["direct"]
trials_per_participant = 1
practice_trials = 1
completion_code = "BROWSER-OK"
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """``assistlab serve`` on a free port with the small study; yields its URL and db."""
    tmp = tmp_path_factory.mktemp("browser")
    (tmp / "study.toml").write_text(STUDY)
    db = tmp / "b.db"
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_ENV": "test"}
    with local_server(
        tmp / "study.toml", f"sqlite:///{db}", tmp / "server.log", settings=settings
    ) as url:
        yield {"url": url, "db": db, "log": tmp / "server.log"}


ATTENTION = """
[attention]
comprehension_tries = 2
idle_prompt_seconds = 3
idle_timeout_minutes = 0.1
"""


@pytest.fixture(scope="module")
def attentive(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """``assistlab serve`` with the study's attention options on: a controls check
    with two tries, "are you still there?" after 3 s without a key, the end at 6 s."""
    tmp = tmp_path_factory.mktemp("attention")
    (tmp / "study.toml").write_text(STUDY + ATTENTION)
    db = tmp / "a.db"
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_ENV": "test"}
    with local_server(
        tmp / "study.toml", f"sqlite:///{db}", tmp / "server.log", settings=settings
    ) as url:
        yield {"url": url, "db": db, "log": tmp / "server.log"}


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's Chromium under Playwright; skips if the package or the binary is missing."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("Playwright's Python package is missing: pip install playwright")
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} is missing: apt-get install chromium (or set ASSISTLAB_CHROMIUM)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    """A fresh browser context and page; fails the test on any script error."""
    with watched_page(browser, {"width": 1000, "height": 900}) as pg:
        yield pg


@contextmanager
def watched_page(browser: Any, viewport: dict[str, int]) -> Iterator[Any]:
    """A fresh context and page at ``viewport``; any script error, console error or
    warning fails the test (``pg.errors``: a test may take out what it expects)."""
    context = browser.new_context(viewport=viewport)
    pg = context.new_page()
    pg.set_default_timeout(15_000)
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(f"page error: {exc}"))
    pg.on(
        "console",
        lambda msg: (
            errors.append(f"console {msg.type}: {msg.text}")
            if msg.type in ("error", "warning")
            else None
        ),
    )
    pg.errors = errors
    try:
        yield pg
    finally:
        context.close()
    assert not errors, errors
