"""The researcher's console at ``/admin``: sign-in, sign-out and the pages (docs/console.md).

The pages are HTML shells (``templates/admin/``); their ES modules (``static/admin/``)
fetch the JSON of ``/admin/api`` with the session cookie. Every route but the sign-in
form depends on :data:`~server.admin.auth.ReadDep`; an anonymous request gets the
sign-in form with status 401 (and ``next`` set to where it was going), not a redirect.

Forms are read as ``application/x-www-form-urlencoded`` with the standard library (no
multipart parser is installed). The sign-in form is protected against login CSRF by a
double-submit cookie; the sign-out form carries the session's CSRF token.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Coroutine
from typing import Any
from urllib.parse import parse_qs

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

from server.admin.auth import ReadDep
from server.admin.sessions import COOKIE_NAME, SESSION_LIFETIME, close_session, sign_in
from server.admin.tokens import Principal
from server.deps import transaction
from server.engine.assist import CONDITIONS
from server.study.models.payment import ENVIRONMENTS, PAY_PLATFORMS, PAYMENT_STATUSES
from server.study.models.study import EPISODE_OUTCOMES, PARTICIPANT_STATUSES, PLATFORMS

__all__ = ["LOGIN_CSRF_COOKIE", "router"]

LOGIN_CSRF_COOKIE = "assistlab_login_csrf"
MAX_FORM_BYTES = 8192
PAGES = (  # the nav bar: path, label, page name
    ("/admin", "Live", "live"),
    ("/admin/participants", "Participants", "participants"),
    ("/admin/episodes", "Episodes", "episodes"),
    ("/admin/models", "Models", "models"),
    ("/admin/curves", "Learning curves", "curves"),
    ("/admin/payments", "Payments", "payments"),
)


class ConsoleRoute(APIRoute):
    """A route whose refusals are pages for a browser (``Accept: text/html``): 401 is the
    sign-in form (status 401), any other HTTP error the console's error page with its
    message. Other clients get the API's JSON errors (``{"detail": ...}``)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def guarded(request: Request) -> Response:
            try:
                return await handler(request)
            except HTTPException as exc:
                if "text/html" not in request.headers.get("accept", ""):
                    raise  # a script or curl: the API's JSON error
                if exc.status_code == 401:
                    target = request.url.path
                    if request.url.query:
                        target += "?" + request.url.query
                    return _login_page(request, status_code=401, next_url=target)
                return _render(
                    request,
                    "admin/error.html",
                    {"status": exc.status_code, "message": exc.detail},
                    status_code=exc.status_code,
                    headers=dict(exc.headers or {}),
                )

        return guarded


router = APIRouter(prefix="/admin", route_class=ConsoleRoute, include_in_schema=False)


def _secure(request: Request) -> bool:
    return request.url.scheme == "https"


def _safe_next(value: str | None) -> str:
    """Where to go after signing in: a path of the console, never another site."""
    if value and value.startswith("/admin") and not value.startswith("//") and "\\" not in value:
        if not value.startswith("/admin/login"):
            return value
    return "/admin"


def _render(
    request: Request,
    template: str,
    context: dict[str, Any],
    *,
    principal: Principal | None = None,
    page: str | None = None,
    status_code: int = 200,
    headers: dict[str, str] | None = None,
) -> HTMLResponse:
    study = request.app.state.runtime.study
    base = {"study": study, "principal": principal, "page": page, "pages": PAGES}
    response: HTMLResponse = request.app.state.runtime.templates.TemplateResponse(
        request, template, {**base, **context}, status_code=status_code, headers=headers
    )
    return response


def _login_page(
    request: Request,
    *,
    status_code: int = 200,
    next_url: str | None = None,
    error: str | None = None,
    username: str = "",
    headers: dict[str, str] | None = None,
) -> HTMLResponse:
    """The sign-in form with a login-CSRF token, also set as a cookie (double submit)."""
    token = request.cookies.get(LOGIN_CSRF_COOKIE) or secrets.token_urlsafe(32)
    context = {
        "next": _safe_next(next_url),
        "error": error,
        "username": username,
        "login_csrf": token,
    }
    response = _render(
        request, "admin/login.html", context, status_code=status_code, headers=headers
    )
    response.set_cookie(
        LOGIN_CSRF_COOKIE,
        token,
        httponly=True,
        samesite="strict",
        secure=_secure(request),
        path="/admin/login",
    )
    return response


async def _form(request: Request) -> dict[str, str]:
    """An urlencoded form's fields (the first value of each); 413 past 8 KiB, 415 for
    another content type."""
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    body = await request.body()
    if not kind and not body:
        return {}  # an empty form: the checks below say what is missing
    if kind != "application/x-www-form-urlencoded":
        raise HTTPException(415, "send the form as application/x-www-form-urlencoded")
    if len(body) > MAX_FORM_BYTES:
        raise HTTPException(413, f"a form of at most {MAX_FORM_BYTES} bytes")
    fields = parse_qs(body.decode("utf-8", errors="replace"), keep_blank_values=True)
    return {name: values[0] for name, values in fields.items()}


