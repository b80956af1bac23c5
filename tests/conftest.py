"""Shared test configuration.

PostgreSQL tests read their server's URL from ``ASSISTLAB_TEST_POSTGRES_URL`` and browser
tests need Debian's Chromium and Playwright's package; without them they skip, so a
laptop without either still runs the rest. CI sets ``ASSISTLAB_REQUIRE_POSTGRES=1`` and
``ASSISTLAB_REQUIRE_BROWSER=1``: then a skipped test of that marker is a failure, and so
is a run in which no test of that marker passed.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator

import pytest

from server.db import fresh_postgres_database

POSTGRES_ENV = "ASSISTLAB_TEST_POSTGRES_URL"
# A test that waits for ever (a frame that never comes: Starlette's TestClient socket
# has no timeout) must end the run, not hang CI for its 90 minutes. pytest's
# faulthandler_timeout (pyproject.toml) prints every thread's stack after that long;
# a few seconds later this ends the process. No test comes near it.
HANG_SECONDS = 600.0

_REQUIRE = {"postgres": "ASSISTLAB_REQUIRE_POSTGRES", "browser": "ASSISTLAB_REQUIRE_BROWSER"}
_ran: dict[str, int] = {}


@pytest.fixture(autouse=True)
def _hang_guard(request: pytest.FixtureRequest) -> Iterator[None]:
    seconds = float(request.config.getini("faulthandler_timeout") or HANG_SECONDS) + 5.0
    timer = threading.Timer(seconds, _end_hung_run, args=(request.node.nodeid, seconds))
    timer.daemon = True
    timer.start()
    yield
    timer.cancel()


def _end_hung_run(test: str, seconds: float) -> None:
    os.write(2, f"\n{test} still running after {seconds:.0f} s: ending the run\n".encode())
    os._exit(3)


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
