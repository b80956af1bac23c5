"""The app factory: /healthz, static files, and a bad study file stopping start-up."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server import __version__
from server.app import create_app
from server.config import Settings
from server.db import upgrade
from server.study.config import StudyConfigError


def _db(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'app.db'}"


def _admin(client: TestClient) -> dict[str, str]:
    """The header of a new read-scope admin API token of the app behind ``client``."""
    from server.admin.tokens import create_token

    app: Any = client.app
    with app.state.runtime.database().write() as session:
        _, token = create_token(session, "healthz-test", "read")
    return {"Authorization": f"Bearer {token}"}


def test_healthz_reports_the_demo_study_and_the_database(tmp_path: Path) -> None:
    upgrade(_db(tmp_path))
    settings = Settings(env="test", study_file=None, database_url=_db(tmp_path), trainer="off")
    with TestClient(create_app(settings)) as client:
        public = client.get("/healthz")
        admin = client.get("/healthz", headers=_admin(client))
    assert public.status_code == 200
    assert public.json() == {"status": "ok"}  # nothing more without credentials
    assert admin.status_code == 200
    body = admin.json()
    assert body["status"] == "ok"
    assert body["study"] == "demo"
    assert body["version"] == __version__
    assert body["database"]["backend"] == "sqlite"
    assert body["database"]["url"] == _db(tmp_path)
    assert body["database"]["read"]["ok"] is True
    assert body["database"]["write"]["ok"] is True


def test_healthz_is_unavailable_before_the_migrations(tmp_path: Path) -> None:
    settings = Settings(env="test", study_file=None, database_url=_db(tmp_path))
    with TestClient(create_app(settings)) as client:
        response = client.get("/healthz")
    assert response.status_code == 503  # no tables: no game, no write
    assert response.json() == {"status": "unavailable"}


def test_healthz_reports_the_model_versions_this_process_serves(tmp_path: Path) -> None:
    upgrade(_db(tmp_path))
    settings = Settings(env="test", database_url=_db(tmp_path), trainer="off")
    with TestClient(create_app(settings)) as client:
        body = client.get("/healthz", headers=_admin(client)).json()
        assert body["models"] == {"prior": 0, "learned": None}


def test_healthz_is_503_when_the_database_does_not_answer(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'no' / 'such' / 'dir' / 'x.db'}"
    with TestClient(create_app(Settings(env="test", database_url=url))) as client:
        response = client.get("/healthz")
    assert response.status_code == 503
    assert response.json() == {"status": "unavailable"}


def test_state_holds_settings_study_and_engine(tmp_path: Path) -> None:
    settings = Settings(env="test", database_url=_db(tmp_path))
    app = create_app(settings)
    with TestClient(app):
        assert app.state.runtime.settings is settings
        assert app.state.runtime.study.id == "demo"
        assert app.state.runtime.db is not None
        assert not app.state.runtime.db.disposed
    assert app.state.runtime.db.disposed  # disposed when the app stops
    # app.state holds the runtime alone (server/runtime.py)
    assert set(vars(app.state)["_state"]) == {"runtime"}


def test_configured_study_file(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_text('id = "pilot-1"\nname = "Pilot"\nmaps = ["tiny"]\nconditions = ["direct"]\n')
    settings = Settings(env="test", study_file=study, database_url=_db(tmp_path))
    upgrade(_db(tmp_path))
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz", headers=_admin(client)).json()["study"] == "pilot-1"


def test_static_files_are_served(tmp_path: Path) -> None:
    with TestClient(create_app(Settings(env="test", database_url=_db(tmp_path)))) as client:
        response = client.get("/static/style.css")
    assert response.status_code == 200
    assert "text/css" in response.headers["content-type"]


def test_bad_study_file_stops_create_app(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_text('id = "x-1"\nname = "X"\nmaps = ["open"]\nconditions = ["magic"]\n')
    with pytest.raises(StudyConfigError, match=r"study\.toml: conditions\.0: unknown condition"):
        create_app(Settings(env="test", study_file=study))


def test_missing_study_file_stops_create_app(tmp_path: Path) -> None:
    with pytest.raises(StudyConfigError, match="cannot read the study file"):
        create_app(Settings(env="test", study_file=tmp_path / "absent.toml"))
