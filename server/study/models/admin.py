"""The researchers' tables: API tokens, console accounts, their sessions and sign-in
attempts (docs/console.md, docs/api.md)."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Boolean, CheckConstraint, ForeignKey, Index, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from .base import BIG_ID, Base, UTCDateTime, in_values, utcnow

__all__ = [
    "TOKEN_SCOPES",
    "AdminSession",
    "ApiToken",
    "LoginAttempt",
    "Researcher",
]

TOKEN_SCOPES = ("read", "write")


class ApiToken(Base):
    """A researcher's bearer token for ``/admin/api``; only its SHA-256 is stored."""

    __tablename__ = "api_token"
    __table_args__ = (CheckConstraint(in_values("scope", TOKEN_SCOPES), name="scope"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True, doc="row id")
    name: Mapped[str] = mapped_column(String(100), doc="what the token is for")
    scope: Mapped[str] = mapped_column(String(8), doc="`read` or `write`")
    token_hash: Mapped[str] = mapped_column(String(64), unique=True, doc="SHA-256 of the token")
    prefix: Mapped[str] = mapped_column(  # the token's first characters, to tell it
        String(16), doc="the token's first characters, to tell tokens apart in listings"
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when it was made"
    )
    last_used_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="its last accepted request"
    )
    revoked_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when it was revoked (NULL: valid)"
    )


class Researcher(Base):
    """An account of the console (``assistlab admin create-user``); argon2 password hash."""

    __tablename__ = "researcher"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True, doc="row id")
    username: Mapped[str] = mapped_column(String(64), unique=True, doc="sign-in name")
    password_hash: Mapped[str] = mapped_column(String(255), doc="argon2id hash of the password")
    scope: Mapped[str] = mapped_column(
        String(8),
        default="write",
        server_default="write",
        doc="`read` or `write`, as for tokens",
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the account was made"
    )
    last_login_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="last successful sign-in"
    )
    disabled_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when the account was disabled (NULL: active)"
    )


class AdminSession(Base):
    """A signed-in console session: the cookie holds a random token, the row its SHA-256
    and the CSRF token its forms must carry."""

    __tablename__ = "admin_session"

    token_hash: Mapped[str] = mapped_column(
        String(64), primary_key=True, doc="SHA-256 of the session cookie's value"
    )
    researcher_id: Mapped[int] = mapped_column(
        ForeignKey("researcher.id", ondelete="CASCADE"), doc="the researcher"
    )
    csrf_token: Mapped[str] = mapped_column(
        String(64),
        doc="the token every form and write request of the session must carry",
    )
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow, doc="sign-in")
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime(), doc="when the session ends")


class LoginAttempt(Base):
    """A console sign-in attempt: failed ones are counted per username and address to
    rate-limit guessing across every app process."""

    __tablename__ = "login_attempt"
    __table_args__ = (Index(None, "username", "created_at"), Index(None, "address", "created_at"))

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True, doc="row id")
    username: Mapped[str] = mapped_column(String(64), doc="the name tried")
    address: Mapped[str] = mapped_column(String(64), doc="the client's address")
    succeeded: Mapped[bool] = mapped_column(Boolean, doc="whether it signed in")
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when it was tried"
    )
