"""Prolific's side of the requester commands (``assistlab prolific ...``, docs/prolific.md).

:class:`ProlificClient` speaks Prolific's REST API (https://api.prolific.com/api/v1/,
header ``Authorization: Token <token>``) over an injected ``httpx2.Client``, so tests
hand it an ``httpx2.MockTransport``. The functions below it are the commands' logic:
they plan (no request, no write), then act, behind the same ledger as the MTurk side
(:mod:`server.requester.ledger`). No argparse here; ``prolific_cli`` prints and asks.

Prolific's API, as its reference documents it (the pages cited at each call):

- a study is created as a draft (``POST studies/``) and published by a transition
  (``POST studies/{id}/transition/`` with ``{"action": "PUBLISH"}``);
- a participant's submission id *is* the ``SESSION_ID`` the study link carries (stored
  here as ``participant.external_session_id`` and ``assignment_id``); its
  ``participant_id`` is the ``PROLIFIC_PID`` (``worker_id``);
- approving or rejecting is a submission transition (idempotent, Prolific says);
- a bonus is two calls: set up a bulk bonus (``POST submissions/bonus-payments/``,
  which pays nothing) and pay it (``POST bulk-bonus-payments/{id}/pay/``), and paying
  is **not idempotent**: the same id paid twice pays twice. Nothing like MTurk's
  UniqueRequestToken protects it, so the ledger marks a row ``sent_at`` before the pay
  request and a rerun never pays a sent, unconfirmed row again (it is "uncertain" until
  the researcher checks Prolific's dashboard: ``bonus --confirm-paid`` or ``--resend``).

Every database change is committed before the request that depends on it, and no
transaction stays open across a request (on SQLite a writer's transaction holds the
write lock the running game needs).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any
from urllib.parse import urlsplit

import httpx2
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.requester import ledger
from server.requester.cost import cents, dollars, fee_cents
from server.requester.ledger import FINISHED_STATUSES, Refused
from server.study import service
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.payment import Payment, Posting
from server.study.models.study import Participant

__all__ = [
    "API_URL",
    "ENVIRONMENT",
    "MIN_REJECT_MESSAGE",
    "PLATFORM",
    "REJECTION_CATEGORY",
    "TOKEN_ENV",
    "BonusPlan",
    "BonusResult",
    "CreatePlan",
    "ProlificClient",
    "ProlificError",
    "ReconcileRow",
    "ReviewPlan",
    "approve",
    "bonus",
    "confirm_paid",
    "create_study",
    "external_url",
    "list_studies",
    "plan_approve",
    "plan_bonus",
    "plan_create_study",
    "plan_reject",
    "reconcile",
    "reject",
    "resend",
]

API_URL = "https://api.prolific.com/api/v1/"
TOKEN_ENV = "PROLIFIC_API_TOKEN"
PLATFORM = "prolific"
# Prolific has no sandbox: every study, approval and bonus is real money.
ENVIRONMENT = "live"
# What the study link carries (Prolific fills the {{%...%}} placeholders in); the join
# page reads these very names (server/study/pages.py, launch_params).
URL_PARAMETERS = (
    "PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
)
# "message ... Required if action is 'REJECT' ... It must be at least 100 chars long."
# https://docs.prolific.com/api-reference/submissions/transition-submission
MIN_REJECT_MESSAGE = 100
# Our [review] reject rules as Prolific's rejection categories (the enum of the page
# above: TOO_QUICKLY, TOO_SLOWLY, FAILED_INSTRUCTIONS, INCOMP_LONGITUDINAL, FAILED_CHECK,
# LOW_EFFORT, MALINGERING, NO_CODE, BAD_CODE, NO_DATA, UNSUPP_DEVICE, OTHER).
REJECTION_CATEGORY = {
    "unknown": "NO_DATA",  # no participant here has that submission: no data of it
    "not_completed": "FAILED_INSTRUCTIONS",  # the trials were not played to the end
    "screened_out": "FAILED_CHECK",  # failed the controls check
}
PAGE_SIZE = 200
MAX_PAGES = 500
# Submission statuses (https://docs.prolific.com/api-reference/submissions/submission-object),
# compared after normalising case, "_" and "-" to spaces ("TIMED-OUT" -> "TIMED OUT").
SUBMITTED = ("AWAITING REVIEW", "APPROVED", "REJECTED", "PARTIALLY APPROVED")
AWAITING = "AWAITING REVIEW"
# Who approve may approve: finished here and not rejected here.
APPROVABLE = ("completed", "submitted", "approved", "bonused")


class ProlificError(Refused):
    """Prolific answered with an error, or could not be reached; the message has
    Prolific's own text. ``status`` is the HTTP status (None: no answer)."""

    def __init__(self, message: str, *, status: int | None = None, sent: bool = True) -> None:
        super().__init__(message)
        self.status = status
        self.sent = sent  # False: the request certainly never reached Prolific


def _status(value: Any) -> str:
    return re.sub(r"[\s_-]+", " ", str(value or "").strip().upper())


