"""The console's sign-in, sessions and pages over HTTP (TestClient), on SQLite and PostgreSQL.

The rate limit, CSRF checks, sign-out, disabled accounts, expiry and the cookie's flags
are checked against the rows they leave in ``login_attempt`` and ``admin_session``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from datetime import timedelta
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient

from server.admin.console import LOGIN_CSRF_COOKIE
from server.admin.sessions import (
    COOKIE_NAME,
    LOGIN_WINDOW,
    MAX_FAILURES_PER_ADDRESS,
    MAX_FAILURES_PER_USER,
    SESSION_LIFETIME,
)
from server.admin.tokens import hash_secret
from server.admin.users import create_user, disable_user
from server.app import create_app
from server.config import Settings
from server.db import upgrade
from server.study.models.admin import AdminSession, LoginAttempt
from server.study.models.base import utcnow

PASSWORD = "correct horse battery"
BROWSER = {"Accept": "text/html,application/xhtml+xml,*/*;q=0.8"}  # as a browser's page load
PAGES = (
    "/admin",
    "/admin/participants",
    "/admin/episodes",
    "/admin/episodes/some-episode",
    "/admin/models",
    "/admin/curves",
    "/admin/payments",
)


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def app(request: pytest.FixtureRequest, tmp_path: Path) -> FastAPI:
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'console.db'}"
    else:
        url = request.getfixturevalue("postgres_url")
    upgrade(url)
    return create_app(Settings(env="test", database_url=url, trainer="off"))


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app, headers=BROWSER) as c:
        with app.state.runtime.db.sessions.begin() as s:
            create_user(s, "ada", PASSWORD)
            create_user(s, "reader", PASSWORD, scope="read")
        yield c


def _form_token(html: str) -> str:
    match = re.search(r'name="csrf_token" value="([^"]*)"', html)
    assert match is not None, html
    return match.group(1)


def _sign_in(c: TestClient, username: str, password: str, **extra: str) -> Any:
    form = c.get("/admin/login")
    assert form.status_code == 200
    data = {"username": username, "password": password, "csrf_token": _form_token(form.text)}
    return c.post("/admin/login", data={**data, **extra}, follow_redirects=False)


def _set_cookie(response: Any, name: str) -> SimpleCookie:
    for header in response.headers.get_list("set-cookie"):
        if header.startswith(f"{name}="):
            jar: SimpleCookie = SimpleCookie()
            jar.load(header)
            return jar
    raise AssertionError(f"no Set-Cookie {name}: {response.headers.get_list('set-cookie')}")


def _attempts(app: FastAPI) -> list[tuple[str, str, bool]]:
    with app.state.runtime.db.sessions() as s:
        rows = s.execute(
            sa.select(LoginAttempt.username, LoginAttempt.address, LoginAttempt.succeeded).order_by(
                LoginAttempt.id
            )
        ).all()
    return [(u, a, bool(ok)) for u, a, ok in rows]


def _sessions(app: FastAPI) -> list[AdminSession]:
    with app.state.runtime.db.sessions() as s:
        return list(s.scalars(sa.select(AdminSession)).all())


def test_signing_in_opens_a_session_and_the_console(client: TestClient, app: FastAPI) -> None:
    r = _sign_in(client, "ada", PASSWORD, next="/admin/models")
    assert r.status_code == 303
    assert r.headers["location"] == "/admin/models"
    token = client.cookies.get(COOKIE_NAME)
    assert token
    [row] = _sessions(app)
    assert row.token_hash == hash_secret(token) != token  # only the hash is stored
    assert row.expires_at - row.created_at == SESSION_LIFETIME
    page = client.get("/admin")
    assert page.status_code == 200
    assert 'id="signed-in-user"' in page.text
    assert ">ada<" in page.text
    assert f'name="csrf_token" value="{row.csrf_token}"' in page.text  # the sign-out form
    assert f'<meta name="csrf-token" content="{row.csrf_token}">' in page.text
    for path in PAGES:
        assert client.get(path).status_code == 200, path
    assert _attempts(app) == [("ada", "testclient", True)]


def test_the_session_cookie_is_httponly_strict_and_scoped_to_admin(client: TestClient) -> None:
    r = _sign_in(client, "ada", PASSWORD)
    cookie = _set_cookie(r, COOKIE_NAME)[COOKIE_NAME]
    assert cookie["httponly"] is True
    assert cookie["samesite"] == "strict"
    assert cookie["path"] == "/admin"
    assert int(cookie["max-age"]) == int(SESSION_LIFETIME.total_seconds())
    assert not cookie["secure"]  # plain http here
    login = _set_cookie(client.get("/admin/login"), LOGIN_CSRF_COOKIE)[LOGIN_CSRF_COOKIE]
    assert login["httponly"] is True
    assert login["samesite"] == "strict"
    assert login["path"] == "/admin/login"


def test_over_https_the_cookies_are_secure(app: FastAPI) -> None:
    with TestClient(app, base_url="https://testserver", headers=BROWSER) as c:
        with app.state.runtime.db.sessions.begin() as s:
            create_user(s, "ada", PASSWORD)
        form = c.get("/admin/login")
        assert _set_cookie(form, LOGIN_CSRF_COOKIE)[LOGIN_CSRF_COOKIE]["secure"] is True
        r = _sign_in(c, "ada", PASSWORD)
        assert r.status_code == 303
        assert _set_cookie(r, COOKIE_NAME)[COOKIE_NAME]["secure"] is True
        assert c.get("/admin").status_code == 200  # the client sends it back over https


def test_a_wrong_password_or_username_gets_the_form_again_and_no_session(
    client: TestClient, app: FastAPI
) -> None:
    for username, password in (("ada", "wrong password!!"), ("nobody", PASSWORD)):
        r = _sign_in(client, username, password)
        assert r.status_code == 401
        assert "Wrong username or password." in r.text
        assert 'id="login-form"' in r.text
        assert f'value="{username}"' in r.text  # the username is kept, never the password
        assert password not in r.text
        assert COOKIE_NAME not in r.headers.get("set-cookie", "")
    assert _sessions(app) == []
    assert _attempts(app) == [("ada", "testclient", False), ("nobody", "testclient", False)]
    assert client.get("/admin").status_code == 401


def test_five_failures_lock_the_username_out_with_429_and_retry_after(
    client: TestClient, app: FastAPI
) -> None:
    for _ in range(MAX_FAILURES_PER_USER):
        assert _sign_in(client, "ada", "not the password").status_code == 401
    r = _sign_in(client, "ada", PASSWORD)  # the right password, but locked out
    assert r.status_code == 429
    wait = int(r.headers["retry-after"])
    assert 0 < wait <= LOGIN_WINDOW.total_seconds()
    assert "Too many failed sign-ins" in r.text
    assert "try again in 15 minutes" in r.text
    assert _sessions(app) == []
    attempts = _attempts(app)
    assert len(attempts) == MAX_FAILURES_PER_USER + 1  # every attempt recorded
    assert not any(ok for _, _, ok in attempts)
    # another account from the same address is not locked by ada's failures
    assert _sign_in(client, "reader", PASSWORD).status_code == 303
    # once the failures are older than the window, ada may sign in again
    with app.state.runtime.db.sessions.begin() as s:
        s.execute(
            sa.update(LoginAttempt)
            .where(LoginAttempt.username == "ada")
            .values(created_at=utcnow() - LOGIN_WINDOW - timedelta(seconds=1))
        )
    assert _sign_in(client, "ada", PASSWORD).status_code == 303


def test_twenty_failures_from_one_address_lock_it_out(client: TestClient, app: FastAPI) -> None:
    for i in range(MAX_FAILURES_PER_ADDRESS):
        assert _sign_in(client, f"guess{i}", "not the password").status_code == 401
    r = _sign_in(client, "ada", PASSWORD)  # a fresh username, the same address
    assert r.status_code == 429
    assert int(r.headers["retry-after"]) > 0
    assert len(_attempts(app)) == MAX_FAILURES_PER_ADDRESS + 1


def test_the_sign_in_form_needs_its_csrf_token(client: TestClient, app: FastAPI) -> None:
    client.get("/admin/login")  # the double-submit cookie is set
    data = {"username": "ada", "password": PASSWORD}
    r = client.post("/admin/login", data=data, follow_redirects=False)
    assert r.status_code == 403
    assert "sign in again" in r.text
    r = client.post("/admin/login", data={**data, "csrf_token": "forged"}, follow_redirects=False)
    assert r.status_code == 403
    client.cookies.delete(LOGIN_CSRF_COOKIE, path="/admin/login")  # a form from elsewhere
    r = client.post("/admin/login", data={**data, "csrf_token": "x"}, follow_redirects=False)
    assert r.status_code == 403
    assert _sessions(app) == []
    assert _attempts(app) == []  # refused before the password was looked at


def test_sign_out_needs_the_csrf_token_and_ends_the_session(
    client: TestClient, app: FastAPI
) -> None:
    assert _sign_in(client, "ada", PASSWORD).status_code == 303
    token = client.cookies.get(COOKIE_NAME)
    csrf = _form_token(client.get("/admin").text)
    r = client.post("/admin/logout", data={"csrf_token": "wrong"}, follow_redirects=False)
    assert r.status_code == 403
    assert "CSRF" in r.text
    r = client.post("/admin/logout", data={}, follow_redirects=False)
    assert r.status_code == 403
    assert len(_sessions(app)) == 1
    assert client.get("/admin").status_code == 200
    r = client.post("/admin/logout", data={"csrf_token": csrf}, follow_redirects=False)
    assert r.status_code == 303
    assert r.headers["location"] == "/admin/login"
    cleared = _set_cookie(r, COOKIE_NAME)[COOKIE_NAME]
    assert cleared.value in ("", '""')
    assert int(cleared["max-age"]) == 0
    assert _sessions(app) == []
    # the old cookie, replayed, no longer works
    client.cookies.set(COOKIE_NAME, token, path="/admin")
    assert client.get("/admin").status_code == 401


def test_anonymous_requests_get_the_sign_in_page_with_401_and_next(client: TestClient) -> None:
    for path in PAGES:
        r = client.get(path + "?status=started", follow_redirects=False)
        assert r.status_code == 401, path
        assert 'id="login-form"' in r.text
        assert f'name="next" value="{path}?status=started"' in r.text
    assert client.post("/admin/logout", data={}).status_code == 401
    assert client.get("/admin/login").status_code == 200


def test_a_script_without_a_session_gets_a_json_401(client: TestClient) -> None:
    r = client.get("/admin/models", headers={"Accept": "application/json"})
    assert r.status_code == 401
    assert "sign in at /admin/login" in r.json()["detail"]


def test_a_write_through_the_session_needs_the_csrf_header(
    client: TestClient, app: FastAPI
) -> None:
    """POST /admin/api/train from the console: 403 without X-CSRF-Token or with a wrong
    one, 202 with the session's; a read-only account is refused either way."""
    assert _sign_in(client, "ada", PASSWORD).status_code == 303
    csrf = _form_token(client.get("/admin").text)
    for headers in ({}, {"X-CSRF-Token": "forged"}):
        r = client.post("/admin/api/train", headers=headers)
        assert r.status_code == 403, headers
        assert "CSRF" in r.json()["detail"]
    r = client.post("/admin/api/train", headers={"X-CSRF-Token": csrf})
    assert r.status_code == 202, r.text
    assert r.json()["requested_by"] == "user:ada"
    client.cookies.clear()
    assert _sign_in(client, "reader", PASSWORD).status_code == 303
    csrf = _form_token(client.get("/admin").text)
    r = client.post("/admin/api/train", headers={"X-CSRF-Token": csrf})
    assert r.status_code == 403
    assert "needs scope write" in r.json()["detail"]


