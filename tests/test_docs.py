"""Documentation that must not fall behind the code (the datasette rule)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from server.cli import _build_parser
from server.engine.families import FAMILIES
from server.engine.features import DEFAULT_FEATURES
from server.engine.maps import bundled_maps
from server.engine.users import POPULATIONS

DOCS = Path(__file__).resolve().parent.parent / "docs"


def test_every_cli_option_is_documented() -> None:
    text = (DOCS / "cli.md").read_text()
    _, commands = _build_parser()
    for name, parser in commands.items():
        assert f"`assistlab {name}" in text
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            for flag in action.option_strings:
                assert f"`{flag}" in text, f"{name} {flag} is not in docs/cli.md"


def test_every_population_feature_and_map_is_documented() -> None:
    users = (DOCS / "users.md").read_text()
    for name in POPULATIONS:
        assert f"| `{name}` |" in users, name
    engine = (DOCS / "engine.md").read_text()
    for name in DEFAULT_FEATURES:
        if "[" in name:  # a family's member: its family's row
            assert f"| `{name.partition('[')[0]}[" in engine, name
        else:
            assert f"| `{name}` |" in engine, name
    for family in FAMILIES:
        assert f"| `{family}[" in engine, family
    maps = (DOCS / "maps.md").read_text()
    for name in bundled_maps():
        assert f"`{name}`" in maps, name


def test_every_setting_and_study_field_is_documented() -> None:
    from server.config import ENV_PREFIX, Settings
    from server.study.config import StudyConfig

    settings = (DOCS / "settings.md").read_text()
    for name in Settings.model_fields:
        assert f"| `{name}` | `{ENV_PREFIX}{name.upper()}`" in settings, name
    study = (DOCS / "study-config.md").read_text()
    for name in StudyConfig.model_fields:
        assert f"| `{name}` |" in study, name


def test_every_database_column_is_documented() -> None:
    from server.study.models.base import Base

    text = (DOCS / "data.md").read_text()
    for table in Base.metadata.sorted_tables:
        heading = f"## `{table.name}`"
        assert heading in text, f"table {table.name} is not in docs/data.md"
        section = text.split(heading, 1)[1].split("\n## ", 1)[0]
        for column in table.columns:
            assert f"| `{column.name}` |" in section, f"{table.name}.{column.name}"


def test_every_settings_default_in_the_docs_is_the_code_default() -> None:
    """The Default column of docs/settings.md: `value` as the code has it, or "unset"."""
    from server.config import Settings

    rows = {}
    for line in (DOCS / "settings.md").read_text().splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if line.startswith("| `") and len(cells) >= 3:
            rows[cells[0].strip("`")] = cells[2]
    for name, field in Settings.model_fields.items():
        documented = rows.get(name)
        code = "unset" if field.default is None else f"`{field.default}`"
        assert documented == code, (
            f"docs/settings.md says the default of {name} is {documented}; server/config.py "
            f"has {code}: fix the Default cell"
        )


def test_every_route_and_field_of_the_participant_api_is_documented() -> None:
    """docs/api.md's first part: a `### METHOD /api/...` section per route, and a table
    row per field of every request and response body."""
    import typing

    from fastapi.routing import APIRoute
    from pydantic import BaseModel

    from server.study.api import router

    router_module = "server.study.api"
    text = (DOCS / "api.md").read_text().split("\n# The admin API\n", 1)[0]
    routes = [r for r in router.routes if isinstance(r, APIRoute)]
    assert len(routes) >= 5
    for route in routes:
        for method in route.methods or ():
            assert f"### `{method} {route.path}`" in text, (
                f"docs/api.md has no section '### `{method} {route.path}`'"
            )
        hints = typing.get_type_hints(route.endpoint)
        models = [  # the bodies (not the study and settings the route depends on)
            t
            for t in hints.values()
            if isinstance(t, type) and issubclass(t, BaseModel) and t.__module__ == router_module
        ]
        for model in models:
            for name in model.model_fields:
                assert f"| `{name}` |" in text, (
                    f"docs/api.md documents no field `{name}` of {model.__name__} "
                    f"({route.path}): add a table row for it"
                )


def test_the_feature_memory_defaults_in_the_docs_are_the_engine_s() -> None:
    """``FeatureSet().memory`` may change: the docs of --memory and feature_memory follow."""
    from server.engine.featureset import FeatureSet
    from server.study.config import StudyConfig

    k = FeatureSet().memory
    assert f"| `--memory K` | {k} |" in (DOCS / "cli.md").read_text()
    study = (DOCS / "study-config.md").read_text()
    assert f"| `feature_memory` | integer 1..3 | `{k}` |" in study
    assert StudyConfig.model_fields["feature_memory"].default == k
    default = StudyConfig.model_fields["features"].default
    assert f"| `features` | list of strings, at least one | `{json.dumps(default)}` |" in study
