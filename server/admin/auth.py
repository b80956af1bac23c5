"""Who may use ``/admin``: bearer API tokens and console sessions, each with a scope.

Every ``/admin`` route depends on :data:`ReadDep` or :data:`WriteDep` (a test walks
``app.routes`` so that a new route cannot forget): no credentials is 401, a ``read``
credential on a write route is 403. A request carries either

- ``Authorization: Bearer TOKEN``: an API token (``assistlab admin create-token``,
  server/admin/tokens.py), of scope ``read`` or ``write``; only its SHA-256 is stored,
  and a revoked one is refused;
- the console's session cookie (``server/admin/sessions.py``); a write through it must
  also carry the session's CSRF token in an ``X-CSRF-Token`` header.

No web framework state is kept here beyond the request: the lookups go through one
short read of the database.
"""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from server.admin.sessions import principal_from_session
from server.admin.tokens import Principal, TokenRefused, principal_from_bearer
from server.deps import reading, transaction

# What every /admin/api route may answer before it runs (listed in the OpenAPI schema).
ADMIN_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"description": "no credentials, or an unknown or revoked token"},
    403: {"description": "a read token on a write route (or a missing CSRF token)"},
}

__all__ = ["ADMIN_ERRORS", "ReadDep", "WriteDep", "require_read", "require_write"]


def _authenticate(request: Request) -> Principal:
    # A read-only transaction (no SQLite write lock per admin request); a token's
    # once-a-minute last_used_at goes through a short write of its own.
    header = request.headers.get("authorization")
    with reading(request) as session:
        if header:
            with transaction(request) as writer:
                try:
                    principal = principal_from_bearer(session, header, touch=writer)
                except TokenRefused as exc:
                    raise HTTPException(401, str(exc)) from None
        else:
            principal = principal_from_session(session, request)
    if principal is None:
        raise HTTPException(
            401,
            "sign in at /admin/login, or send an API token as 'Authorization: Bearer TOKEN' "
            "(assistlab admin create-token)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return principal


def require_read(request: Request) -> Principal:
    """Any valid credential (both scopes may read)."""
    return _authenticate(request)


async def require_write(request: Request) -> Principal:
    """A credential of scope ``write``; a console session's write must carry its CSRF
    token too, in an ``X-CSRF-Token`` header (the console's scripts send it)."""
    principal = await run_in_threadpool(_authenticate, request)
    if not principal.can_write:
        raise HTTPException(403, f"{principal.label} has scope read; this needs scope write")
    if principal.kind == "user":
        sent = request.headers.get("x-csrf-token")
        expected = principal.csrf_token or ""
        if not sent or not expected or not hmac.compare_digest(sent, expected):
            raise HTTPException(403, "missing or wrong CSRF token: reload the page and retry")
    return principal


ReadDep = Annotated[Principal, Depends(require_read)]
WriteDep = Annotated[Principal, Depends(require_write)]
