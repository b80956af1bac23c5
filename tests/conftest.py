"""Shared test configuration.

PostgreSQL tests read their server's URL from ``ASSISTLAB_TEST_POSTGRES_URL`` and browser
tests need Debian's Chromium and Playwright's package; without them they skip, so a
laptop without either still runs the rest. CI sets ``ASSISTLAB_REQUIRE_POSTGRES=1`` and
``ASSISTLAB_REQUIRE_BROWSER=1``: then a skipped test of that marker is a failure, and so
is a run in which no test of that marker passed.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.db import fresh_postgres_database

POSTGRES_ENV = "ASSISTLAB_TEST_POSTGRES_URL"

_REQUIRE = {"postgres": "ASSISTLAB_REQUIRE_POSTGRES", "browser": "ASSISTLAB_REQUIRE_BROWSER"}
_ran: dict[str, int] = {}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):  # type: ignore[no-untyped-def]
    outcome = yield
    report = outcome.get_result()
    for marker, env in _REQUIRE.items():
        if item.get_closest_marker(marker) is None:
            continue
        if report.when == "call" and report.passed:
            _ran[marker] = _ran.get(marker, 0) + 1
        if report.skipped and os.environ.get(env) == "1":
            report.outcome = "failed"
            report.longrepr = f"{env}=1 but this {marker} test was skipped: {report.longrepr}"


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    for marker, env in _REQUIRE.items():
        if os.environ.get(env) == "1" and _ran.get(marker, 0) == 0 and exitstatus == 0:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED
            print(f"\n{env}=1 but no {marker} test passed")


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """A fresh, empty PostgreSQL database on ``ASSISTLAB_TEST_POSTGRES_URL``'s server
    (whose user may create databases); dropped after the test. Skips without it."""
    server_url = os.environ.get(POSTGRES_ENV)
    if not server_url:
        pytest.skip(f"{POSTGRES_ENV} is not set (e.g. postgresql://postgres@127.0.0.1:5432/test)")
    with fresh_postgres_database(server_url) as url:
        yield url


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """An empty database on each backend: an SQLite file, and a fresh PostgreSQL
    database (``postgres_url``: marked ``postgres``, skipped without the server)."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'assistlab.db'}"
    url: str = request.getfixturevalue("postgres_url")
    return url
