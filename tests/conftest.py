"""Shared test configuration.

PostgreSQL tests read their server's URL from ``ASSISTLAB_TEST_POSTGRES_URL`` and browser
tests need Debian's Chromium and Playwright's package; without them they skip, so a
laptop without either still runs the rest. CI sets ``ASSISTLAB_REQUIRE_POSTGRES=1`` and
``ASSISTLAB_REQUIRE_BROWSER=1``: then a skipped test of that marker is a failure, and so
is a run in which no test of that marker passed.

Under pytest-xdist (``.ci/run`` runs ``pytest -n``, docs/testing.md) each worker gets a
PostgreSQL server database of its own, ``<database>_gw0``, ``<database>_gw1``...,
derived from ``ASSISTLAB_TEST_POSTGRES_URL``; the per-test databases are made through
it. Skips count as failures where the test ran (the worker's report says so), and the
"no test of that marker passed" check counts the reports in the process that receives
them all: the xdist controller, or pytest itself in a serial run.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator

import pytest

from server.db import fresh_postgres_database
from tests.helpers.databases import drop_templates, worker_database_url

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


def pytest_configure(config: pytest.Config) -> None:
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    server_url = os.environ.get(POSTGRES_ENV)
    if worker and server_url:
        # the whole process's (ServerProcess and the fault tests read it there too)
        os.environ[POSTGRES_ENV] = worker_database_url(server_url, worker)


# Work units for ``pytest -n ... --dist loadgroup`` (.ci/run). A test is a unit of its
# own unless it shares something heavy: the fault tests are one group (each plays six
# bots against a real server flat out; two at once on two cores would starve each other
# of the timing they check), and a module whose tests share a module-scoped fixture (a
# browser and its server, a fitted model) is one group, so the fixture is made once and
# the module's tests run in their order.
# Groups of known weight go first, heaviest first: a long group that started last
# would run alone at the end while the other workers sit idle.
FAULTS_GROUP = "faults"
_HEAVY_FIRST = (FAULTS_GROUP, "tests/browser/")
_SHARED_SCOPES = ("module", "package", "class")


def _module_groups(items: list[pytest.Item]) -> dict[str, str]:
    """Each grouped test's group: "faults" for tests/faults, the module's path for every
    test of a module in which any test takes a module-scoped fixture (the whole module,
    in its order: a module may also check at its end what its earlier tests left)."""
    shared: set[str] = set()
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d and d[-1].scope in _SHARED_SCOPES for d in defs):
            shared.add(item.nodeid.split("::", 1)[0])
    groups: dict[str, str] = {}
    for item in items:
        path = item.nodeid.split("::", 1)[0]
        if path.startswith("tests/faults/"):
            groups[item.nodeid] = FAULTS_GROUP
        elif path in shared:
            groups[item.nodeid] = path
    return groups


def _rank(item: pytest.Item, group: str | None) -> int:
    if group is not None:
        for i, prefix in enumerate(_HEAVY_FIRST):
            if group.startswith(prefix):
                return i
        return len(_HEAVY_FIRST)
    return len(_HEAVY_FIRST) + (1 if item.get_closest_marker("slow") else 2)


def _unique_node_ids(items: list[pytest.Item]) -> None:
    """Give each test an id of its own. schemathesis names every operation's test
    ``test_x[GET /path]`` but gives them all the node id ``...::test_x``; xdist's
    loadgroup schedules by node id, so it would run one of them and drop the rest."""
    seen: dict[str, int] = {}
    for item in items:
        seen[item.nodeid] = seen.get(item.nodeid, 0) + 1
    for item in items:
        if seen[item.nodeid] > 1 and item.parent is not None:
            # pytest's NodeId (pytest 9): path, names and [params], parsed from the text
            item._id = type(item._id).parse(f"{item.parent.nodeid}::{item.name}")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    _unique_node_ids(items)
    if not hasattr(config, "workerinput"):
        return  # a serial run keeps pytest's order
    groups = _module_groups(items)
    rank: dict[str, int] = {}
    for item in items:
        group = groups.get(item.nodeid)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
        rank[item.nodeid] = _rank(item, group)
    # stable: within a rank, the collection order (every worker computes the same)
    items.sort(key=lambda item: rank[item.nodeid])


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):  # type: ignore[no-untyped-def]
    outcome = yield
    report = outcome.get_result()
    required = [marker for marker in _REQUIRE if item.get_closest_marker(marker) is not None]
    # an attribute of the report travels with it from an xdist worker to the controller
    report.required_markers = required
    for marker in required:
        env = _REQUIRE[marker]
        if report.skipped and os.environ.get(env) == "1":
            report.outcome = "failed"
            report.longrepr = f"{env}=1 but this {marker} test was skipped: {report.longrepr}"


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.when == "call" and report.passed:
        for marker in getattr(report, "required_markers", ()):
            _ran[marker] = _ran.get(marker, 0) + 1


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if hasattr(session.config, "workerinput"):
        return  # an xdist worker: the controller has every report and decides
    for marker, env in _REQUIRE.items():
        if os.environ.get(env) == "1" and _ran.get(marker, 0) == 0 and exitstatus == 0:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED
            print(f"\n{env}=1 but no {marker} test passed")


@pytest.fixture(scope="session", autouse=True)
def _database_templates() -> Iterator[None]:
    """Drop the migrated templates (tests/helpers/databases.py) this process made."""
    yield
    drop_templates()


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """A fresh, empty PostgreSQL database on ``ASSISTLAB_TEST_POSTGRES_URL``'s server
    (whose user may create databases); dropped after the test. Skips without it."""
    server_url = os.environ.get(POSTGRES_ENV)
    if not server_url:
        pytest.skip(f"{POSTGRES_ENV} is not set (e.g. postgresql://postgres@127.0.0.1:5432/test)")
    with fresh_postgres_database(server_url) as url:
        yield url
