"""Database fixtures of the study tests: every test that takes ``db_url`` (in
``tests/conftest.py``) or ``engine`` runs once on an SQLite file and once on PostgreSQL.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.db import make_engine, session_factory, upgrade
from server.study.config import StudyConfig
from server.study.service import ensure_study


@pytest.fixture
def engine(db_url: str) -> Iterator[sa.Engine]:
    """An engine on a database migrated to head."""
    upgrade(db_url)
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
