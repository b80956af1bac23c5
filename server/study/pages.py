"""The participant's page: one HTML page that the study's ES modules drive (docs/game.md).

``GET /`` reads the recruiting platform's query parameters and renders
``templates/study.html`` with them: MTurk (``workerId``, ``assignmentId``, ``hitId``,
``turkSubmitTo``), Prolific (``PROLIFIC_PID``, ``STUDY_ID``, ``SESSION_ID``), or local
testing (``workerId`` and ``assignmentId`` only). An MTurk preview
(``assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE``) shows the task without a way to start it;
missing ids get a page that says which parameters are needed. The page itself talks to
the JSON API (api.py) and the websocket (ws.py); nothing here touches the database.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from server.deps import SettingsDep, StudyDep, TemplatesDep
from server.study.api import MAX_ANSWER_CHARS, PREVIEW_ASSIGNMENT
from server.study.identity import MAX_KEYS

router = APIRouter()

MAX_ID = 64  # the API's limits: every external id
MAX_URL = 200  # and turkSubmitTo


def launch_params(query: dict[str, str]) -> dict[str, Any]:
    """The platform and ids a participant's link carries; ``missing`` lists what is absent.

    Empty values count as absent; values are passed on as they are (the template escapes
    them, the API validates them).
    """

    def get(name: str) -> str | None:
        value = query.get(name, "").strip()
        return value or None

    if get("PROLIFIC_PID") or get("STUDY_ID") or get("SESSION_ID"):
        ids = {
            "worker_id": get("PROLIFIC_PID"),
            "assignment_id": get("SESSION_ID"),
            "hit_id": get("STUDY_ID"),
            "external_session_id": get("SESSION_ID"),
        }
        keys = {"PROLIFIC_PID": "worker_id", "STUDY_ID": "hit_id", "SESSION_ID": "assignment_id"}
        missing = [name for name, key in keys.items() if not ids[key]]
        return {"platform": "prolific", **ids, "turk_submit_to": None, "missing": missing}
    assignment = get("assignmentId")
    if assignment == PREVIEW_ASSIGNMENT:
        return {
            "platform": "mturk",
            "preview": True,
            "worker_id": None,
            "assignment_id": assignment,
            "hit_id": get("hitId"),
            "external_session_id": None,
            "turk_submit_to": get("turkSubmitTo"),
            "missing": [],
        }
    mturk = bool(get("hitId") or get("turkSubmitTo"))
    ids = {
        "worker_id": get("workerId"),
        "assignment_id": assignment,
        "hit_id": get("hitId"),
        "external_session_id": None,
    }
    needed = ["workerId", "assignmentId"] + (["hitId", "turkSubmitTo"] if mturk else [])
    values = {
        "workerId": ids["worker_id"],
        "assignmentId": assignment,
        "hitId": get("hitId"),
        "turkSubmitTo": get("turkSubmitTo"),
    }
    missing = [name for name in needed if not values[name]]
    platform = "mturk" if mturk else "local"
    return {"platform": platform, **ids, "turk_submit_to": get("turkSubmitTo"), "missing": missing}


@router.get(
    "/",
    response_class=HTMLResponse,
    responses={400: {"description": "ids missing or too long: a page that names them"}},
)
def study_page(
    request: Request, study: StudyDep, settings: SettingsDep, templates: TemplatesDep
) -> HTMLResponse:
    """The study page; 400 with a page naming the parameters when ids are missing. Its
    data carries the server's limits that the page's scripts follow (``limits``), so that
    each is set in one place."""
    launch = launch_params(dict(request.query_params))
    launch.setdefault("preview", False)
    too_long = [
        k
        for k, v in launch.items()
        if isinstance(v, str) and len(v) > (MAX_URL if k == "turk_submit_to" else MAX_ID)
    ]
    context = {
        "study": study,
        "launch": launch,
        "too_long": too_long,
        "page": {
            "launch": launch,
            "study": {
                "id": study.id,
                "name": study.name,
                "practice_trials": study.practice_trials,
                "trials_per_participant": study.trials_per_participant,
                "trials": study.practice_trials + study.trials_per_participant,
                "refresh_policy": study.refresh_policy,
                "payment": study.payment.model_dump(),
                "attention": study.attention.model_dump(),
            },
            "limits": {
                "min_key_interval_ms": settings.min_key_interval_ms,
                "max_resume_keys": MAX_KEYS,
                "max_answer_chars": MAX_ANSWER_CHARS,
            },
        },
    }
    if launch["missing"] or too_long:
        return templates.TemplateResponse(request, "missing.html", context, status_code=400)
    return templates.TemplateResponse(request, "study.html", context)
