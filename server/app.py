"""The app factory: settings and study in, a FastAPI app out.

``create_app`` validates the study file before anything starts, so a bad file raises
:class:`~server.study.config.StudyConfigError` from the call itself and
``assistlab serve`` can print its one-line message. The lifespan owns what lives as long
as the process: the database engine (``app.state.engine``) and background jobs.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from pydantic import BaseModel

from server import __version__
from server.admin.api import router as admin_api_router
from server.admin.console import router as console_router
from server.admin.export_api import router as export_router
from server.config import Settings, get_settings
from server.db import current_revision_of, make_engine, ping, session_factory
from server.deps import StudyDep
from server.study.api import router as api_router
from server.study.config import StudyConfig, demo_study, load_study
from server.study.pages import router as pages_router
from server.study.play import EngineCache
from server.study.service import ensure_study
from server.study.ws import router as ws_router

ROOT = Path(__file__).resolve().parent.parent
STATIC_DIR = ROOT / "static"
TEMPLATES_DIR = ROOT / "templates"

router = APIRouter()


class Health(BaseModel):
    status: Literal["ok", "unavailable"]
    study: str
    version: str
    database: str


@router.get("/healthz", responses={503: {"model": Health}})
def healthz(request: Request, study: StudyDep) -> JSONResponse:
    """The process is up, serving ``study``, and its database answers (503 if not)."""
    ok, detail = ping(request.app.state.engine)
    body = Health(
        status="ok" if ok else "unavailable", study=study.id, version=__version__, database=detail
    )
    return JSONResponse(body.model_dump(), status_code=200 if ok else 503)


def load_configured_study(settings: Settings) -> StudyConfig:
    """The study ``settings`` name: its file, or the bundled demo when it names none."""
    return demo_study() if settings.study_file is None else load_study(settings.study_file)


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    # One engine (a connection pool) per process. Migrations are not run here: with
    # several app processes they would race; `assistlab serve` runs them once before.
    engine = make_engine(app.state.settings.database_url)
    app.state.engine = engine
    app.state.sessions = session_factory(engine)
    if ping(engine)[0] and current_revision_of(engine) is not None:
        # the study's row and its prior model (version 0), once per database
        with app.state.sessions() as s:
            ensure_study(s, app.state.study)
            s.commit()
    try:
        yield
    finally:
        engine.dispose()
        app.state.engine = None


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; raises StudyConfigError for a bad study file, before it starts."""
    settings = settings if settings is not None else get_settings()
    study = load_configured_study(settings)
    app = FastAPI(title="assistlab", version=__version__, lifespan=lifespan)
    # Set here, not in the lifespan, so they are there even before start-up runs.
    app.state.settings = settings
    app.state.study = study
    app.state.engine = None
    app.state.templates = Jinja2Templates(directory=TEMPLATES_DIR)
    app.state.engines = EngineCache(study)  # per-process engine objects (server/study/play.py)
    app.state.live_sockets = {}  # participant id -> its live game Connection (server/study/ws.py)
    app.include_router(router)
    app.include_router(ws_router)
    app.include_router(api_router)
    app.include_router(pages_router)
    app.include_router(admin_api_router)
    app.include_router(export_router)
    app.include_router(console_router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
