"""Who may use ``/admin``: bearer API tokens and console sessions, each with a scope.

Every ``/admin`` route depends on :data:`ReadDep` or :data:`WriteDep` (a test walks
``app.routes`` so that a new route cannot forget): no credentials is 401, a ``read``
credential on a write route is 403. A request carries either

- ``Authorization: Bearer TOKEN``: an API token (``assistlab admin create-token``), of
  scope ``read`` or ``write``; only its SHA-256 is stored, and a revoked one is refused;
- the console's session cookie (``server/admin/sessions.py``); a write through it must
  also carry the session's CSRF token in an ``X-CSRF-Token`` header.

No web framework state is kept here beyond the request: the lookups go through one
short read of the database.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Annotated, Any, Literal

import sqlalchemy as sa
from fastapi import Depends, HTTPException, Request
from sqlalchemy.orm import Session

from server.deps import reading, transaction
from server.study.models.admin import TOKEN_SCOPES, ApiToken
from server.study.models.base import utcnow

# What every /admin/api route may answer before it runs (listed in the OpenAPI schema).
ADMIN_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"description": "no credentials, or an unknown or revoked token"},
    403: {"description": "a read token on a write route (or a missing CSRF token)"},
}

__all__ = [
    "ADMIN_ERRORS",
    "TOKEN_PREFIX",
    "Principal",
    "ReadDep",
    "WriteDep",
    "create_token",
    "hash_secret",
    "list_tokens",
    "principal_from_bearer",
    "require_read",
    "require_write",
    "revoke_token",
]

# Tokens look like ``al_<43 random characters>``: easy to recognise in a config file or
# a leaked log (and for secret scanners).
TOKEN_PREFIX = "al_"
Scope = Literal["read", "write"]


@dataclass(frozen=True)
class Principal:
    """Who is asking: ``kind`` token or user, a name to log, the scope, and for console
    sessions the CSRF token their writes must carry."""

    kind: Literal["token", "user"]
    name: str
    scope: Scope
    csrf_token: str | None = None

    @property
    def can_write(self) -> bool:
        return self.scope == "write"

    @property
    def label(self) -> str:
        """How runs and logs name it: ``token:NAME`` or ``user:NAME``."""
        return f"{self.kind}:{self.name}"


def hash_secret(value: str) -> str:
    """SHA-256 hex of a token or session cookie (what the database stores)."""
    return hashlib.sha256(value.encode("utf-8")).hexdigest()


def create_token(session: Session, name: str, scope: str) -> tuple[ApiToken, str]:
    """A new API token: its row and the token itself (shown once, never stored)."""
    if scope not in TOKEN_SCOPES:
        raise ValueError(f"scope must be one of {', '.join(TOKEN_SCOPES)}, got {scope!r}")
    name = name.strip()
    if not 1 <= len(name) <= 100:
        raise ValueError("a token's name must be 1 to 100 characters")
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    row = ApiToken(name=name, scope=scope, token_hash=hash_secret(token), prefix=token[:10])
    session.add(row)
    session.flush()
    return row, token


def list_tokens(session: Session) -> Sequence[ApiToken]:
    return session.scalars(sa.select(ApiToken).order_by(ApiToken.id)).all()


def revoke_token(session: Session, token_id: int, *, now: datetime | None = None) -> ApiToken:
    """Revoke token ``token_id`` (LookupError if there is none); revoking twice keeps the
    first time."""
    row = session.get(ApiToken, token_id)
    if row is None:
        raise LookupError(f"no API token with id {token_id}")
    if row.revoked_at is None:
        row.revoked_at = now or utcnow()
        session.flush()
    return row


def principal_from_bearer(
    session: Session, authorization: str | None, *, touch: Session | None = None
) -> Principal | None:
    """The principal of an ``Authorization: Bearer`` API token, None without one.

    Raises 401 for a header that names a token that is unknown or revoked (a wrong
    token must not fall through to the cookie). ``last_used_at`` is updated (at most once
    a minute) through ``touch``, or through ``session`` itself when not given."""
    if not authorization:
        return None
    scheme, _, token = authorization.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise HTTPException(401, "send an API token as 'Authorization: Bearer TOKEN'")
    digest = hash_secret(token)
    row = session.scalars(sa.select(ApiToken).where(ApiToken.token_hash == digest)).first()
    if row is None or not hmac.compare_digest(row.token_hash, digest):
        raise HTTPException(401, "unknown API token")
    if row.revoked_at is not None:
        raise HTTPException(401, f"API token {row.prefix}... was revoked")
    now = utcnow()
    # One write a minute at most per token, not one per request.
    if row.last_used_at is None or (now - row.last_used_at).total_seconds() > 60:
        writer = touch if touch is not None else session
        writer.execute(sa.update(ApiToken).where(ApiToken.id == row.id).values(last_used_at=now))
    return Principal(kind="token", name=row.name, scope=row.scope)  # type: ignore[arg-type]


def _authenticate(request: Request) -> Principal:
    from server.admin.sessions import principal_from_session

    # A read-only transaction (no SQLite write lock per admin request); a token's
    # once-a-minute last_used_at goes through a short write of its own.
    header = request.headers.get("authorization")
    with reading(request) as session:
        if header:
            with transaction(request) as writer:
                principal = principal_from_bearer(session, header, touch=writer)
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
    from starlette.concurrency import run_in_threadpool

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