def test_next_never_leads_off_the_console(client: TestClient) -> None:
    for bad in ("https://evil.example/", "//evil.example/admin", "/elsewhere", "/admin/login"):
        r = _sign_in(client, "ada", PASSWORD, next=bad)
        assert r.status_code == 303
        assert r.headers["location"] == "/admin", bad


def test_a_disabled_account_loses_its_session_and_cannot_sign_in(
    client: TestClient, app: FastAPI
) -> None:
    assert _sign_in(client, "ada", PASSWORD).status_code == 303
    assert client.get("/admin").status_code == 200
    with app.state.runtime.db.sessions.begin() as s:
        disable_user(s, "ada")
    assert client.get("/admin").status_code == 401
    assert _sign_in(client, "ada", PASSWORD).status_code == 401


def test_an_expired_session_is_refused_and_cleaned_up(client: TestClient, app: FastAPI) -> None:
    assert _sign_in(client, "ada", PASSWORD).status_code == 303
    with app.state.runtime.db.sessions.begin() as s:
        s.execute(sa.update(AdminSession).values(expires_at=utcnow() - timedelta(seconds=1)))
    assert client.get("/admin").status_code == 401
    assert _sign_in(client, "reader", PASSWORD).status_code == 303  # deletes expired rows
    assert [row.researcher_id for row in _sessions(app)] == [2]


def test_a_read_only_account_sees_the_console_without_the_fit_button(
    client: TestClient,
) -> None:
    assert _sign_in(client, "reader", PASSWORD).status_code == 303
    page = client.get("/admin")
    assert page.status_code == 200
    assert "read only" in page.text
    assert re.search(r'id="fit-now"\s+disabled', page.text)


def test_a_form_that_is_not_urlencoded_is_refused_clearly(client: TestClient) -> None:
    client.get("/admin/login")
    r = client.post("/admin/login", json={"username": "ada"}, follow_redirects=False)
    assert r.status_code == 415
    assert "application/x-www-form-urlencoded" in r.text
