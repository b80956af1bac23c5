"""The participant's HTTP API: join, consent, answer the survey, submit (and the input
log of a page whose game socket is gone).

The pages call it from the browser and the headless bots call it over HTTP; the game
itself runs over the websocket (ws.py). Routes parse, call one service function in one
transaction, and serialise; the session is bound by the bearer token.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal
from urllib.parse import urlsplit

from fastapi import APIRouter, Header, HTTPException, Request
from pydantic import BaseModel, Field
from sqlalchemy.orm import Session

from server.deps import SettingsDep, StudyDep, reading, transaction
from server.study import attention, identity
from server.study.claims import notify_claim
from server.study.comprehension import QUESTIONS, Question
from server.study.config import StudyConfig, SurveyItem
from server.study.models.study import Episode, Participant
from server.study.play import keydown_rows
from server.study.protocol import Inputs, Logged
from server.study.repository import Repository
from server.study.service import (
    AllocationError,
    BadTransition,
    NeedsProof,
    PlatformRefused,
    RepeatWorker,
    advance,
    allocate,
    authenticate,
)
from server.study.tokens import TokenError

router = APIRouter(prefix="/api")

Responses = dict[int | str, dict[str, Any]]
_401: Responses = {401: {"description": "no session token, or a bad, expired or retired one"}}
_409: Responses = {409: {"description": "not now: the participant's status does not allow it"}}
_404: Responses = {404: {"description": "the study has this turned off"}}

PREVIEW_ASSIGNMENT = "ASSIGNMENT_ID_NOT_AVAILABLE"
MAX_ANSWER_CHARS = 2000  # a text answer of the survey (the page's textarea is told it)
# Only MTurk's own hosts may receive the final form (turkSubmitTo comes from the query
# string, so anything else would let a link post a worker's assignment elsewhere).
MTURK_HOSTS = ("www.mturk.com", "workersandbox.mturk.com")


def authorized(session: Session, request: Request, authorization: str) -> Participant:
    """The participant of the bearer token in ``authorization``, else 401."""
    scheme, _, token = authorization.partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise HTTPException(401, "send the session token as 'Authorization: Bearer TOKEN'")
    try:
        return authenticate(session, token, request.app.state.runtime.settings.secret_key)
    except TokenError as exc:
        raise HTTPException(401, str(exc)) from exc


AuthHeader = Annotated[str, Header(alias="Authorization")]


class JoinRequest(BaseModel):
    platform: Literal["mturk", "prolific", "local", "bot"]
    """``local`` and ``bot`` only when the server does not run in production."""
    worker_id: str = Field(min_length=1, max_length=64)
    assignment_id: str = Field(min_length=1, max_length=64)
    hit_id: str | None = Field(default=None, max_length=64)
    external_session_id: str | None = Field(default=None, max_length=64)
    resume_keys: list[Annotated[str, Field(max_length=64)]] = Field(
        default=[], max_length=identity.MAX_KEYS
    )
    """The resume keys this browser holds for the worker id (from earlier joins' answers,
    or a recovery code): the proof a join again needs (docs/participants.md)."""
    new_key: str | None = Field(default=None, max_length=64)
    """A resume key this client proposes for a new place (20 to 64 URL-safe base64
    characters, random): kept by the client before it joins, so that a join repeated
    after a lost answer proves itself; the server makes one when it is absent."""


class Joined(BaseModel):
    token: str
    participant: str
    status: str
    resumed: bool
    trials: int
    worker_id: str
    """The worker id as the server normalised it (MTurk: trimmed, upper-case)."""
    assignment_id: str
    resume_key: str | None = None
    """A new attempt's resume key (the client's ``new_key`` when it proposed one): keep it
    (the page keeps it in localStorage) and send it in ``resume_keys`` to join this
    attempt again; given once, never on a resume."""


class Status(BaseModel):
    participant: str
    status: str


class Check(BaseModel):
    """The controls check: its questions and where the participant stands."""

    questions: list[Question]
    tries: int
    tries_left: int
    passed: bool


def _check(state: attention.CheckState | None) -> Check | None:
    if state is None:
        return None
    return Check(
        questions=list(QUESTIONS),
        tries=state.tries,
        tries_left=state.tries_left,
        passed=state.passed,
    )


class Me(Status):
    survey: list[SurveyItem]
    """The survey items this participant is asked, in order (by their condition)."""
    assisted: bool
    """The participant's condition may switch the robot's mode for them (not ``direct``)."""
    comprehension: Check | None = None
    """The controls check after the instructions; null when the study has none."""


class CheckRequest(BaseModel):
    answers: dict[str, int]
    """Question id -> the index of the chosen answer (from 0)."""


class CheckResult(BaseModel):
    passed: bool
    wrong: list[str]
    """The ids of the questions answered wrongly (or not at all)."""
    tries_left: int
    status: str
    """``screened_out`` after the last wrong try."""


class AbandonRequest(BaseModel):
    reason: Literal["idle"]
    idle_s: float = Field(default=0.0, ge=0, le=1e7)


class SurveyRequest(BaseModel):
    answers: dict[str, str | int]


class SubmitRequest(BaseModel):
    turk_submit_to: str | None = Field(default=None, max_length=200)


class Submitted(BaseModel):
    status: str
    mturk_action: str | None = None
    assignment_id: str | None = None
    completion_code: str | None = None
    redirect: str | None = None


JOIN_ERRORS: dict[int | str, dict[str, Any]] = {
    403: {"description": "a repeat worker proven by a resume key, or a refused platform"},
    409: {"description": "a preview, or a join again without the attempt's resume key"},
    422: {"description": "a malformed id or request"},
    429: {"description": "too many joins from this address (docs/settings.md)"},
}


@router.post("/join", status_code=201, responses=JOIN_ERRORS)
def join(body: JoinRequest, request: Request, study: StudyDep, settings: SettingsDep) -> Joined:
    """Allocate (or resume, with proof) a place; a preview cannot start, a proven repeat
    worker is refused (docs/participants.md)."""
    # A preview is refused before the limiter counts it: it allocates nothing and reads
    # no database (as cheap as a malformed body, which never reaches the route), and the
    # study page never sends one; only a client checking the refusal does (the bots).
    if body.assignment_id.strip().upper() == PREVIEW_ASSIGNMENT:
        raise HTTPException(409, "this is a preview: accept the HIT to start the task")
    limiter = request.app.state.runtime.join_limiter
    wait = limiter.hit(request.client.host if request.client else "") if limiter else None
    if wait is not None:
        raise HTTPException(
            429,
            f"too many joins from this address: try again in {wait:.0f} s",
            headers={"Retry-After": str(int(wait + 0.999))},
        )
    try:
        with transaction(request) as session:
            alloc = allocate(
                session,
                study,
                platform=body.platform,
                worker_id=body.worker_id,
                assignment_id=body.assignment_id,
                hit_id=body.hit_id,
                external_session_id=body.external_session_id,
                secret=settings.secret_key,
                resume_keys=body.resume_keys,
                new_key=body.new_key,
                development=settings.env != "production",
            )
            if alloc.resumed:  # the old token is retired: its game sockets must close
                notify_claim(session, alloc.participant.id)
    except NeedsProof as exc:
        raise HTTPException(409, str(exc)) from exc
    except PlatformRefused as exc:
        raise HTTPException(403, str(exc)) from exc
    except RepeatWorker as exc:
        raise HTTPException(403, str(exc)) from exc
    except AllocationError as exc:
        raise HTTPException(422, str(exc)) from exc
    p = alloc.participant
    return Joined(
        token=alloc.token,
        participant=p.id,
        status=p.status,
        resumed=alloc.resumed,
        trials=study.practice_trials + study.trials_per_participant,
        worker_id=p.worker_id,
        assignment_id=p.assignment_id,
        resume_key=alloc.resume_key,
    )


def _move(session: Session, participant: Participant, to: str) -> Status:
    try:
        advance(session, participant, to)
    except BadTransition as exc:
        raise HTTPException(409, str(exc)) from exc
    return Status(participant=participant.id, status=participant.status)


@router.post("/consent", responses={**_401, **_409})
def consent(request: Request, authorization: AuthHeader = "") -> Status:
    with transaction(request) as session:
        participant = authorized(session, request, authorization)
        if participant.status != "allocated":  # consenting twice (a reload) is harmless
            return Status(participant=participant.id, status=participant.status)
        return _move(session, participant, "consented")


@router.get("/me", responses=_401)
def me(request: Request, study: StudyDep, authorization: AuthHeader = "") -> Me:
    with reading(request) as session:
        participant = authorized(session, request, authorization)
        return Me(
            participant=participant.id,
            status=participant.status,
            survey=study.survey_for(participant.condition),
            assisted=any(c != "direct" for c in (participant.condition or "").split(",")),
            comprehension=_check(attention.check_state(session, study, participant)),
        )


@router.post("/comprehension", responses={**_401, **_404, **_409})
def check(
    body: CheckRequest, request: Request, study: StudyDep, authorization: AuthHeader = ""
) -> CheckResult:
    """Grade one try of the controls check; the last wrong try ends the participant's
    part (``screened_out``). Each try is stored as an event ``comprehension``."""
    if study.attention.comprehension_tries == 0:
        raise HTTPException(404, "this study has no controls check")
    with transaction(request) as session:
        participant = authorized(session, request, authorization)
        try:
            graded, left = attention.answer_check(session, study, participant, body.answers)
        except attention.NotNow as exc:
            raise HTTPException(409, str(exc)) from exc
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from exc
        return CheckResult(
            passed=graded.passed, wrong=graded.wrong, tries_left=left, status=participant.status
        )


@router.post("/abandon", responses={**_401, **_404, **_409})
def abandon(
    body: AbandonRequest, request: Request, study: StudyDep, authorization: AuthHeader = ""
) -> Status:
    """The page ends the participant's part after the study's idle timeout: the running
    trial ends ``abandoned`` and the participant becomes ``abandoned``."""
    if study.attention.idle_timeout_minutes == 0:
        raise HTTPException(404, "this study has no idle timeout")
    with transaction(request) as session:
        participant = authorized(session, request, authorization)
        try:
            attention.abandon_idle(session, participant, body.idle_s)
        except attention.NotNow as exc:
            raise HTTPException(409, str(exc)) from exc
        notify_claim(session, participant.id)  # its game socket stores nothing more
        return Status(participant=participant.id, status=participant.status)


class InputsRequest(Inputs):
    """The game socket's ``inputs`` frame, its ``type`` optional: keydowns of a page whose
    game stopped (docs/protocol.md, "The input log")."""

    type: Literal["inputs"] = "inputs"


@router.post("/inputs", responses={**_401, 404: {"description": "not this participant's episode"}})
def inputs(body: InputsRequest, request: Request, authorization: AuthHeader = "") -> Logged:
    """Store keydowns of the input log sent over HTTP: a page whose game stopped (another
    tab took over, the part ended) has no socket, and still logs the keys pressed on it.
    Answered like the socket's ``inputs``, by its ``logged``; a keydown stored already
    is kept as it was."""
    with transaction(request) as session:
        participant = authorized(session, request, authorization)
        episode = session.get(Episode, body.episode)
        if episode is None or episode.participant_id != participant.id:
            raise HTTPException(404, f"episode {body.episode!r} is not one of this participant's")
        Repository(session).insert_keydowns(keydown_rows(body))
    return Logged(episode=body.episode, first=body.first, last=body.first + len(body.keys) - 1)


def _check_answers(
    study: StudyConfig, condition: str | None, answers: dict[str, str | int]
) -> dict[str, str]:
    asked = {item.id: item for item in study.survey_for(condition)}
    unknown = sorted(set(answers) - {item.id for item in study.survey})
    if unknown:
        raise HTTPException(422, f"unknown survey items {unknown}; valid: {sorted(asked)}")
    not_asked = sorted(set(answers) - set(asked))
    if not_asked:
        raise HTTPException(
            422,
            f"survey items {not_asked} are not asked under this participant's condition "
            f"({condition}); asked: {sorted(asked)}",
        )
    out: dict[str, str] = {}
    for key, value in answers.items():
        item = asked[key]
        if item.kind == "likert":
            scale = item.scale or 7
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= scale:
                raise HTTPException(422, f"{key}: a rating from 1 to {scale}, got {value!r}")
        elif len(str(value)) > MAX_ANSWER_CHARS:
            raise HTTPException(422, f"{key}: at most {MAX_ANSWER_CHARS} characters")
        out[key] = str(value)
    missing = sorted(i for i, item in asked.items() if item.kind == "likert" and i not in out)
    if missing:
        raise HTTPException(422, f"please answer {missing}")
    return out


@router.post("/survey", responses={**_401, **_409})
def survey(
    body: SurveyRequest, request: Request, study: StudyDep, authorization: AuthHeader = ""
) -> Status:
    with transaction(request) as session:
        participant = authorized(session, request, authorization)
        if participant.status != "completed":
            raise HTTPException(
                409, f"the survey comes after the trials (status: {participant.status})"
            )
        answers = _check_answers(study, participant.condition, body.answers)
        Repository(session).upsert_survey_answers(participant.id, answers)
        participant.survey_items = [i.id for i in study.survey_for(participant.condition)]
        return Status(participant=participant.id, status=participant.status)


def mturk_action(turk_submit_to: str | None) -> str:
    """``turkSubmitTo`` + ``/mturk/externalSubmit``, for MTurk's own hosts only."""
    if not turk_submit_to:
        raise HTTPException(422, "turk_submit_to is required for an MTurk assignment")
    parts = urlsplit(turk_submit_to)
    if parts.scheme != "https" or parts.hostname not in MTURK_HOSTS or parts.port:
        raise HTTPException(
            422,
            f"turk_submit_to must be https://{MTURK_HOSTS[0]} or "
            f"https://{MTURK_HOSTS[1]}, got {turk_submit_to!r}",
        )
    return f"https://{parts.hostname}/mturk/externalSubmit"


