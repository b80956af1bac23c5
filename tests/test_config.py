"""Settings: read from the environment, placeholder secrets refused in production."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from pydantic import ValidationError

from server.config import PLACEHOLDER_SECRET, Settings, get_settings

STRONG_KEY = "kq3-Vb9_Zx1pLm7Nw5Rt2Hy8Jd4Gf6Sc0"  # 32 characters, 32 different


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in [f"ASSISTLAB_{f.upper()}" for f in Settings.model_fields] + ["DATABASE_URL"]:
        monkeypatch.delenv(name, raising=False)
    get_settings.cache_clear()


def test_defaults() -> None:
    s = Settings()
    assert s.env == "development"
    assert s.database_url == "sqlite:///./assistlab.db"
    assert s.secret_key == PLACEHOLDER_SECRET
    assert s.study_file is None
    assert (s.host, s.port, s.workers) == ("127.0.0.1", 8000, 1)
    assert (s.max_frame_bytes, s.min_key_interval_ms, s.public_url) == (4096, 30, None)


def test_prefixed_database_url(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ASSISTLAB_DATABASE_URL", "sqlite:///prefixed.db")
    assert Settings().database_url == "sqlite:///prefixed.db"


def test_plain_database_url(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DATABASE_URL", "postgresql+psycopg://u:p@localhost/db")
    assert Settings().database_url == "postgresql+psycopg://u:p@localhost/db"


def test_prefixed_database_url_wins(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DATABASE_URL", "sqlite:///plain.db")
    monkeypatch.setenv("ASSISTLAB_DATABASE_URL", "sqlite:///prefixed.db")
    assert Settings().database_url == "sqlite:///prefixed.db"


def test_other_fields_from_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("ASSISTLAB_PORT", "9001")
    monkeypatch.setenv("ASSISTLAB_STUDY_FILE", str(tmp_path / "study.toml"))
    monkeypatch.setenv("ASSISTLAB_ENV", "test")
    s = Settings()
    assert (s.port, s.study_file, s.env) == (9001, tmp_path / "study.toml", "test")


def test_empty_variable_means_unset(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ASSISTLAB_STUDY_FILE", "")
    assert Settings().study_file is None


def test_constructor_overrides_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ASSISTLAB_DATABASE_URL", "sqlite:///env.db")
    assert Settings(database_url="sqlite:///arg.db").database_url == "sqlite:///arg.db"


@pytest.mark.parametrize("key", [PLACEHOLDER_SECRET, "x" * 31, " " * 32, "a" * 32, "ab" * 40])
def test_weak_secret_refused_in_production(key: str) -> None:
    with pytest.raises(ValidationError, match="ASSISTLAB_SECRET_KEY") as info:
        Settings(env="production", secret_key=key)
    if key != PLACEHOLDER_SECRET:
        assert key not in str(info.value)  # a real (if short) key stays out of logs


def test_placeholder_refused_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ASSISTLAB_ENV", "production")
    with pytest.raises(ValidationError, match="ASSISTLAB_SECRET_KEY"):
        Settings()
    monkeypatch.setenv("ASSISTLAB_SECRET_KEY", STRONG_KEY)
    assert Settings().secret_key == STRONG_KEY


@pytest.mark.parametrize("env", ["development", "test"])
def test_placeholder_accepted_outside_production(env: str) -> None:
    assert Settings(env=env).secret_key == PLACEHOLDER_SECRET  # type: ignore[arg-type]


def test_secret_not_in_repr() -> None:
    assert STRONG_KEY not in repr(Settings(secret_key=STRONG_KEY))


def test_unknown_env_refused() -> None:
    with pytest.raises(ValidationError, match="env"):
        Settings(env="staging")  # type: ignore[arg-type]


def test_get_settings_is_cached(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ASSISTLAB_PORT", "8123")
    first = get_settings()
    monkeypatch.setenv("ASSISTLAB_PORT", "8124")
    assert get_settings() is first
    assert first.port == 8123
    get_settings.cache_clear()


def test_environ_gives_every_setting_back(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """What `assistlab serve --workers N` hands its worker processes: each of them, built
    from that environment alone, has the settings the command resolved, every field (no
    hand-kept list that a new setting could be missing from)."""
    changed = Settings(
        database_url=f"sqlite:///{tmp_path / 'w.db'}",
        study_file=tmp_path / "study.toml",
        host="0.0.0.0",
        port=8123,
        workers=3,
        header_timeout_seconds=7.5,
        max_header_bytes=9000,
        log_format="json",
        join_rate_limit="off",
        trainer="off",
        sqlite_synchronous="full",
        min_key_interval_ms=0,
        admin_token="al_write",
        prolific_api_token="prolific-token",
    )
    for name in list(os.environ):
        if name.startswith("ASSISTLAB_") or name == "DATABASE_URL":
            monkeypatch.delenv(name)
    environ = changed.environ()
    assert set(environ) == {f"ASSISTLAB_{n.upper()}" for n in Settings.model_fields} - {
        f"ASSISTLAB_{n.upper()}" for n in Settings.model_fields if getattr(changed, n) is None
    }
    for name, value in environ.items():
        monkeypatch.setenv(name, value)
    assert Settings() == changed


def test_the_commands_credentials_are_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    """The tokens the commands read are settings like any other, under Prolific's own
    variable name too, and never in a repr or a log line."""
    monkeypatch.setenv("PROLIFIC_API_TOKEN", "from-prolific")
    monkeypatch.setenv("ASSISTLAB_ADMIN_TOKEN", "al_abc")
    settings = Settings()
    assert settings.prolific_api_token is not None
    assert settings.prolific_api_token.get_secret_value() == "from-prolific"
    assert settings.admin_token is not None
    assert settings.admin_token.get_secret_value() == "al_abc"
    assert "from-prolific" not in repr(settings)
    assert "al_abc" not in repr(settings)
    monkeypatch.setenv("ASSISTLAB_PROLIFIC_API_TOKEN", "ours")
    assert Settings().prolific_api_token.get_secret_value() == "ours"  # type: ignore[union-attr]


def test_typed_ahead_defaults_and_the_unsafe_pair_is_refused() -> None:
    from server.study.config import StudyConfigError, parse_study

    base = 'id = "st"\nname = "S"\nmaps = ["tiny"]\nconditions = ["direct", "learned"]\n'
    study = parse_study(base, source="study.toml")
    assert (study.typed_ahead, study.reaction_ms, study.training.unseen) == (
        "price",
        250.0,
        "perceived",
    )
    with pytest.raises(StudyConfigError, match="typed_ahead = 'apply' with"):
        parse_study(base + 'typed_ahead = "apply"\n', source="study.toml")
    ok = parse_study(
        base + 'typed_ahead = "apply"\n[training]\nunseen = "response"\n', source="study.toml"
    )
    assert ok.typed_ahead == "apply"
    with pytest.raises(StudyConfigError, match="typed_ahead"):
        parse_study(base + 'typed_ahead = "later"\n', source="study.toml")
    with pytest.raises(StudyConfigError, match="reaction_ms"):
        parse_study(base + "reaction_ms = -1\n", source="study.toml")
    # a study with no assisting condition has nothing to guard
    assert (
        parse_study(
            base.replace('"direct", "learned"', '"direct"') + 'typed_ahead = "apply"\n',
            source="study.toml",
        ).typed_ahead
        == "apply"
    )
