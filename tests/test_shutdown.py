"""Stopping the app closes every database connection it opened, there and then.

A connection left in a pool after the lifespan ended is closed only when the garbage
collector finds the pool: pytest then reports ``ResourceWarning: <psycopg.Connection>
was deleted while still open`` in whichever later test that happens to be, and an app
process started again in the same interpreter (the tests, ``assistlab serve --reload``)
leaves one per shutdown. Two ways it happened: a unit of work still holding its
connection when ``db.dispose()`` ran (a request, or a background job's thread that
outlived its join) gave it back to the disposed pool afterwards; and a read through
``app.state.runtime.db.sessions`` after the app stopped (as the tests read what it stored) filled
the pool the disposal had recreated.
"""

from __future__ import annotations

import gc
import warnings
from pathlib import Path
from typing import Any

import psycopg
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.app import create_app
from server.config import Settings
from server.db import upgrade
from server.study.models.study import Participant

# the trainer on (the study file's [training] defaults), on a map whose warm-up is quick
STUDY = """
id = "shutdown-test"
name = "shutdown test"
maps = ["tiny"]
conditions = ["direct"]
trials_per_participant = 1
practice_trials = 1
"""


@pytest.mark.postgres
def test_stopping_the_app_closes_every_connection_it_opened(
    tmp_path: Path, postgres_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    upgrade(postgres_url)
    (tmp_path / "study.toml").write_text(STUDY)
    settings = Settings(
        env="test",
        database_url=postgres_url,
        study_file=tmp_path / "study.toml",
        secret_key="x" * 40,
        trainer_poll_seconds=0.05,  # the trainer and the model watcher look all the time
        model_poll_seconds=0.05,
    )
    app = create_app(settings)
    assert settings.trainer == "embedded"
    assert app.state.runtime.study.training.enabled
    opened: list[psycopg.Connection[Any]] = []  # the pools' and the LISTEN thread's
    connect = psycopg.connect

    def recording_connect(*args: Any, **kwargs: Any) -> psycopg.Connection[Any]:
        conn = connect(*args, **kwargs)
        opened.append(conn)
        return conn

    monkeypatch.setattr(psycopg, "connect", recording_connect)
    try:
        with TestClient(app) as client:
            assert client.get("/healthz").json()["status"] == "ok"
            assert app.state.runtime.trainer is not None
            assert app.state.runtime.models is not None
            # a unit of work that still holds its connection as the app stops
            straggler = app.state.runtime.db.sessions()
            straggler.execute(sa.select(1))
        straggler.close()  # ... and lets it go afterwards
        # what the app stored can still be read once it stopped (the tests do)
        with app.state.runtime.db.sessions() as s:
            assert s.scalar(sa.select(sa.func.count()).select_from(Participant)) == 0
        with app.state.runtime.db.read_sessions() as s:
            assert s.scalar(sa.select(sa.func.count()).select_from(Participant)) == 0
        assert len(opened) >= 3  # the pools' connections and the listener's, at least
        assert [c for c in opened if not c.closed] == []
        # and nothing is left for the garbage collector to warn about
        del app, client, straggler, s
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            gc.collect()
        assert [str(w.message) for w in caught if issubclass(w.category, ResourceWarning)] == []
    finally:
        for conn in opened:
            conn.close()