@router.get("/login", response_class=HTMLResponse)
def login_form(request: Request, next: str | None = None) -> HTMLResponse:
    """The sign-in form (the one console page without a session)."""
    return _login_page(request, next_url=next)


@router.post("/login", response_class=HTMLResponse)
async def login(request: Request) -> Response:
    """Sign in: 303 to ``next`` with the session cookie; the form again with 401 for a
    wrong username or password, 403 for a missing login-CSRF token, 429 past the rate
    limit (with Retry-After)."""
    form = await _form(request)
    username, next_url = form.get("username", "").strip(), form.get("next")
    cookie, sent = request.cookies.get(LOGIN_CSRF_COOKIE), form.get("csrf_token", "")
    if not cookie or not secrets.compare_digest(cookie, sent):
        error = "The sign-in form had expired or came from another site: sign in again."
        return _login_page(
            request, status_code=403, next_url=next_url, error=error, username=username
        )
    address = request.client.host if request.client else "unknown"

    def attempt() -> Any:
        with transaction(request) as session:
            return sign_in(session, username, form.get("password", ""), address)

    result = await run_in_threadpool(attempt)
    if result.retry_after is not None:
        minutes = max(1, round(result.retry_after / 60))
        error = (
            "Too many failed sign-ins for this username or from this address: "
            f"try again in {minutes} minute{'s' if minutes != 1 else ''}."
        )
        headers = {"Retry-After": str(result.retry_after)}
        return _login_page(
            request,
            status_code=429,
            next_url=next_url,
            error=error,
            username=username,
            headers=headers,
        )
    if not result.ok:
        return _login_page(
            request,
            status_code=401,
            next_url=next_url,
            error="Wrong username or password.",
            username=username,
        )
    response = RedirectResponse(_safe_next(next_url), status_code=303)
    response.set_cookie(
        COOKIE_NAME,
        result.token,
        max_age=int(SESSION_LIFETIME.total_seconds()),
        httponly=True,
        samesite="strict",
        secure=_secure(request),
        path="/admin",
    )
    response.delete_cookie(LOGIN_CSRF_COOKIE, path="/admin/login")
    return response


@router.post("/logout")
async def logout(request: Request, principal: ReadDep) -> Response:
    """Sign out (the form carries the session's CSRF token, else 403): the session row
    is deleted and the cookie cleared; 303 to the sign-in form."""
    form = await _form(request)
    sent, expected = form.get("csrf_token", ""), principal.csrf_token or ""
    if not sent or not expected or not secrets.compare_digest(sent, expected):
        raise HTTPException(403, "missing or wrong CSRF token: reload the page and retry")

    def end() -> None:
        with transaction(request) as session:
            close_session(session, request.cookies.get(COOKIE_NAME))

    await run_in_threadpool(end)
    response = RedirectResponse("/admin/login", status_code=303)
    response.delete_cookie(
        COOKIE_NAME, path="/admin", httponly=True, samesite="strict", secure=_secure(request)
    )
    return response


def _choices(request: Request) -> dict[str, Any]:
    """What the filter forms offer (the API validates the values again)."""
    return {
        "statuses": PARTICIPANT_STATUSES,
        "platforms": PLATFORMS,
        "outcomes": EPISODE_OUTCOMES,
        "conditions": CONDITIONS,
        "study_conditions": request.app.state.runtime.study.conditions,
        "pay_platforms": PAY_PLATFORMS,
        "environments": ENVIRONMENTS,
        "payment_statuses": PAYMENT_STATUSES,
    }


def _page(name: str, template: str) -> Callable[..., HTMLResponse]:
    def show(request: Request, principal: ReadDep) -> HTMLResponse:
        return _render(request, template, _choices(request), principal=principal, page=name)

    show.__name__ = f"{name}_page"
    show.__doc__ = f"The console's {name} page (HTML shell; its script fetches /admin/api)."
    return show


router.add_api_route("", _page("live", "admin/live.html"), methods=["GET"])
router.add_api_route(
    "/participants", _page("participants", "admin/participants.html"), methods=["GET"]
)
router.add_api_route("/episodes", _page("episodes", "admin/episodes.html"), methods=["GET"])
router.add_api_route("/models", _page("models", "admin/models.html"), methods=["GET"])
router.add_api_route("/curves", _page("curves", "admin/curves.html"), methods=["GET"])
router.add_api_route("/payments", _page("payments", "admin/payments.html"), methods=["GET"])


@router.get("/episodes/{episode_id}", response_class=HTMLResponse)
def replay_page(request: Request, episode_id: str, principal: ReadDep) -> HTMLResponse:
    """The replay of one episode (its script fetches /admin/api/episodes/{id})."""
    context = {"episode_id": episode_id}
    return _render(request, "admin/replay.html", context, principal=principal, page="episodes")
