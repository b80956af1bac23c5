"""The declarative base every table of the study database is declared on, and what the
domain modules share: the column type for times, the id and clock helpers, the constraint
naming convention.

Conventions: primary keys ``id``, foreign keys ``<table>_id``, timestamps ``*_at``
(timezone-aware UTC on both backends, see :class:`UTCDateTime`). Random string ids
(participant, episode) are unguessable, because they appear in URLs and tokens.
"""

from __future__ import annotations

import secrets
from datetime import UTC, datetime

from sqlalchemy import BigInteger, DateTime, Dialect, Integer, MetaData, String, TypeDecorator
from sqlalchemy.orm import DeclarativeBase

__all__ = [
    "BIG_ID",
    "EXTERNAL_ID",
    "NAMING_CONVENTION",
    "Base",
    "UTCDateTime",
    "in_values",
    "new_id",
    "utcnow",
]

# Stable constraint names, so migrations can drop and alter them by name (and SQLite's
# batch mode, which rebuilds tables, can find them).
NAMING_CONVENTION = {
    "pk": "pk_%(table_name)s",
    "fk": "fk_%(table_name)s_%(column_0_N_name)s_%(referred_table_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
}

# MTurk's WorkerId, AssignmentId and HITId are at most 64 characters, Prolific's ids 24.
# PostgreSQL enforces the length and SQLite does not: validate lengths at the edge.
EXTERNAL_ID = String(64)
# Row ids of the BigInteger tables: SQLite only autoincrements an INTEGER PRIMARY KEY.
BIG_ID = BigInteger().with_variant(Integer(), "sqlite")


def utcnow() -> datetime:
    """The current time, timezone-aware, in UTC."""
    return datetime.now(UTC)


def new_id() -> str:
    """A random, unguessable, URL-safe id (16 bytes, 22 characters)."""
    return secrets.token_urlsafe(16)


def in_values(column: str, values: tuple[str, ...]) -> str:
    """A CHECK constraint's SQL: ``column`` is one of ``values``."""
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class UTCDateTime(TypeDecorator[datetime]):
    """``DateTime(timezone=True)`` that always hands back aware UTC datetimes.

    PostgreSQL stores ``timestamptz``; SQLite has no time zones, so values are stored
    as UTC and tagged UTC on the way out. Naive datetimes are refused: they are bugs.
    """

    impl = DateTime
    cache_ok = True

    def __init__(self) -> None:
        super().__init__(timezone=True)

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: use server.study.models.base.utcnow()")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
