"""Every route of the OpenAPI schema, fuzzed by schemathesis: never a 5xx, and only
status codes the schema lists.

The schema is the app's own (``/openapi.json``), whose survey lists the study's real
item ids (server/app.py ``study_openapi``), so generated answers get past the item
check and reach the route's own rules. Each call carries a credential that lets it get
that far: a fresh participant in the status the route wants (consented for the controls
check, started for the idle timeout, completed for the survey and the submit), or a
write-scope admin token, so the cases test the routes, not only the 401.
"""

from __future__ import annotations

import atexit
import itertools
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
import sqlalchemy as sa
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error, status_code_conformance

from server.app import create_app
from server.config import Settings
from server.db import upgrade
from server.study.models.study import Participant

STUDY = """
id = "fuzz"
name = "fuzz"
maps = ["tiny"]
conditions = ["direct", "timeopt"]
trials_per_participant = 1
practice_trials = 0

[attention]
comprehension_tries = 2
idle_prompt_seconds = 30
idle_timeout_minutes = 5
"""
# the status a participant needs for each route to reach its own checks
STATUS_FOR = {
    "/api/comprehension": "consented",
    "/api/abandon": "started",
    "/api/survey": "completed",
    "/api/submit": "completed",
}


def _app(tmp: Path) -> Any:
    url = f"sqlite:///{tmp / 'fuzz.db'}"
    upgrade(url)
    (tmp / "study.toml").write_text(STUDY)
    return create_app(
        Settings(
            env="test",
            database_url=url,
            study_file=tmp / "study.toml",
            join_rate_limit="off",
            trainer="off",
        )
    )


# the schema is read when the module is collected, so the app is made then, on a
# database of its own that goes when the run ends
_TMP = Path(tempfile.mkdtemp(prefix="assistlab-fuzz-"))
atexit.register(shutil.rmtree, _TMP, True)
APP = _app(_TMP)
# the schema the app serves at /openapi.json; the calls go through the module's own
# TestClient, whose lifespan (database, writer) stays up for the whole run
schema = schemathesis.openapi.from_dict(APP.openapi())
_workers = itertools.count()
SEEN: dict[str, set[int]] = {}  # path -> status codes answered, for the check below


@pytest.fixture(scope="module")
def running() -> Iterator[TestClient]:
    """The app's lifespan (database, writer) runs for the whole module."""
    with TestClient(APP) as client:
        yield client


@pytest.fixture(scope="module")
def admin_token(running: TestClient) -> str:
    from server.admin.tokens import create_token

    with APP.state.runtime.db.sessions() as s:
        _, token = create_token(s, "fuzz", "write")
        s.commit()
    return token


def _participant_token(client: TestClient, status: str) -> str:
    n = next(_workers)
    r = client.post(
        "/api/join", json={"platform": "local", "worker_id": f"F{n}", "assignment_id": f"A{n}"}
    )
    assert r.status_code == 201, r.text
    with APP.state.runtime.db.sessions() as s:
        s.execute(
            sa.update(Participant)
            .where(Participant.id == r.json()["participant"])
            .values(status=status)
        )
        s.commit()
    token: str = r.json()["token"]
    return token


@schema.parametrize()
@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
    database=None,  # the same cases on every run and machine
)
def test_no_route_answers_5xx_or_an_undocumented_status(
    case: Any, running: TestClient, admin_token: str
) -> None:
    path = case.path
    headers: dict[str, str] = {}
    if path.startswith("/admin/"):
        headers["Authorization"] = f"Bearer {admin_token}"
    elif path.startswith("/api/") and path != "/api/join":
        token = _participant_token(running, STATUS_FOR.get(path, "allocated"))
        headers["Authorization"] = f"Bearer {token}"
    kwargs = case.as_transport_kwargs(base_url="http://testserver", headers=headers)
    cookies = kwargs.pop("cookies", None) or {}  # httpx wants them on the client
    running.cookies.clear()
    for name, value in cookies.items():
        running.cookies.set(name, str(value))
    if isinstance(kwargs.get("data"), bytes | str):  # raw bytes: httpx's `content`
        kwargs["content"] = kwargs.pop("data")
    response = running.request(**kwargs)
    SEEN.setdefault(f"{case.method} {path}", set()).add(response.status_code)
    assert response.status_code < 500, (case.method, path, response.status_code, response.text)
    case.validate_response(response, checks=[not_a_server_error, status_code_conformance])


def test_the_run_got_past_the_checks() -> None:
    """The cases reached the routes' own work, not only their refusals: with real item
    ids the survey was stored, joins were made, the admin reads answered."""
    assert SEEN, "the schemathesis test did not run first"
    for route in ("POST /api/join", "POST /api/survey", "POST /api/consent", "GET /api/me"):
        assert any(200 <= c < 300 for c in SEEN[route]), (route, SEEN[route])
    assert any(200 <= c < 300 for c in SEEN["GET /admin/api/participants"])
    assert any(c == 422 for c in SEEN["POST /api/survey"])  # and bad answers refused
