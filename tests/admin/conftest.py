"""The admin tests use the study tests' database fixtures: ``db_url``, ``engine`` and
``session`` run a test on an SQLite file and on a fresh PostgreSQL database."""

from tests.study.conftest import db_url, engine, session

__all__ = ["db_url", "engine", "session"]
