"""The app factory: /healthz, static files, and a bad study file stopping start-up."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server import __version__
from server.app import create_app
from server.config import Settings
from server.db import upgrade
from server.study.config import StudyConfigError


def _db(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'app.db'}"


def test_healthz_reports_the_demo_study_and_the_database(tmp_path: Path) -> None:
    settings = Settings(env="test", study_file=None, database_url=_db(tmp_path))
    with TestClient(create_app(settings)) as client:
        response = client.get("/healthz")
    assert response.status_code == 200
    assert response.json() == {
        "status": "ok",
        "study": "demo",
        "version": __version__,
        "database": "ok",
        "models": None,  # not migrated: nothing is served yet
    }


def test_healthz_reports_the_model_versions_this_process_serves(tmp_path: Path) -> None:
    upgrade(_db(tmp_path))
    settings = Settings(env="test", database_url=_db(tmp_path), trainer="off")
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").json()["models"] == {"prior": 0, "learned": None}


def test_healthz_is_503_when_the_database_does_not_answer(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'no' / 'such' / 'dir' / 'x.db'}"
    with TestClient(create_app(Settings(env="test", database_url=url))) as client:
        response = client.get("/healthz")
    assert response.status_code == 503
    body = response.json()
    assert body["status"] == "unavailable"
    assert "OperationalError" in body["database"]


def test_state_holds_settings_study_and_engine(tmp_path: Path) -> None:
    settings = Settings(env="test", database_url=_db(tmp_path))
    app = create_app(settings)
    with TestClient(app):
        assert app.state.settings is settings
        assert app.state.study.id == "demo"
        assert app.state.engine is not None
    assert app.state.engine is None  # disposed when the app stops


def test_configured_study_file(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_text('id = "pilot-1"\nname = "Pilot"\nmaps = ["tiny"]\nconditions = ["direct"]\n')
    settings = Settings(env="test", study_file=study, database_url=_db(tmp_path))
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").json()["study"] == "pilot-1"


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
