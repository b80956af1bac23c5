"""Dependencies as named aliases: a route asks for ``SettingsDep``, never for the globals.

Everything here reads from ``request.app.state``, filled by :func:`server.app.create_app`,
so a test's ``create_app(Settings(...))`` is what its routes see.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.templating import Jinja2Templates

from server.config import Settings
from server.study.config import StudyConfig


def get_app_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_study(request: Request) -> StudyConfig:
    study: StudyConfig = request.app.state.study
    return study


def get_templates(request: Request) -> Jinja2Templates:
    templates: Jinja2Templates = request.app.state.templates
    return templates


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
StudyDep = Annotated[StudyConfig, Depends(get_study)]
TemplatesDep = Annotated[Jinja2Templates, Depends(get_templates)]
