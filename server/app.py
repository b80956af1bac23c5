"""The app factory: settings and study in, a FastAPI app out.

``create_app`` validates the study file before anything starts, so a bad file raises
:class:`~server.study.config.StudyConfigError` from the call itself and
``assistlab serve`` can print its one-line message. The lifespan owns what lives as long
as the process: the database engine (``app.state.engine``) and background jobs.
"""

from __future__ import annotations

import sys
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import jinja2
from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.concurrency import run_in_threadpool

from server import __version__
from server.admin.api import router as admin_api_router
from server.admin.auth import ReadDep
from server.admin.console import router as console_router
from server.admin.export_api import router as export_router
from server.config import Settings, get_settings
from server.db import current_revision_of, ping
from server.deps import StudyDep
from server.observability import Health, exposition, health_response, install
from server.plugins import load_plugins
from server.runtime import Database, Runtime
from server.security import JoinLimiter, RequestGuard, SecurityHeaders, validation_error
from server.study.api import router as api_router
from server.study.claims import Sockets
from server.study.config import StudyConfig, demo_study, load_study
from server.study.game import Game
from server.study.pages import router as pages_router
from server.study.play import EngineCache
from server.study.service import ensure_study
from server.study.writer import StepWriter
from server.study.ws import router as ws_router
from server.training.hotswap import ActiveModels
from server.training.trainer import Trainer

ROOT = Path(__file__).resolve().parent.parent
STATIC_DIR = ROOT / "static"
TEMPLATES_DIR = ROOT / "templates"

router = APIRouter()
GIL_SWITCH_SECONDS = 0.0005


@router.get(
    "/healthz",
    response_model=None,
    responses={
        200: {"model": Health, "description": "up; details only with an admin credential"},
        401: {"description": "a bearer token that is unknown or revoked"},
        503: {"model": Health, "description": "the database does not answer or refuses writes"},
    },
)
def healthz(request: Request, study: StudyDep) -> JSONResponse:
    """``{"status": "ok"}`` if the database answers a read and takes a write (503 and
    ``unavailable`` if not); with an admin credential also the study, version, database
    (its URL without the password, each check's result and timing) and served ``models``
    (docs/monitoring.md)."""
    return health_response(request, study)


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {"content": {"text/plain": {}}, "description": "Prometheus' text format"},
        401: {"description": "no admin credential, or a wrong one"},
    },
)
def metrics(_principal: ReadDep) -> Response:
    """Prometheus metrics of every app process (docs/monitoring.md); needs an admin
    credential (scope read is enough)."""
    body, content_type = exposition()
    return Response(body, media_type=content_type)


def asset_url(public_url: str | None) -> Callable[..., str]:
    """The templates' ``url_for``: a path from the root (``/static/study.js``), never
    built from the request's ``Host`` header (which a client chooses); under
    ``public_url``, that URL's origin and path in front."""
    prefix = (public_url or "").rstrip("/")

    @jinja2.pass_context
    def url_for(context: dict[str, Any], name: str, /, **path_params: Any) -> str:
        request: Request = context["request"]
        return prefix + str(request.app.url_path_for(name, **path_params))

    return url_for


def study_openapi(app: FastAPI, study: StudyConfig) -> dict[str, Any]:
    """FastAPI's schema, with the survey's answers as this study asks them: one property
    per item (a Likert rating from 1 to its scale, or text of at most 2,000 characters)
    and no others, so that a client (or schemathesis) sees the real item ids."""
    if app.openapi_schema is None:
        schema = FastAPI.openapi(app)
        answers = schema["components"]["schemas"]["SurveyRequest"]["properties"]["answers"]
        answers.pop("additionalProperties", None)
        answers["properties"] = {
            item.id: (
                {"type": "integer", "minimum": 1, "maximum": item.scale or 7}
                if item.kind == "likert"
                else {"type": "string", "maxLength": 2000}
            )
            for item in study.survey
        }
        answers["additionalProperties"] = False
        answers["description"] = (
            "item id -> answer; the items asked depend on the participant's condition "
            "(GET /api/me lists them)"
        )
    return app.openapi_schema or schema


