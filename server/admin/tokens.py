"""API tokens and the principal a credential stands for, with no web code.

A token looks like ``al_<43 random characters>``; only its SHA-256 is stored
(:func:`hash_secret`, which console session cookies use too). The CLI (``assistlab admin
create-token``, ``export --raw-worker-ids``), the console's sessions
(server/admin/sessions.py) and the ``/admin`` dependencies (server/admin/auth.py) all
come here.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Literal

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.study.models.admin import TOKEN_SCOPES, ApiToken
from server.study.models.base import utcnow

__all__ = [
    "TOKEN_PREFIX",
    "Principal",
    "Scope",
    "TokenRefused",
    "create_token",
    "hash_secret",
    "list_tokens",
    "principal_from_bearer",
    "revoke_token",
]


class TokenRefused(Exception):
    """An ``Authorization`` header that names no valid token: malformed, unknown or
    revoked. The message says which (the ``/admin`` routes answer it with 401)."""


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

    Raises :class:`TokenRefused` for a header that names a token that is unknown or revoked (a wrong
    token must not fall through to the cookie). ``last_used_at`` is updated (at most once
    a minute) through ``touch``, or through ``session`` itself when not given."""
    if not authorization:
        return None
    scheme, _, token = authorization.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise TokenRefused("send an API token as 'Authorization: Bearer TOKEN'")
    digest = hash_secret(token)
    row = session.scalars(sa.select(ApiToken).where(ApiToken.token_hash == digest)).first()
    if row is None or not hmac.compare_digest(row.token_hash, digest):
        raise TokenRefused("unknown API token")
    if row.revoked_at is not None:
        raise TokenRefused(f"API token {row.prefix}... was revoked")
    now = utcnow()
    # One write a minute at most per token, not one per request.
    if row.last_used_at is None or (now - row.last_used_at).total_seconds() > 60:
        writer = touch if touch is not None else session
        writer.execute(sa.update(ApiToken).where(ApiToken.id == row.id).values(last_used_at=now))
    return Principal(kind="token", name=row.name, scope=row.scope)  # type: ignore[arg-type]