def _error_text(response: httpx2.Response) -> str:
    """Prolific's error as it wrote it: ``{"error": {"detail": ...}}`` or
    ``{"detail": ...}`` (or a field -> messages object), else the body's start."""
    try:
        data = response.json()
    except ValueError:
        return response.text.strip()[:500] or response.reason_phrase
    if isinstance(data, dict):
        inner = data.get("error", data)
        if isinstance(inner, dict):
            for key in ("detail", "message", "title"):
                if inner.get(key):
                    detail = inner[key]
                    return detail if isinstance(detail, str) else _flatten(detail)
        return _flatten(data)
    return _flatten(data)


def _flatten(value: Any) -> str:
    if isinstance(value, dict):
        return "; ".join(f"{k}: {_flatten(v)}" for k, v in value.items())
    if isinstance(value, list):
        return ", ".join(_flatten(v) for v in value)
    return str(value)


class ProlificClient:
    """Prolific's API over ``http`` (an ``httpx2.Client``; the caller closes it)."""

    def __init__(self, http: httpx2.Client, *, token: str, base_url: str = API_URL) -> None:
        if not token:
            raise Refused(f"no Prolific API token: set {TOKEN_ENV} (Prolific: Settings, API token)")
        self.http = http
        self.base_url = base_url if base_url.endswith("/") else base_url + "/"
        self.headers = {"Authorization": f"Token {token}", "Accept": "application/json"}

    def request(
        self,
        method: str,
        path: str,
        *,
        json: dict[str, Any] | None = None,
        params: dict[str, Any] | None = None,
    ) -> Any:
        """The JSON answer of one request; :class:`ProlificError` on an error answer or
        a network failure."""
        url = path if path.startswith(("http://", "https://")) else self.base_url + path
        try:
            response = self.http.request(
                method, url, json=json, params=params, headers=self.headers
            )
        except httpx2.ConnectError as exc:
            raise ProlificError(
                f"cannot reach Prolific ({method} {url}): {exc}", sent=False
            ) from None
        except httpx2.HTTPError as exc:
            raise ProlificError(
                f"no answer from Prolific ({method} {url}): {type(exc).__name__}: {exc}"
            ) from None
        if response.status_code >= 400:
            raise ProlificError(
                f"Prolific refused {method} {urlsplit(url).path} "
                f"(HTTP {response.status_code}): {_error_text(response)}",
                status=response.status_code,
            )
        if not response.content:
            return {}
        try:
            return response.json()
        except ValueError:
            raise ProlificError(
                f"Prolific's answer to {method} {urlsplit(url).path} is not JSON: "
                f"{response.text[:200]!r}",
                status=response.status_code,
            ) from None

    def _pages(self, path: str, params: dict[str, Any] | None = None) -> list[dict[str, Any]]:
        """Every result of a list endpoint: ``results`` page by page (``limit`` and
        ``offset``, as Prolific's own CLI pages them), following ``_links.next`` when
        the answer gives one."""
        out: list[dict[str, Any]] = []
        next_url: str | None = path
        query: dict[str, Any] | None = {**(params or {}), "limit": PAGE_SIZE, "offset": 0}
        for _ in range(MAX_PAGES):
            if next_url is None:
                break
            data = self.request("GET", next_url, params=query)
            results = data.get("results", []) if isinstance(data, dict) else data
            out.extend(r for r in results if isinstance(r, dict))
            link = (data.get("_links") or {}).get("next") if isinstance(data, dict) else None
            href = link.get("href") if isinstance(link, dict) else link
            if href:
                next_url, query = str(href), None
            elif len(results) >= PAGE_SIZE and query is not None:
                query = {**query, "offset": query["offset"] + PAGE_SIZE}
            else:
                next_url = None
        return out

    # A draft study: POST studies/ (the guide https://docs.prolific.com/documentation/core-concepts/reviewing-submissions-and-rewards);
    # the fields as https://docs.prolific.com/api-reference/studies/get-study lists them,
    # completion_codes as Prolific's own CLI sends them (github.com/prolific-oss/cli,
    # model/study.go: code, code_type, actions)
    def create_study(self, body: dict[str, Any]) -> dict[str, Any]:
        return dict(self.request("POST", "studies/", json=body))

    # https://docs.prolific.com/api-reference/studies ("list all studies"); whether each
    # result carries internal_name is not documented there: _find_draft copes
    def list_studies(self) -> list[dict[str, Any]]:
        return self._pages("studies/")

    # https://docs.prolific.com/api-reference/studies/get-study
    def get_study(self, study_id: str) -> dict[str, Any]:
        return dict(self.request("GET", f"studies/{study_id}/"))

    # POST studies/{id}/transition/ (the guide above; action PUBLISH as Prolific's CLI
    # sends it, model/study.go TransitionStudyPublish)
    def publish_study(self, study_id: str) -> dict[str, Any]:
        return dict(
            self.request("POST", f"studies/{study_id}/transition/", json={"action": "PUBLISH"})
        )

    # https://docs.prolific.com/api-reference/studies/get-study-submissions (paged with
    # limit/offset as Prolific's CLI does, client/client.go GetSubmissions)
    def list_submissions(self, study_id: str) -> list[dict[str, Any]]:
        return self._pages(f"studies/{study_id}/submissions/")

    # https://docs.prolific.com/api-reference/submissions/transition-submission
    def transition_submission(
        self,
        submission_id: str,
        action: str,
        *,
        message: str | None = None,
        rejection_category: str | None = None,
    ) -> dict[str, Any]:
        body: dict[str, Any] = {"action": action}
        if message is not None:
            body["message"] = message
        if rejection_category is not None:
            body["rejection_category"] = rejection_category
        return dict(self.request("POST", f"submissions/{submission_id}/transition/", json=body))

    # https://docs.prolific.com/api-reference/bonuses/create-bonus-payments: sets the
    # bonus up (nothing is paid); the answer's ``id`` is what the pay call takes and
    # ``total_amount`` what it will cost, fees included, in cents.
    def create_bonus(self, study_id: str, csv_bonuses: str) -> dict[str, Any]:
        body = {"study_id": study_id, "csv_bonuses": csv_bonuses}
        return dict(self.request("POST", "submissions/bonus-payments/", json=body))

    # https://docs.prolific.com/api-reference/bonuses/pay-bonus-payments: "This endpoint
    # is not idempotent. Sending multiple requests with the same bulk bonus payment ID
    # will result in participants being paid multiple times."
    def pay_bonus(self, bulk_id: str) -> dict[str, Any]:
        return dict(self.request("POST", f"bulk-bonus-payments/{bulk_id}/pay/"))


