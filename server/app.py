"""The app factory: settings and study in, a FastAPI app out.

``create_app`` validates the study file before anything starts, so a bad file raises
:class:`~server.study.config.StudyConfigError` from the call itself and
``assistlab serve`` can print its one-line message. The lifespan owns what lives as long
as the process, its :class:`~server.runtime.Runtime` (``app.state.runtime``, the only
thing ``app.state`` holds): the database and the background jobs.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import jinja2
from fastapi import APIRouter, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.concurrency import run_in_threadpool

from server import __version__
from server.admin.api import router as admin_api_router
from server.admin.auth import ReadDep, require_read
from server.admin.console import router as console_router
from server.admin.export_api import router as export_router
from server.admin.sessions import COOKIE_NAME
from server.admin.tokens import Principal
from server.config import Settings, get_settings
from server.deps import StudyDep
from server.health import Health, health_body
from server.observability import exposition, install
from server.plugins import load_plugins
from server.runtime import Runtime
from server.security import JoinLimiter, RequestGuard, SecurityHeaders, validation_error
from server.study.api import router as api_router
from server.study.config import StudyConfig, demo_study, load_study
from server.study.pages import router as pages_router
from server.study.ws import router as ws_router

ROOT = Path(__file__).resolve().parent.parent
STATIC_DIR = ROOT / "static"
TEMPLATES_DIR = ROOT / "templates"

logger = logging.getLogger(__name__)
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
    runtime: Runtime = request.app.state.runtime
    principal = _principal(request)
    result = runtime.health.result(runtime.db, playing=runtime.game is not None)
    code = 200 if result.ok else 503
    if principal is None:
        return JSONResponse({"status": "ok" if result.ok else "unavailable"}, status_code=code)
    body = health_body(
        result,
        study_id=study.id,
        version=__version__,
        db=runtime.db,
        database_url=runtime.settings.database_url,
        models=runtime.models.versions() if runtime.models is not None else None,
    )
    return JSONResponse(body.model_dump(), status_code=code)


def _principal(request: Request) -> Principal | None:
    """The admin credential of the request: None without one, or when the database
    cannot tell (then the public answer); 401 for a wrong bearer token."""
    bearer = request.headers.get("authorization")
    if not bearer and not request.cookies.get(COOKIE_NAME):
        return None
    try:
        return require_read(request)
    except HTTPException:
        if bearer:
            raise  # a wrong token says so; a stale console cookie is just the public
        return None
    except Exception:  # the database is away: nobody can be checked
        logger.debug("health check: the credential could not be checked", exc_info=True)
        return None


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
    runtime: Runtime = app.state.runtime
    # The keypress writer's thread gives up the GIL at every database call; at the
    # default 5 ms switch interval, a busy event loop made it wait up to 5 ms to get it
    # back each time (acks seconds late under load). docs/performance.md has the figures.
    sys.setswitchinterval(GIL_SWITCH_SECONDS)
    # One Database (two pools) per process, and the jobs of an app process
    # (server/runtime.py); in the thread pool: warming the models takes a while.
    await run_in_threadpool(runtime.open, "app")
    try:
        yield
    finally:
        await run_in_threadpool(runtime.close)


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
    # app.state holds the runtime alone (server/runtime.py), set here so that it is
    # there before start-up runs; its database and jobs open in the lifespan.
    runtime = app.state.runtime = Runtime(settings, study)
    runtime.join_limiter = (
        None if settings.join_rate_limit == "off" else JoinLimiter(settings.join_rate_limit)
    )
    runtime.templates = Jinja2Templates(directory=TEMPLATES_DIR)
    runtime.templates.env.globals["url_for"] = asset_url(settings.public_url)
    install(app, settings)  # access timing, log filters and secrets (observability)
    app.include_router(router)
    app.include_router(ws_router)
    app.include_router(api_router)
    app.include_router(pages_router)
    app.include_router(admin_api_router)
    app.include_router(export_router)
    app.include_router(console_router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
