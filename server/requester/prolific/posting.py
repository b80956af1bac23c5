"""Posting the study on Prolific: the study link with the parameters the join page reads
(:func:`external_url`), the draft study's body from the study file behind the spend cap
(:func:`plan_create_study`), creating it with a token Prolific keeps as its
``internal_name`` so that a rerun finds it instead of creating another
(:func:`create_study`), and listing the study's Prolific studies."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

from sqlalchemy.orm import Session

from server.requester import ledger
from server.requester.cost import cents, dollars, fee_cents
from server.requester.ledger import Refused
from server.requester.prolific.client import ENVIRONMENT, PLATFORM, ProlificClient, ProlificError
from server.requester.prolific.records import study_postings
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.payment import Posting

__all__ = [
    "CreatePlan",
    "CreateResult",
    "create_study",
    "external_url",
    "list_studies",
    "plan_create_study",
]

# What the study link carries (Prolific fills the {{%...%}} placeholders in); the join
# page reads these very names (server/study/pages.py, launch_params).
URL_PARAMETERS = (
    "PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
)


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


def plan_create_study(
    session: Session, study: StudyConfig, *, url: str, places: int | None = None
) -> CreatePlan:
    """The draft study's body from the study file; refuses (:class:`Refused`) without
    a completion code or base pay, past the spend cap. A pending posting of a run that
    did not finish is resumed with its own body (``resume``). Sends nothing."""
    pending = [p for p in study_postings(session, study.id) if p.status == "pending"]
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
        count = len(study_postings(session, study.id))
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
    postings = study_postings(session, study.id)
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