@router.post("/submit", responses={**_401, **_409})
def submit(
    body: SubmitRequest,
    request: Request,
    study: StudyDep,
    settings: SettingsDep,
    authorization: AuthHeader = "",
) -> Submitted:
    """Mark the work submitted and say where the final form goes (MTurk) or which code /
    redirect ends it (Prolific, local)."""
    with transaction(request) as session:
        participant = authorized(session, request, authorization)
        answered = Repository(session).survey_answers(participant.id)
        if participant.status == "completed" and any(
            i.kind == "likert" and i.id not in answered
            for i in study.survey_for(participant.condition)
        ):
            raise HTTPException(409, "answer the survey first")
        action = mturk_action(body.turk_submit_to) if participant.platform == "mturk" else None
        if participant.status != "submitted":
            _move(session, participant, "submitted")
        out: dict[str, Any] = {"status": participant.status}
        if participant.platform == "mturk":
            out.update(mturk_action=action, assignment_id=participant.assignment_id)
        elif participant.platform == "prolific":
            # Prolific checks the study's own code (the one set on Prolific)
            out.update(
                completion_code=study.completion_code, redirect=study.prolific_completion_url
            )
        else:  # a code of the participant's own, which the researcher can check
            if participant.completion_code is None:
                participant.completion_code = identity.completion_code(
                    participant.id, settings.secret_key
                )
            out.update(completion_code=participant.completion_code)
    return Submitted(**out)
