"""Dependencies as named aliases: a route asks for ``SettingsDep``, never for the globals.

Everything here reads from ``request.app.state.runtime`` (the one thing ``app.state``
holds), made by :func:`server.app.create_app`, so a test's ``create_app(Settings(...))``
is what its routes see.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Annotated

from fastapi import Depends, Request
from fastapi.templating import Jinja2Templates
from sqlalchemy.orm import Session

from server.config import Settings
from server.runtime import Runtime
from server.study.config import StudyConfig


def runtime_of(request: Request) -> Runtime:
    """The app's runtime (``app.state`` holds nothing else: server/runtime.py)."""
    runtime: Runtime = request.app.state.runtime
    return runtime


def get_app_settings(request: Request) -> Settings:
    return runtime_of(request).settings


def get_study(request: Request) -> StudyConfig:
    return runtime_of(request).study


def get_templates(request: Request) -> Jinja2Templates:
    templates = runtime_of(request).templates
    if templates is None:
        raise RuntimeError("the runtime has no templates: it was not made by create_app")
    return templates


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
StudyDep = Annotated[StudyConfig, Depends(get_study)]
TemplatesDep = Annotated[Jinja2Templates, Depends(get_templates)]


@contextmanager
def transaction(request: Request) -> Iterator[Session]:
    """One unit of work (:meth:`server.db.Database.write`), committed when the block
    ends (rolled back on an exception).

    Deliberately a block inside the route, not a yield dependency: a dependency's
    teardown runs in another hop through the thread pool, and with the pool full of
    requests waiting for SQLite's write lock, the lock holder could not get a thread to
    commit (50 bots deadlocked a server that way). It also commits before the response
    is sent, so a client acting at once on a 201 finds its row.
    """
    with runtime_of(request).database().write() as session:
        yield session


@contextmanager
def reading(request: Request) -> Iterator[Session]:
    """A read (never SQLite's write lock: a status check does not queue behind keys)."""
    with runtime_of(request).database().read() as session:
        yield session
