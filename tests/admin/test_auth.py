"""Every ``/admin`` route needs a credential, and every write route scope ``write``.

The tests walk the app's routes instead of listing them, so a route added later (the
console's, the export's) is covered without anyone remembering to add it here. The only
routes an anonymous request may reach are named in :data:`PUBLIC`: the console's
sign-in page and the sign-in form's POST. Static assets are not in it because they are
not API routes: they are served by a ``StaticFiles`` mount, which the walk never sees.
"""

from __future__ import annotations

import re

import sqlalchemy as sa
from fastapi import APIRouter, FastAPI
from fastapi.routing import iter_route_contexts
from fastapi.testclient import TestClient

from server.admin.tokens import revoke_token
from server.study.models.admin import ApiToken

from .conftest import bearer, token

# (method, path) of the routes under /admin that anonymous requests may reach. Keep it
# this short: anything else under /admin must answer 401 without a credential.
PUBLIC = frozenset({("GET", "/admin/login"), ("POST", "/admin/login")})
WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
# POSTs that change no study data, so any signed-in account may make them (a read-only
# researcher must be able to sign out); they still need a credential (the 401 walk).
ANY_SCOPE = frozenset({("POST", "/admin/logout")})
# Routes this branch defines; the walk must find at least these (a walk that found
# nothing would pass vacuously).
KNOWN = {
    ("GET", "/admin/api/summary"),
    ("GET", "/admin/api/participants"),
    ("GET", "/admin/api/participants/{participant_id}"),
    ("GET", "/admin/api/episodes"),
    ("GET", "/admin/api/episodes/{episode_id}"),
    ("GET", "/admin/api/episodes/{episode_id}/steps"),
    ("GET", "/admin/api/models"),
    ("GET", "/admin/api/trainer/runs"),
    ("POST", "/admin/api/train"),
}


def admin_routes(app: FastAPI) -> list[tuple[str, str, str]]:
    """(method, path template, a concrete URL) of every HTTP route under /admin.

    ``iter_route_contexts`` is FastAPI's way to see the routes of included routers at
    their effective paths (``app.routes`` holds the routers, not their routes)."""
    out = []
    for context in iter_route_contexts(app.routes):
        path, methods = context.path, context.methods
        if path is None or not methods or not path.startswith("/admin"):
            continue
        url = re.sub(r"\{[^}]+\}", "1", path)  # a dummy value for each path parameter
        out.extend((method, path, url) for method in sorted(methods) if method != "HEAD")
    return out


def test_the_walk_finds_every_known_route(app: FastAPI) -> None:
    found = {(method, path) for method, path, _ in admin_routes(app)}
    assert found >= KNOWN, KNOWN - found


def anonymous_answers(app: FastAPI, client: TestClient) -> dict[tuple[str, str], int]:
    """The status code of an anonymous request to every non-public /admin route."""
    answered = {}
    for method, path, url in admin_routes(app):
        if (method, path) not in PUBLIC:
            answered[(method, path)] = client.request(method, url).status_code
    return answered


def test_every_admin_route_refuses_anonymous_requests(app: FastAPI, client: TestClient) -> None:
    answered = anonymous_answers(app, client)
    assert answered
    assert all(code == 401 for code in answered.values()), answered
    r = client.get("/admin/api/summary")
    assert "Bearer" in r.json()["detail"]
    assert r.headers["www-authenticate"] == "Bearer"


def test_the_walk_catches_a_route_that_forgot_its_dependency(
    app: FastAPI, client: TestClient
) -> None:
    # A route added after the app was built, without ReadDep: the walk must see it.
    router = APIRouter(prefix="/admin/probe")
    router.add_api_route("/{thing}", lambda thing: {"thing": thing}, methods=["DELETE"])
    app.include_router(router)
    answered = anonymous_answers(app, client)
    assert answered[("DELETE", "/admin/probe/{thing}")] == 200


def test_public_routes_are_reachable_without_credentials(client: TestClient) -> None:
    # The sign-in page must not ask for a sign-in (it exists once the console is in).
    for method, path in PUBLIC:
        if method == "GET":
            r = client.get(path)
            assert r.status_code in (200, 404), (path, r.status_code)


def test_every_write_route_refuses_a_read_token(app: FastAPI, client: TestClient) -> None:
    headers = bearer(token(app, "read"))
    writes = [
        (method, path, url)
        for method, path, url in admin_routes(app)
        if method in WRITE_METHODS and (method, path) not in PUBLIC | ANY_SCOPE
    ]
    assert ("POST", "/admin/api/train") in {(m, p) for m, p, _ in writes}
    answered = {(m, p): client.request(m, url, headers=headers) for m, p, url in writes}
    for (method, path), r in answered.items():
        assert r.status_code == 403, (method, path, r.status_code, r.text)
        assert "needs scope write" in r.json()["detail"]


def test_read_and_write_tokens_may_read(app: FastAPI, client: TestClient) -> None:
    for scope in ("read", "write"):
        r = client.get("/admin/api/summary", headers=bearer(token(app, scope)))
        assert r.status_code == 200, r.text


def test_a_write_token_may_write(app: FastAPI, client: TestClient) -> None:
    r = client.post("/admin/api/train", headers=bearer(token(app, "write")))
    assert r.status_code == 202, r.text


def test_a_revoked_token_is_refused(app: FastAPI, client: TestClient) -> None:
    secret = token(app, "write", "leaked")
    assert client.get("/admin/api/summary", headers=bearer(secret)).status_code == 200
    with app.state.runtime.db.sessions.begin() as s:
        row = s.scalars(sa.select(ApiToken).where(ApiToken.name == "leaked")).one()
        revoke_token(s, row.id)
    for method, url in (("GET", "/admin/api/summary"), ("POST", "/admin/api/train")):
        r = client.request(method, url, headers=bearer(secret))
        assert r.status_code == 401
        assert "revoked" in r.json()["detail"]


def test_bad_authorization_headers_are_refused(app: FastAPI, client: TestClient) -> None:
    secret = token(app, "write")
    for header in (
        f"Basic {secret}",  # another scheme
        "Bearer",  # no token
        "Bearer ",
        f"Bearer {secret}x",  # unknown token
        "al_" + secret,  # no scheme
    ):
        r = client.get("/admin/api/participants", headers={"Authorization": header})
        assert r.status_code == 401, header
        assert r.json()["detail"]


def test_a_used_token_records_when(app: FastAPI, client: TestClient) -> None:
    secret = token(app, "read", "timed")
    with app.state.runtime.db.sessions() as s:
        row = s.scalars(sa.select(ApiToken).where(ApiToken.name == "timed")).one()
        assert row.last_used_at is None
    assert client.get("/admin/api/models", headers=bearer(secret)).status_code == 200
    with app.state.runtime.db.sessions() as s:
        row = s.scalars(sa.select(ApiToken).where(ApiToken.name == "timed")).one()
        assert row.last_used_at is not None
        assert row.last_used_at >= row.created_at