def load_configured_study(settings: Settings) -> StudyConfig:
    """The study ``settings`` name: its file, or the bundled demo when it names none."""
    return demo_study() if settings.study_file is None else load_study(settings.study_file)


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    # One Database (two pools) per process. Migrations are not run here: with several
    # app processes they would race; `assistlab serve` runs them once before.
    runtime: Runtime = app.state.runtime
    settings, study = runtime.settings, runtime.study
    # The keypress writer's thread gives up the GIL at every database call; at the
    # default 5 ms switch interval, a busy event loop made it wait up to 5 ms to get it
    # back each time (acks seconds late under load). docs/performance.md has the figures.
    sys.setswitchinterval(GIL_SWITCH_SECONDS)
    db = Database(settings.database_url, synchronous=settings.sqlite_synchronous)
    runtime.db = db
    # The older names, for the admin routes and the tests that read them.
    app.state.engine, app.state.sessions = db.engine, db.sessions
    app.state.read_sessions = db.read_sessions  # long or frequent reads: never SQLite's lock
    background: list[ActiveModels | Trainer | StepWriter | Sockets | Game] = []
    if ping(db.engine)[0] and current_revision_of(db.engine) is not None:
        # the study's row and its prior model (version 0), once per database
        with db.write() as s:
            ensure_study(s, study)
        models = ActiveModels(
            db.read_sessions,
            study,
            runtime.engines,
            poll_seconds=settings.model_poll_seconds,
            database_url=settings.database_url,
        )
        await run_in_threadpool(models.refresh)  # warm before the first keypress
        models.start()
        runtime.models = app.state.models = models
        background.append(models)
        writer = StepWriter(
            db, batch_ms=settings.write_batch_ms, batch_rows=settings.write_batch_rows
        )
        writer.start()
        background.append(writer)
        sockets = Sockets(settings.max_sockets_per_participant)
        sockets.watch(db, settings.claim_poll_seconds)
        background.append(sockets)
        runtime.game = Game(db, study, runtime.engines, settings, writer, sockets)
        background.append(runtime.game)
        if settings.trainer == "embedded":
            trainer = Trainer(
                settings.database_url,
                study,
                executor="process",  # the fit never competes with keypresses for the GIL
                lease_seconds=settings.trainer_lease_seconds,
                poll_seconds=settings.trainer_poll_seconds,
                engine=db.engine,
            )
            trainer.start()
            runtime.trainer = app.state.trainer = trainer
            background.append(trainer)
    try:
        yield
    finally:
        runtime.game = None
        for job in reversed(background):  # the writer stores what is pending as it stops
            await run_in_threadpool(job.stop)
        db.dispose()
        runtime.db = None
        app.state.engine = None


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; raises StudyConfigError for a bad study file, before it starts."""
    settings = settings if settings is not None else get_settings()
    load_plugins()  # the lab's features and users (entry points), once per process
    study = load_configured_study(settings)
    # No Swagger UI or ReDoc (they load scripts from a CDN onto the study's origin, which
    # the content security policy forbids); the schema itself only outside production.
    app = FastAPI(
        title="assistlab",
        version=__version__,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None if settings.env == "production" else "/openapi.json",
    )
    app.openapi = lambda: study_openapi(app, study)  # type: ignore[method-assign]
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_middleware(
        RequestGuard,
        max_body_bytes=settings.max_body_bytes,
        body_timeout_seconds=settings.body_timeout_seconds,
    )
    app.add_middleware(SecurityHeaders)  # the outermost: the guard's answers get them too
    app.state.join_limiter = (
        None if settings.join_rate_limit == "off" else JoinLimiter(settings.join_rate_limit)
    )
    # Set here, not in the lifespan, so they are there even before start-up runs.
    app.state.settings = settings
    app.state.study = study
    app.state.engine = None
    app.state.models = None  # the hot-swap watcher (server/training/hotswap.py), at start-up
    app.state.trainer = None  # the embedded trainer, unless settings.trainer is "off"
    app.state.templates = templates = Jinja2Templates(directory=TEMPLATES_DIR)
    templates.env.globals["url_for"] = asset_url(settings.public_url)
    app.state.engines = EngineCache(study)  # per-process engine objects (server/study/play.py)
    app.state.runtime = Runtime(settings, study, app.state.engines)
    install(app)  # access timing, log filters and secrets, the health check (observability)
    app.include_router(router)
    app.include_router(ws_router)
    app.include_router(api_router)
    app.include_router(pages_router)
    app.include_router(admin_api_router)
    app.include_router(export_router)
    app.include_router(console_router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
