"""Database fixtures of the study tests: every test that takes ``db_url`` or ``engine``
runs once on an SQLite file and once on PostgreSQL.

PostgreSQL cases read ``ASSISTLAB_TEST_POSTGRES_URL`` (a server URL whose user may
create databases), are marked ``postgres``, skip without it, and run in a fresh database
per test, dropped afterwards.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.db import make_engine, session_factory
from server.study.config import StudyConfig
from server.study.service import ensure_study
from tests.helpers.databases import migrate


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """An empty database on each backend."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'assistlab.db'}"
    url: str = request.getfixturevalue("postgres_url")
    return url


@pytest.fixture
def engine(db_url: str) -> Iterator[sa.Engine]:
    """An engine on a database migrated to head (a copy of a migrated template)."""
    migrate(db_url)
    engine = make_engine(db_url)
    try:
        yield engine
    finally:
        engine.dispose()


@pytest.fixture
def session(engine: sa.Engine, study: StudyConfig) -> Iterator[Session]:
    """A session on a migrated database holding ``study`` (each module defines its
    ``study`` fixture) and its prior model version."""
    with session_factory(engine)() as session:
        ensure_study(session, study)
        session.commit()
        yield session
