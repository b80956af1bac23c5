"""Security headers on every response, and asset URLs that no ``Host`` header can move
(server/security.py, server/app.py ``asset_url``)."""

from __future__ import annotations

import re
import secrets
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.routing import iter_route_contexts
from fastapi.testclient import TestClient

from server.app import create_app
from server.config import Settings
from server.db import upgrade

STUDY = """
id = "headers"
name = "headers"
maps = ["tiny"]
conditions = ["direct"]
trials_per_participant = 1
practice_trials = 0
"""
PAGE = "/?workerId=W1&assignmentId=A1&hitId=H1&turkSubmitTo=https://workersandbox.mturk.com"


def _app(tmp_path: Path, **kw: object) -> TestClient:
    url = f"sqlite:///{tmp_path / 'h.db'}"
    upgrade(url)
    (tmp_path / "study.toml").write_text(STUDY)
    options: dict[str, object] = {"env": "test", **kw}
    settings = Settings(database_url=url, study_file=tmp_path / "study.toml", **options)  # type: ignore[arg-type]
    return TestClient(create_app(settings))


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with _app(tmp_path) as c:
        yield c


def _filled(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "x1", path)


def _every_request(client: TestClient) -> list[tuple[str, str]]:
    out = [("GET", "/static/game.css"), ("GET", "/static/study.js")]
    for context in iter_route_contexts(client.app.routes):  # type: ignore[attr-defined]
        path, methods = context.path, context.methods
        if path is None or not methods:  # the websocket, the static mount
            continue
        out.extend((m, _filled(path)) for m in sorted(methods) if m != "HEAD")
    return out


def _check(response: object, path: str) -> None:
    headers = response.headers  # type: ignore[attr-defined]
    csp = headers.get("content-security-policy", "")
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";") if d.strip())
    assert directives.get("default-src") == "'self'", (path, csp)
    assert directives["object-src"] == "'none'"
    assert directives["base-uri"] == "'none'"
    ancestors = directives["frame-ancestors"].split()
    assert set(ancestors) == {
        "'self'",
        "https://www.mturk.com",
        "https://worker.mturk.com",
        "https://workersandbox.mturk.com",
    }
    assert "*" not in csp
    assert "https://www.mturk.com" in directives["form-action"].split()
    assert "https://workersandbox.mturk.com" in directives["form-action"].split()
    assert headers["referrer-policy"] == "no-referrer"
    assert headers["x-content-type-options"] == "nosniff"
    assert "x-frame-options" not in headers
    if path.startswith("/static/"):
        assert "no-store" not in headers.get("cache-control", "")
    else:
        assert headers["cache-control"] == "no-store", path


def test_every_page_and_api_route_carries_the_headers(client: TestClient) -> None:
    requests = _every_request(client)
    paths = {p for _, p in requests}
    # the walk reaches the participant API, the pages, the console and the admin API
    assert {"/", "/api/join", "/healthz", "/admin/login", "/static/game.css"} <= paths
    assert any(p.startswith("/admin/api/") for p in paths)
    assert len(requests) > 30
    seen = set()
    for method, path in requests:
        r = client.request(method, path, json={} if method in ("POST", "PUT", "PATCH") else None)
        seen.add(r.status_code)
        _check(r, path)
    assert {200, 401, 422} <= seen  # answers and refusals alike
    # the guard's own refusals and the pages' errors too
    _check(
        client.post(
            "/api/join", content=b'{"x": NaN}', headers={"content-type": "application/json"}
        ),
        "/api/join",
    )
    _check(client.get("/no-such-page"), "/no-such-page")
    _check(client.get("/?workerId=W1"), "/")  # the missing-ids page, 400
    _check(client.get(PAGE), "/")


def test_no_api_docs_in_production_and_none_from_a_cdn(tmp_path: Path) -> None:
    with _app(tmp_path) as c:
        assert c.get("/docs").status_code == 404
        assert c.get("/redoc").status_code == 404
        assert c.get("/openapi.json").status_code == 200
    with _app(tmp_path, env="production", secret_key=secrets.token_urlsafe(40)) as c:
        for path in ("/docs", "/redoc", "/openapi.json"):
            assert c.get(path).status_code == 404, path


def _assets(html: str) -> list[str]:
    """The scripts' and style sheets' URLs of a page."""
    return re.findall(r'(?:src|href)="([^"]+\.(?:js|css))"', html)


def test_a_hostile_host_header_cannot_move_the_assets(client: TestClient) -> None:
    for host in ("evil.example", "evil.example:8443"):
        page = client.get(PAGE, headers={"host": host})
        assert page.status_code == 200
        assert "evil.example" not in page.text
        assets = _assets(page.text)
        assert assets
        assert all(a.startswith("/static/") for a in assets), assets
        login = client.get("/admin/login", headers={"host": host})
        assert "evil.example" not in login.text
        assert all(a.startswith("/static/") for a in _assets(login.text))
    # behind a TLS proxy the same relative URLs load over https: nothing says http://
    proxied = client.get(PAGE, headers={"x-forwarded-proto": "https"})
    assert "http://" not in " ".join(_assets(proxied.text))


def test_public_url_is_used_when_set(tmp_path: Path) -> None:
    with _app(tmp_path, public_url="https://study.example.org/lab/") as c:
        page = c.get(PAGE, headers={"host": "evil.example"})
        assets = _assets(page.text)
        assert assets
        assert all(a.startswith("https://study.example.org/lab/static/") for a in assets)
