"""Researcher accounts of the console: argon2id password hashes (``argon2-cffi``).

``assistlab admin create-user`` makes one; the console's sign-in calls
:func:`check_password`. No web code here.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import sqlalchemy as sa
from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy.orm import Session

from server.study.models.admin import TOKEN_SCOPES, Researcher
from server.study.models.base import utcnow

__all__ = [
    "MIN_PASSWORD_LENGTH",
    "USERNAME",
    "check_password",
    "create_user",
    "disable_user",
    "list_users",
]

USERNAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._@-]{0,63}$")
MIN_PASSWORD_LENGTH = 12
_HASHER = PasswordHasher()  # argon2id with the library's current recommended parameters
# Verified against when the username is unknown, so that the answer takes as long as
# for a known one (no telling which usernames exist from the timing).
_DUMMY_HASH = _HASHER.hash("assistlab-dummy-password")


def create_user(
    session: Session, username: str, password: str, *, scope: str = "write"
) -> Researcher:
    """A new researcher account; ValueError for a bad or taken username, a short
    password or an unknown scope."""
    if not USERNAME.match(username):
        raise ValueError(
            "a username is 1 to 64 letters, digits or . _ @ -, starting with a letter or digit"
        )
    if len(password) < MIN_PASSWORD_LENGTH:
        raise ValueError(f"a password needs at least {MIN_PASSWORD_LENGTH} characters")
    if scope not in TOKEN_SCOPES:
        raise ValueError(f"scope must be one of {', '.join(TOKEN_SCOPES)}, got {scope!r}")
    taken = session.scalars(sa.select(Researcher).where(Researcher.username == username)).first()
    if taken is not None:
        raise ValueError(f"username {username!r} is taken")
    user = Researcher(username=username, password_hash=_HASHER.hash(password), scope=scope)
    session.add(user)
    session.flush()
    return user


def check_password(session: Session, username: str, password: str) -> Researcher | None:
    """The active account if ``password`` is its password, else None (unknown user,
    wrong password, disabled account). Rehashes a hash made with older parameters."""
    user = session.scalars(sa.select(Researcher).where(Researcher.username == username)).first()
    try:
        _HASHER.verify(user.password_hash if user is not None else _DUMMY_HASH, password)
    except (VerificationError, InvalidHashError):
        return None
    if user is None or user.disabled_at is not None:
        return None
    if _HASHER.check_needs_rehash(user.password_hash):
        user.password_hash = _HASHER.hash(password)
    user.last_login_at = utcnow()
    session.flush()
    return user


def list_users(session: Session) -> Sequence[Researcher]:
    return session.scalars(sa.select(Researcher).order_by(Researcher.id)).all()


def disable_user(session: Session, username: str) -> Researcher:
    """Disable an account (its sessions stop working); LookupError if there is none."""
    user = session.scalars(sa.select(Researcher).where(Researcher.username == username)).first()
    if user is None:
        raise LookupError(f"no researcher {username!r}")
    if user.disabled_at is None:
        user.disabled_at = utcnow()
        session.flush()
    return user
