"""Console sessions and sign-in: who is behind the ``assistlab_admin`` cookie (docs/console.md).

A sign-in checks the password (:func:`server.admin.users.check_password`) under a rate
limit kept in the ``login_attempt`` table, so it holds across every app process: at
most :data:`MAX_FAILURES_PER_USER` failed attempts per username and
:data:`MAX_FAILURES_PER_ADDRESS` per client address in :data:`LOGIN_WINDOW`. Every
attempt is recorded, the refused ones too (they count as failures). A successful one
opens a session: a random token in the cookie, its SHA-256 and a CSRF token in
``admin_session``, valid for :data:`SESSION_LIFETIME`.

No web code here except :func:`principal_from_session`, which reads the request's
cookie (``server/admin/auth.py`` calls it for every ``/admin`` request without a bearer
token). Functions take a SQLAlchemy ``Session`` and never commit.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta

import sqlalchemy as sa
from fastapi import Request
from sqlalchemy.orm import Session

from server.admin.tokens import Principal, hash_secret
from server.admin.users import check_password
from server.study.models.admin import AdminSession, LoginAttempt, Researcher
from server.study.models.base import utcnow

__all__ = [
    "COOKIE_NAME",
    "LOGIN_WINDOW",
    "MAX_FAILURES_PER_ADDRESS",
    "MAX_FAILURES_PER_USER",
    "SESSION_LIFETIME",
    "SignIn",
    "close_session",
    "open_session",
    "principal_from_session",
    "retry_after",
    "sign_in",
]

COOKIE_NAME = "assistlab_admin"
SESSION_LIFETIME = timedelta(hours=12)
LOGIN_WINDOW = timedelta(minutes=15)
MAX_FAILURES_PER_USER = 5
MAX_FAILURES_PER_ADDRESS = 20
_FIELD = 64  # login_attempt.username and .address are at most 64 characters


@dataclass(frozen=True)
class SignIn:
    """How a sign-in went: ``token`` and ``csrf_token`` of the new session when it
    succeeded; ``retry_after`` seconds when it was refused by the rate limit (the
    password was not even checked); neither for a wrong username or password."""

    token: str | None = None
    csrf_token: str | None = None
    retry_after: int | None = None
    username: str | None = None

    @property
    def ok(self) -> bool:
        return self.token is not None


def open_session(
    session: Session, researcher: Researcher, *, now: datetime | None = None
) -> tuple[AdminSession, str]:
    """A new session of ``researcher``: its row and the cookie's token (never stored).
    Expired sessions of every researcher are deleted on the way."""
    now = now or utcnow()
    session.execute(sa.delete(AdminSession).where(AdminSession.expires_at <= now))
    token = secrets.token_urlsafe(32)
    row = AdminSession(
        token_hash=hash_secret(token),
        researcher_id=researcher.id,
        csrf_token=secrets.token_urlsafe(32),
        created_at=now,
        expires_at=now + SESSION_LIFETIME,
    )
    session.add(row)
    session.flush()
    return row, token


def close_session(session: Session, token: str | None) -> bool:
    """End the session of cookie value ``token``; False if there was none."""
    if not token:
        return False
    result = session.execute(
        sa.delete(AdminSession).where(AdminSession.token_hash == hash_secret(token))
    )
    return bool(getattr(result, "rowcount", 0))


def find_session(
    session: Session, token: str | None, *, now: datetime | None = None
) -> tuple[AdminSession, Researcher] | None:
    """The live session of cookie value ``token`` and its researcher: not expired, the
    account not disabled. None otherwise."""
    if not token:
        return None
    now = now or utcnow()
    found = session.execute(
        sa.select(AdminSession, Researcher)
        .join(Researcher, Researcher.id == AdminSession.researcher_id)
        .where(
            AdminSession.token_hash == hash_secret(token),
            AdminSession.expires_at > now,
            Researcher.disabled_at.is_(None),
        )
    ).first()
    return None if found is None else (found[0], found[1])


def principal_from_session(session: Session, request: Request) -> Principal | None:
    """The researcher of the request's session cookie, None without a valid one."""
    found = find_session(session, request.cookies.get(COOKIE_NAME))
    if found is None:
        return None
    row, researcher = found
    return Principal(
        kind="user",
        name=researcher.username,
        scope=researcher.scope,  # type: ignore[arg-type]
        csrf_token=row.csrf_token,
    )


def retry_after(
    session: Session, username: str, address: str, *, now: datetime | None = None
) -> int | None:
    """Seconds until ``username`` from ``address`` may try again, None if it may now.

    Locked out while the window holds the limit's number of failures (per username, or
    per address); free again when the oldest of those leaves the window."""
    now = now or utcnow()
    since = now - LOGIN_WINDOW
    waits = []
    for column, value, limit in (
        (LoginAttempt.username, username[:_FIELD], MAX_FAILURES_PER_USER),
        (LoginAttempt.address, address[:_FIELD], MAX_FAILURES_PER_ADDRESS),
    ):
        times = session.scalars(
            sa.select(LoginAttempt.created_at)
            .where(column == value, LoginAttempt.succeeded.is_(False))
            .where(LoginAttempt.created_at > since)
            .order_by(LoginAttempt.created_at.desc())
            .limit(limit)
        ).all()
        if len(times) >= limit:
            free_at = times[limit - 1] + LOGIN_WINDOW
            waits.append(max(1, int((free_at - now).total_seconds() + 0.999)))
    return max(waits) if waits else None


def record_attempt(
    session: Session, username: str, address: str, succeeded: bool, *, now: datetime | None = None
) -> None:
    session.add(
        LoginAttempt(
            username=username[:_FIELD],
            address=address[:_FIELD],
            succeeded=succeeded,
            created_at=now or utcnow(),
        )
    )
    session.flush()


def sign_in(
    session: Session, username: str, password: str, address: str, *, now: datetime | None = None
) -> SignIn:
    """Check the rate limit, then the password; record the attempt; open a session if
    it succeeded. The caller commits (the attempt is recorded whatever the outcome)."""
    now = now or utcnow()
    username = username.strip()
    wait = retry_after(session, username, address, now=now)
    if wait is not None:
        record_attempt(session, username, address, False, now=now)
        return SignIn(retry_after=wait)
    researcher = check_password(session, username, password) if username and password else None
    record_attempt(session, username, address, researcher is not None, now=now)
    if researcher is None:
        return SignIn()
    row, token = open_session(session, researcher, now=now)
    return SignIn(token=token, csrf_token=row.csrf_token, username=researcher.username)