# --- create-study ----------------------------------------------------------------------


def external_url(public_url: str) -> str:
    """The study link Prolific sends participants to: ``public_url`` with the
    ``PROLIFIC_PID``, ``STUDY_ID`` and ``SESSION_ID`` placeholders the join page reads."""
    parts = urlsplit(public_url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise Refused(f"--url must be the study's public http(s) address, got {public_url!r}")
    if parts.fragment:
        raise Refused(f"--url must not have a #fragment: {public_url!r}")
    if re.search(r"(^|[?&])(PROLIFIC_PID|STUDY_ID|SESSION_ID)=", parts.query):
        raise Refused(
            "--url already has PROLIFIC_PID, STUDY_ID or SESSION_ID: give the plain address, "
            "the command adds them"
        )
    separator = "&" if parts.query else ("" if public_url.endswith("?") else "?")
    return f"{public_url}{separator}{URL_PARAMETERS}"


@dataclass(frozen=True)
class CreatePlan:
    """What ``create-study`` would ask Prolific for, and what it commits."""

    body: dict[str, Any]
    places: int
    reward_cents: int
    fee_cents: int
    committed_cents: int
    total_after_cents: int  # the study's Prolific spend with it
    resume: Posting | None  # a pending posting of an earlier run this one completes
    warnings: list[str] = field(default_factory=list)


def _postings(session: Session, study_id: str) -> Sequence[Posting]:
    return session.scalars(
        sa.select(Posting)
        .where(
            Posting.study_id == study_id,
            Posting.platform == PLATFORM,
            Posting.kind == "study",
        )
        .order_by(Posting.id)
    ).all()


def plan_create_study(
    session: Session, study: StudyConfig, *, url: str, places: int | None = None
) -> CreatePlan:
    """The draft study's body from the study file; refuses (:class:`Refused`) without
    a completion code or base pay, past the spend cap. A pending posting of a run that
    did not finish is resumed with its own body (``resume``). Sends nothing."""
    pending = [p for p in _postings(session, study.id) if p.status == "pending"]
    if pending:
        row = pending[0]
        body = dict(row.details.get("body", {}))
        return CreatePlan(
            body=body,
            places=int(body.get("total_available_places", 0)),
            reward_cents=int(body.get("reward", 0)),
            fee_cents=row.committed_cents
            - int(body.get("reward", 0)) * int(body.get("total_available_places", 0)),
            committed_cents=row.committed_cents,
            total_after_cents=ledger.environment_spend_cents(
                session, study.id, PLATFORM, ENVIRONMENT
            ),
            resume=row,
            warnings=[
                f"an earlier create-study (posting {row.id}, {row.created_at:%Y-%m-%d %H:%M} "
                "UTC) did not finish: this run completes it with the body it asked for "
                "(its --url and --places), looking on Prolific for its draft first"
            ],
        )
    if not study.completion_code:
        raise Refused(
            "the study file has no completion_code: set completion_code (the code "
            "participants are sent back to Prolific with) and prolific_completion_url, "
            "then run it again"
        )
    reward = cents(study.payment.base_usd)
    if reward <= 0:
        raise Refused("[payment] base_usd is 0: set the pay for the study before posting it")
    n = places if places is not None else study.prolific.places
    if n < 1:
        raise Refused(f"--places must be at least 1, got {n}")
    fee_each = fee_cents(
        "prolific", reward, kind="reward", prolific_fee_rate=study.prolific.fee_rate
    )
    committed = n * (reward + fee_each)
    total = ledger.check_spend(
        session,
        study,
        platform=PLATFORM,
        environment=ENVIRONMENT,
        new_cents=committed,
        what=f"a Prolific study of {n} places at ${dollars(reward)}",
    )
    body = {
        "name": study.prolific.title or study.name,
        "internal_name": "",  # the posting's token, set when the posting is written
        "description": study.prolific.description or study.consent.description,
        "external_study_url": external_url(url),
        "prolific_id_option": "url_parameters",
        # code_type COMPLETED: the code of a finished submission, which waits for our
        # review (MANUALLY_REVIEW: `assistlab prolific approve` decides, not Prolific)
        "completion_codes": [
            {
                "code": study.completion_code,
                "code_type": "COMPLETED",
                "actions": [{"action": "MANUALLY_REVIEW"}],
            }
        ],
        "total_available_places": n,
        "estimated_completion_time": study.consent.minutes,
        "reward": reward,
        "device_compatibility": list(study.prolific.devices),
    }
    warnings = []
    expected = f"cc={study.completion_code}"
    if not study.prolific_completion_url:
        warnings.append(
            "the study file sets no prolific_completion_url: participants see the code but "
            "are not sent back; set it to https://app.prolific.com/submissions/complete?"
            f"{expected}"
        )
    elif expected not in study.prolific_completion_url:
        warnings.append(
            f"prolific_completion_url does not carry {expected}: Prolific will not see the "
            "code from the redirect"
        )
    return CreatePlan(
        body=body,
        places=n,
        reward_cents=reward,
        fee_cents=n * fee_each,
        committed_cents=committed,
        total_after_cents=total,
        resume=None,
        warnings=warnings,
    )


@dataclass(frozen=True)
class CreateResult:
    posting: Posting
    prolific_id: str
    recovered: bool  # the draft was found on Prolific, not created again
    published: bool


def _find_draft(client: ProlificClient, token: str, name: str) -> str | None:
    """The id of the Prolific study whose ``internal_name`` is ``token``, if any. A
    listing that leaves ``internal_name`` out is checked study by study (only those of
    the same name)."""
    for s in client.list_studies():
        if "internal_name" in s:
            if s.get("internal_name") == token:
                return str(s["id"])
        elif s.get("name") == name and s.get("id"):
            if client.get_study(str(s["id"])).get("internal_name") == token:
                return str(s["id"])
    return None


def create_study(
    session: Session,
    study: StudyConfig,
    client: ProlificClient,
    plan: CreatePlan,
    *,
    publish: bool = False,
) -> CreateResult:
    """Write the posting ``pending`` with its token and commit, create the draft (or
    find the one an interrupted run created), mark the posting ``created`` and commit;
    then publish it if asked."""
    row = plan.resume
    recovered = False
    prolific_id: str | None = None
    if row is None:
        count = len(_postings(session, study.id))
        token = ledger.request_token(study.id, PLATFORM, "study", str(count + 1))
        body = {**plan.body, "internal_name": token}
        row = Posting(
            study_id=study.id,
            platform=PLATFORM,
            environment=ENVIRONMENT,
            kind="study",
            token=token,
            status="pending",
            committed_cents=plan.committed_cents,
            details={"body": body, "reward_cents": plan.reward_cents, "places": plan.places},
        )
        session.add(row)
        session.commit()  # the spend is on the ledger before Prolific hears of it
    else:
        body = dict(row.details["body"])
        token = str(row.token)
        session.commit()
        prolific_id = _find_draft(client, token, str(body.get("name", "")))
        recovered = prolific_id is not None
    if prolific_id is None:
        try:
            answer = client.create_study(body)
        except ProlificError as exc:
            if not exc.sent or (exc.status is not None and 400 <= exc.status < 500):
                # certainly not created: the posting goes, so a fixed rerun starts anew
                session.delete(row)
                session.commit()
            raise
        if not answer.get("id"):
            raise ProlificError(f"Prolific created a study but gave no id: {answer}")
        prolific_id = str(answer["id"])
    row.external_id = prolific_id
    row.status = "created"
    session.commit()
    published = False
    if publish:
        client.publish_study(prolific_id)
        row.details = {**row.details, "published_at": utcnow().isoformat()}
        session.commit()
        published = True
    return CreateResult(row, prolific_id, recovered, published)


def list_studies(
    session: Session, study: StudyConfig, client: ProlificClient | None
) -> list[dict[str, Any]]:
    """The study's Prolific postings, with Prolific's status and places when ``client``
    is given (and the posting has an id)."""
    out = []
    postings = _postings(session, study.id)
    session.commit()
    for p in postings:
        body = p.details.get("body", {})
        item: dict[str, Any] = {
            "posting": p.id,
            "prolific_id": p.external_id,
            "status_here": p.status,
            "name": body.get("name"),
            "places": body.get("total_available_places"),
            "reward_cents": body.get("reward"),
            "committed_cents": p.committed_cents,
            "created_at": p.created_at.isoformat(),
            "status": None,
            "places_taken": None,
        }
        if client is not None and p.external_id:
            remote = client.get_study(p.external_id)
            item["status"] = remote.get("status")
            item["places_taken"] = remote.get("places_taken")
            item["places"] = remote.get("total_available_places", item["places"])
        out.append(item)
    return out


# --- submissions against participants ----------------------------------------------------


@dataclass(frozen=True)
class ReconcileRow:
    """One Prolific submission or one participant here, and what they say together."""

    category: str
    prolific_study: str | None
    submission: str | None
    prolific_status: str | None
    participant: str | None
    worker: str | None
    status_here: str | None
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {
            "category": self.category,
            "prolific_study": self.prolific_study,
            "submission": self.submission,
            "prolific_status": self.prolific_status,
            "participant": self.participant,
            "worker": self.worker,
            "status_here": self.status_here,
            "note": self.note,
        }


CATEGORIES = (
    "unknown",
    "not_joined",
    "not_completed",
    "screened_out",
    "not_submitted",
    "returned",
    "timed_out",
    "matched",
)


def _created_ids(session: Session, study_id: str) -> list[str]:
    return [
        str(p.external_id)
        for p in _postings(session, study_id)
        if p.status == "created" and p.external_id
    ]


def _participants(session: Session, study_id: str) -> list[Participant]:
    return list(
        session.scalars(
            sa.select(Participant)
            .where(Participant.study_id == study_id, Participant.platform == PLATFORM)
            .order_by(Participant.created_at, Participant.id)
        )
    )


def _key(worker: Any, session_id: Any) -> tuple[str, str]:
    # Prolific's ids are lower-case hex; participants' ids are stored lower-cased
    return (str(worker or "").strip().lower(), str(session_id or "").strip().lower())


@dataclass
class _Sub:
    prolific_study: str
    data: dict[str, Any]

    @property
    def id(self) -> str:
        return str(self.data.get("id", ""))

    @property
    def worker(self) -> str:
        return str(self.data.get("participant_id") or self.data.get("participant") or "")

    @property
    def status(self) -> str:
        return _status(self.data.get("status"))


class SnapshotClient:
    """Prolific's submissions as the last real read stored them on each study's
    ``posting`` row (``details["snapshot"]``): what dry runs plan from, so that a dry run
    sends no request at all. Anything else it is asked is refused."""

    def __init__(self, session: Session, study_id: str) -> None:
        self.snapshots: dict[str, list[dict[str, Any]]] = {}
        self.taken_at: list[str] = []
        for posting in _postings(session, study_id):
            if posting.external_id:
                self.snapshots[str(posting.external_id)] = list(posting.details.get("snapshot", []))
                if posting.details.get("snapshot_at"):
                    self.taken_at.append(str(posting.details["snapshot_at"]))

    @property
    def as_of(self) -> str | None:
        """When the oldest of the snapshots was taken (None: never)."""
        return min(self.taken_at) if self.taken_at else None

    def list_submissions(self, study_id: str) -> list[dict[str, Any]]:
        return self.snapshots.get(study_id, [])

    def __getattr__(self, name: str) -> Any:
        raise Refused(f"a dry run sends no request to Prolific (it was asked for {name})")


def _store_snapshot(
    session: Session, study_id: str, listed: dict[str, list[dict[str, Any]]]
) -> None:
    """Keep what Prolific listed on each study's posting, for later dry runs."""
    now = utcnow().isoformat().replace("+00:00", "Z")
    for posting in _postings(session, study_id):
        if posting.external_id in listed:
            posting.details = {
                **posting.details,
                "snapshot": listed[str(posting.external_id)],
                "snapshot_at": now,
            }
    session.commit()


def _categorise(
    session: Session, study: StudyConfig, client: ProlificClient | SnapshotClient
) -> list[tuple[ReconcileRow, _Sub | None, Participant | None]]:
    ids = _created_ids(session, study.id)
    participants = _participants(session, study.id)
    session.commit()  # no transaction open while Prolific answers
    fetched = {pid: client.list_submissions(pid) for pid in ids}
    if not isinstance(client, SnapshotClient):
        _store_snapshot(session, study.id, fetched)
    subs = [_Sub(pid, s) for pid in ids for s in fetched[pid]]
    by_key: dict[tuple[str, str], Participant] = {}
    for each in participants:
        by_key.setdefault(
            _key(each.worker_id, each.external_session_id or each.assignment_id), each
        )
    seen: set[str] = set()
    out: list[tuple[ReconcileRow, _Sub | None, Participant | None]] = []
    for sub in subs:
        p = by_key.get(_key(sub.worker, sub.id))
        if p is not None:
            seen.add(p.id)
        status = sub.status
        note = ""
        if p is None:
            if status in SUBMITTED:
                category = "unknown"
                note = "submitted on Prolific, but no participant here has this session"
            else:
                category = {"RETURNED": "returned", "TIMED OUT": "timed_out"}.get(
                    status, "not_joined"
                )
                note = "no participant here (the link never reached the join page)"
        elif status in ("RETURNED",):
            category = "returned"
        elif status in ("TIMED OUT",):
            category = "timed_out"
        elif status in SUBMITTED and p.status == "screened_out":
            category = "screened_out"
        elif status in SUBMITTED and p.status not in FINISHED_STATUSES:
            category = "not_completed"
            note = "submitted on Prolific before the trials were played to the end here"
        elif p.status in FINISHED_STATUSES and status not in SUBMITTED:
            category = "not_submitted"
            note = f"finished here, {status.lower() or 'no status'} on Prolific"
        else:
            category = "matched"
        row = ReconcileRow(
            category=category,
            prolific_study=sub.prolific_study,
            submission=sub.id,
            prolific_status=status or None,
            participant=p.id if p else None,
            worker=sub.worker or None,
            status_here=p.status if p else None,
            note=note,
        )
        out.append((row, sub, p))
    listed = {i.lower() for i in ids}
    for p in participants:
        if p.id in seen or (p.hit_id or "").lower() not in listed:
            continue
        if p.status in FINISHED_STATUSES:
            category, note = "not_submitted", "finished here, no submission on Prolific"
        else:
            category, note = "matched", "no submission on Prolific (yet)"
        row = ReconcileRow(
            category=category,
            prolific_study=p.hit_id,
            submission=None,
            prolific_status=None,
            participant=p.id,
            worker=p.worker_id,
            status_here=p.status,
            note=note,
        )
        out.append((row, None, p))
    return out


def reconcile(
    session: Session, study: StudyConfig, client: ProlificClient, *, apply: bool = False
) -> list[ReconcileRow]:
    """Prolific's submissions of every created study against the participants here
    (by ``PROLIFIC_PID`` = ``worker_id`` and ``SESSION_ID`` = the session id). With
    ``apply``, a participant whose submission Prolific shows returned (timed out) is
    marked ``returned`` (``abandoned``) here if its status allows it; committed."""
    rows = _categorise(session, study, client)
    out = []
    for row, _sub, p in rows:
        target = {"returned": "returned", "timed_out": "abandoned"}.get(row.category)
        if apply and p is not None and target:
            current = session.get(Participant, p.id)
            if current is not None and target in service.ALLOWED.get(current.status, ()):
                try:
                    service.advance(session, current, target)
                    row = ReconcileRow(**{**row.as_dict(), "note": f"marked {target} here"})
                except service.BadTransition as exc:
                    row = ReconcileRow(**{**row.as_dict(), "note": str(exc)})
            elif current is not None and current.status != target:
                row = ReconcileRow(
                    **{**row.as_dict(), "note": f"left {current.status} (final here)"}
                )
        out.append(row)
    session.commit()
    return out


# --- approve and reject ------------------------------------------------------------------


@dataclass(frozen=True)
class ReviewItem:
    submission: str
    prolific_study: str
    worker: str
    participant: Participant | None
    rule: str | None  # reject: the [review] rule that marks it


@dataclass(frozen=True)
class ReviewPlan:
    action: str  # APPROVE or REJECT
    items: list[ReviewItem]
    reward_cents: int  # per submission, as posted (approve pays it)
    message: str | None = None
    skipped: list[ReconcileRow] = field(default_factory=list)


def _reward(session: Session, study: StudyConfig) -> int:
    for p in reversed(_postings(session, study.id)):
        reward = p.details.get("body", {}).get("reward")
        if isinstance(reward, int):
            return reward
    return cents(study.payment.base_usd)


def plan_approve(
    session: Session, study: StudyConfig, client: ProlificClient | SnapshotClient
) -> ReviewPlan:
    """The submissions awaiting review on Prolific whose participant here played the
    trials to the end. Reads Prolific's submissions; changes nothing."""
    reward = _reward(session, study)
    items, skipped = [], []
    for row, sub, p in _categorise(session, study, client):
        if sub is None or sub.status != AWAITING:
            continue
        if row.category == "matched" and p is not None and p.status in APPROVABLE:
            items.append(ReviewItem(sub.id, sub.prolific_study, sub.worker, p, None))
        else:
            skipped.append(row)
    return ReviewPlan("APPROVE", items, reward, skipped=skipped)


def plan_reject(
    session: Session,
    study: StudyConfig,
    client: ProlificClient | SnapshotClient,
    *,
    reason: str | None = None,
) -> ReviewPlan:
    """The submissions awaiting review that a ``[review] reject`` rule marks, with the
    message Prolific sends the participant. Refuses without a rule (none is applied by
    default) or with a message shorter than Prolific takes. Reads; changes nothing."""
    rules = list(study.review.reject)
    if not rules:
        raise Refused(
            "the study file's [review] reject names no rule, so nothing may be rejected "
            "(rejecting harms a participant's record): list the rules that apply, e.g. "
            'reject = ["unknown", "not_completed", "screened_out"]'
        )
    message = (reason if reason is not None else study.review.reason).strip()
    if len(message) < MIN_REJECT_MESSAGE:
        raise Refused(
            f"Prolific needs a rejection message of at least {MIN_REJECT_MESSAGE} characters "
            f"and this one has {len(message)}: write a longer [review] reason or --reason "
            "(say what was wrong and what the records show)"
        )
    items = []
    for row, sub, p in _categorise(session, study, client):
        if sub is None or sub.status != AWAITING or row.category not in rules:
            continue
        items.append(ReviewItem(sub.id, sub.prolific_study, sub.worker, p, row.category))
    return ReviewPlan("REJECT", items, 0, message=message)


@dataclass
class ReviewResult:
    done: list[ReviewItem] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _move(session: Session, participant: Participant, to_status: str) -> str | None:
    """Advance ``participant`` to ``to_status`` (through ``submitted`` if it is only
    ``completed``); a note when its status does not allow it."""
    if participant.status == to_status:
        return None
    if participant.status == "completed" and to_status in ("approved", "rejected"):
        service.advance(session, participant, "submitted")
    if to_status in service.ALLOWED.get(participant.status, ()):
        service.advance(session, participant, to_status)
        return None
    return f"participant {participant.id} stays {participant.status} here"


def _review(
    session: Session,
    client: ProlificClient,
    plan: ReviewPlan,
    *,
    progress: Callable[[str], None] | None = None,
) -> ReviewResult:
    result = ReviewResult()
    to_status = "approved" if plan.action == "APPROVE" else "rejected"
    for item in plan.items:
        category = REJECTION_CATEGORY.get(item.rule or "") if plan.action == "REJECT" else None
        client.transition_submission(
            item.submission, plan.action, message=plan.message, rejection_category=category
        )
        if item.participant is not None:
            p = session.get(Participant, item.participant.id)
            note = _move(session, p, to_status) if p is not None else None
            if note:
                result.notes.append(note)
        session.commit()
        result.done.append(item)
        if progress is not None:
            done = "approved" if plan.action == "APPROVE" else "rejected"
            progress(f"{done} {item.submission} ({item.worker})")
    return result


def approve(
    session: Session,
    client: ProlificClient,
    plan: ReviewPlan,
    *,
    progress: Callable[[str], None] | None = None,
) -> ReviewResult:
    """Approve each planned submission on Prolific, then its participant here
    (``completed`` -> ``submitted`` -> ``approved``), committing after each."""
    return _review(session, client, plan, progress=progress)


def reject(
    session: Session,
    client: ProlificClient,
    plan: ReviewPlan,
    *,
    progress: Callable[[str], None] | None = None,
) -> ReviewResult:
    """Reject each planned submission with the plan's message and the rule's
    category, then its participant here where the status allows it."""
    return _review(session, client, plan, progress=progress)


# --- bonuses -------------------------------------------------------------------------------


@dataclass(frozen=True)
class BonusPlan:
    """What ``bonus`` would do: new rows to write, rows to finish, rows left alone."""

    new: list[ledger.BonusDue]
    resume: list[Payment]  # pending rows to set up and/or pay (nothing was sent to pay)
    uncertain: list[Payment]  # pay was sent, no answer recorded: never paid again here
    no_bonus: list[Participant]  # approved, but the rule gives them nothing
    no_study: list[Participant]  # approved, but without a Prolific STUDY_ID to pay under
    new_cents: int  # amounts and fees of the new rows
    total_after_cents: int

    @property
    def total_cents(self) -> int:
        """What this run would pay, fees included: the new rows and the resumed ones."""
        return self.new_cents + sum(r.amount_cents + r.fee_cents for r in self.resume)


def _rows(session: Session, study_id: str) -> Sequence[Payment]:
    return ledger.ledger_rows(session, study_id, platform=PLATFORM, environment=ENVIRONMENT)


def plan_bonus(session: Session, study: StudyConfig) -> BonusPlan:
    """Approved participants' bonuses from the ``[payment]`` rule, checked against the
    spend cap (:class:`ledger.SpendCapExceeded`). Sends nothing, writes nothing."""
    rows = _rows(session, study.id)
    paid_for = {r.participant_id for r in rows}
    pending = [r for r in rows if r.status == "pending"]
    uncertain = [r for r in pending if r.sent_at is not None and r.paid_at is None]
    resume = [r for r in pending if r.sent_at is None]
    new, none, no_study = [], [], []
    for p in _participants(session, study.id):
        if p.status not in ledger.BONUS_STATUSES or p.id in paid_for:
            continue
        if not p.hit_id:
            no_study.append(p)
            continue
        due = ledger.bonus_due(session, study, p, platform=PLATFORM)
        if due.amount_cents <= 0:
            none.append(p)
        else:
            new.append(due)
    new_cents = sum(d.amount_cents + d.fee_cents for d in new)
    total = ledger.check_spend(
        session,
        study,
        platform=PLATFORM,
        environment=ENVIRONMENT,
        new_cents=new_cents,
        what=f"bonuses for {len(new)} participant{'s' if len(new) != 1 else ''}",
    )
    return BonusPlan(new, resume, uncertain, none, no_study, new_cents, total)


@dataclass
class BonusResult:
    paid: list[Payment] = field(default_factory=list)
    uncertain: list[Payment] = field(default_factory=list)
    failed: list[tuple[Payment, str]] = field(default_factory=list)


def _bonus_csv(row: Payment) -> str:
    # "<submission_id>,<amount>\n", the amount in the study's currency as a decimal
    # (1.50 is 1.50, not 150 cents): https://docs.prolific.com/api-reference/bonuses/create-bonus-payments
    return f"{row.assignment_id},{dollars(row.amount_cents)}\n"


def _prolific_study_of(session: Session, row: Payment) -> str:
    p = session.get(Participant, row.participant_id)
    if p is None or not p.hit_id:
        raise Refused(
            f"payment {row.id}: participant {row.participant_id} has no Prolific STUDY_ID "
            "(hit_id): cannot set the bonus up"
        )
    return str(p.hit_id)


def _pay(
    session: Session,
    client: ProlificClient,
    row: Payment,
    *,
    now: Callable[[], datetime] = utcnow,
) -> None:
    """Set the bonus up (unless it was: ``external_id``) and pay it, with the ledger
    written and committed before each call: the set-up's id, then ``sent_at`` and
    ``attempts`` before the pay request (which is not idempotent), ``paid`` after."""
    if not row.external_id:
        prolific_study = _prolific_study_of(session, row)
        session.commit()
        # A set-up pays nothing: one whose answer was lost is never paid, so setting up
        # again after a crash here is safe.
        try:
            answer = client.create_bonus(prolific_study, _bonus_csv(row))
        except ProlificError as exc:
            row.error = str(exc)  # nothing was set up that could pay: a rerun tries again
            session.commit()
            raise
        if not answer.get("id"):
            raise ProlificError(f"Prolific set the bonus up but gave no id: {answer}")
        row.external_id = str(answer["id"])
        row.rule = {**row.rule, "prolific_total_amount": answer.get("total_amount")}
        session.commit()
    row.sent_at = now()
    row.attempts = (row.attempts or 0) + 1
    row.error = None
    session.commit()  # from here on, a crash leaves the row "uncertain", never re-paid
    try:
        client.pay_bonus(str(row.external_id))
    except ProlificError as exc:
        row.error = str(exc)
        # Prolific said no (4xx), or the request never left: certainly not paid, so a
        # rerun may pay it. A 5xx or a lost answer may have paid: it stays uncertain.
        if not exc.sent or (exc.status is not None and 400 <= exc.status < 500):
            row.sent_at = None
        session.commit()
        raise
    ledger.mark_paid(session, row, external_id=str(row.external_id))
    session.commit()


def bonus(
    session: Session,
    study: StudyConfig,
    client: ProlificClient,
    plan: BonusPlan,
    *,
    progress: Callable[[str], None] | None = None,
) -> BonusResult:
    """Write each new bonus ``pending`` and commit, then set up and pay each row, one
    participant per bulk bonus (each ledger row has its own Prolific id and its own
    crash state, so a lost answer makes one payment uncertain, not a batch). Stops at
    the first error (:class:`ProlificError`, after recording it on the row)."""
    result = BonusResult(uncertain=list(plan.uncertain))
    rows: list[Payment] = []
    for due in plan.new:
        rows.append(
            ledger.pending_payment(
                session,
                study,
                due,
                platform=PLATFORM,
                environment=ENVIRONMENT,
                reason=study.review.bonus_reason,
            )
        )
    session.commit()
    for row in [*plan.resume, *rows]:
        current = session.get(Payment, row.id)
        if current is None or current.status != "pending" or current.sent_at is not None:
            continue
        _pay(session, client, current)
        result.paid.append(current)
        if progress is not None:
            progress(
                f"paid ${dollars(current.amount_cents)} to {current.worker_id} "
                f"(payment {current.id}, Prolific {current.external_id})"
            )
    return result


def _uncertain_row(session: Session, study: StudyConfig, payment_id: int) -> Payment:
    row = session.get(Payment, payment_id)
    if row is None or row.study_id != study.id or row.platform != PLATFORM:
        raise Refused(f"no Prolific payment {payment_id} in study {study.id!r}")
    if row.status != "pending":
        raise Refused(f"payment {payment_id} is {row.status}, not pending: nothing to resolve")
    if row.sent_at is None:
        raise Refused(
            f"payment {payment_id} was never sent to be paid: `bonus` pays it (no "
            "--confirm-paid or --resend needed)"
        )
    return row


def confirm_paid(session: Session, study: StudyConfig, payment_id: int) -> Payment:
    """The researcher saw on Prolific that uncertain payment ``payment_id`` was paid:
    mark it paid (its participant ``bonused``) and commit. Sends nothing."""
    row = _uncertain_row(session, study, payment_id)
    ledger.mark_paid(session, row)
    session.commit()
    return row


def plan_resend(session: Session, study: StudyConfig, payment_id: int) -> Payment:
    """The uncertain row ``--resend`` would pay again (refuses any other)."""
    row = _uncertain_row(session, study, payment_id)
    session.commit()
    return row


def resend(session: Session, client: ProlificClient, row: Payment) -> Payment:
    """Pay uncertain ``row`` again, after the researcher checked on Prolific that the
    first request did not pay: its bulk bonus again (a new one if it had none)."""
    _pay(session, client, row)
    return row


def summarise(rows: Iterable[ReconcileRow]) -> dict[str, int]:
    counts = dict.fromkeys(CATEGORIES, 0)
    for r in rows:
        counts[r.category] = counts.get(r.category, 0) + 1
    return counts
