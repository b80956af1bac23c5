"""MTurk requester operations through boto3's MTurk client (docs/requester.md).

:class:`Mturk` does what ``assistlab mturk ...`` asks: post a HIT (an ExternalQuestion
pointing at the study's page), keep the study's qualification on every worker who took
part, list the study's HITs, reconcile MTurk's assignments with the participant table,
approve, reject (only what the study's ``[review]`` rules mark), pay bonuses through the
ledger (:mod:`server.requester.ledger`) and expire HITs.

Every operation first makes a *plan* from the database alone, which ``--dry-run``
prints and stops at (no request at all), and which the spend cap checks. What MTurk
knows about assignments comes in through :meth:`Mturk.reconcile`, which stores a
snapshot of them on each HIT's ``posting`` row; dry runs plan from that snapshot, real
runs fetch the assignments afresh first.

The client is injected (``make_client`` builds the real one), so the tests wrap it in
botocore's ``Stubber``, which checks every request against MTurk's API model.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any
from xml.sax.saxutils import escape

import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from server.requester import ledger
from server.requester.cost import cents, dollars, mturk_reward_fee_cents
from server.study import service
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.payment import Payment, Posting
from server.study.models.study import Participant

__all__ = [
    "ENDPOINTS",
    "PREVIEW_URLS",
    "SYSTEM_QUALIFICATIONS",
    "HitSpec",
    "Mturk",
    "MturkError",
    "Plan",
    "external_question",
    "hit_spec",
    "make_client",
    "qualification_requirements",
]

ENDPOINTS = {
    "sandbox": "https://mturk-requester-sandbox.us-east-1.amazonaws.com",
    "live": "https://mturk-requester.us-east-1.amazonaws.com",
}
PREVIEW_URLS = {
    "sandbox": "https://workersandbox.mturk.com/mturk/preview?groupId=",
    "live": "https://worker.mturk.com/mturk/preview?groupId=",
}
# MTurk's system qualification types (the same ids in the sandbox and live).
SYSTEM_QUALIFICATIONS = {
    "approval_rate": "000000000000000000L0",  # Worker_PercentAssignmentsApproved
    "approved_hits": "00000000000000000040",  # Worker_NumberHITsApproved
    "locale": "00000000000000000071",  # Worker_Locale
}
# MTurk's assignment statuses that mean "the worker submitted it".
SUBMITTED_THERE = ("Submitted", "Approved", "Rejected")
# What the participant table's status says about the attempt (see FINISHED_STATUSES).
LIVE_HERE = ("allocated", "consented", "started")
ANNOTATION_PREFIX = "assistlab:"


class MturkError(ledger.Refused):
    """MTurk answered with an error the command cannot get past."""


def make_client(environment: str, *, profile: str | None = None) -> Any:
    """boto3's MTurk client for the sandbox or the live marketplace (us-east-1: MTurk has
    no other region). Credentials come from boto3's usual chain: ``AWS_ACCESS_KEY_ID`` and
    ``AWS_SECRET_ACCESS_KEY``, or ``--profile`` in ``~/.aws/credentials``."""
    import boto3

    session = boto3.Session(profile_name=profile)
    return session.client("mturk", region_name="us-east-1", endpoint_url=ENDPOINTS[environment])


@dataclass(frozen=True)
class HitSpec:
    """What a HIT asks for: the study file's ``[mturk]`` and ``[payment]``, with the
    command line's overrides."""

    url: str
    title: str
    description: str
    keywords: tuple[str, ...]
    reward_cents: int
    assignments: int
    lifetime_s: int
    duration_s: int
    auto_approve_s: int
    min_approval_rate: int | None
    min_approved_hits: int | None
    locales: tuple[str, ...]
    frame_height: int

    @property
    def committed_cents(self) -> int:
        """Rewards and MTurk's fee on them if every assignment is approved."""
        fee = mturk_reward_fee_cents(self.reward_cents, self.assignments)
        return self.assignments * (self.reward_cents + fee)


def hit_spec(study: StudyConfig, url: str, **overrides: Any) -> HitSpec:
    """The HIT the study file describes, at ``url``; ``overrides`` (``None`` values are
    ignored) are ``reward_usd``, ``assignments``, ``lifetime_hours``, ``duration_minutes``,
    ``auto_approve_days``, ``keywords``, ``min_approval_rate``, ``min_approved_hits`` and
    ``locales``, as the command line names them."""
    m = study.mturk
    o = {k: v for k, v in overrides.items() if v is not None}
    if not url.startswith("https://"):
        raise ledger.Refused(
            f"--url must be an https:// address (MTurk shows only https pages in its "
            f"frame): got {url!r}"
        )
    return HitSpec(
        url=url,
        title=m.title or study.name,
        description=m.description or study.consent.description,
        keywords=tuple(o.get("keywords", m.keywords)),
        reward_cents=cents(o.get("reward_usd", study.payment.base_usd)),
        assignments=int(o.get("assignments", m.assignments)),
        lifetime_s=round(float(o.get("lifetime_hours", m.lifetime_hours)) * 3600),
        duration_s=int(o.get("duration_minutes", m.duration_minutes)) * 60,
        auto_approve_s=round(float(o.get("auto_approve_days", m.auto_approve_days)) * 86400),
        min_approval_rate=o.get("min_approval_rate", m.min_approval_rate),
        min_approved_hits=o.get("min_approved_hits", m.min_approved_hits),
        locales=tuple(o.get("locales", m.locales)),
        frame_height=m.frame_height,
    )


def external_question(url: str, frame_height: int) -> str:
    """MTurk's ExternalQuestion XML for ``url`` (MTurk adds ``assignmentId``, ``hitId``,
    ``workerId`` and ``turkSubmitTo`` to it)."""
    schema = (
        "http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/"
        "2006-07-14/ExternalQuestion.xsd"
    )
    return (
        f'<ExternalQuestion xmlns="{schema}">'
        f"<ExternalURL>{escape(url)}</ExternalURL>"
        f"<FrameHeight>{frame_height}</FrameHeight>"
        "</ExternalQuestion>"
    )


def qualification_requirements(spec: HitSpec, block_id: str | None) -> list[dict[str, Any]]:
    """The HIT's QualificationRequirements: the study's own qualification (whoever has it
    took part already, and can neither find, preview nor accept the HIT), the approval
    rate, the approved HITs and the locale."""
    reqs: list[dict[str, Any]] = []
    if block_id is not None:
        reqs.append(
            {
                "QualificationTypeId": block_id,
                "Comparator": "DoesNotExist",
                "ActionsGuarded": "DiscoverPreviewAndAccept",
            }
        )
    if spec.min_approval_rate is not None:
        reqs.append(
            {
                "QualificationTypeId": SYSTEM_QUALIFICATIONS["approval_rate"],
                "Comparator": "GreaterThanOrEqualTo",
                "IntegerValues": [spec.min_approval_rate],
                "ActionsGuarded": "DiscoverPreviewAndAccept",
            }
        )
    if spec.min_approved_hits is not None:
        reqs.append(
            {
                "QualificationTypeId": SYSTEM_QUALIFICATIONS["approved_hits"],
                "Comparator": "GreaterThanOrEqualTo",
                "IntegerValues": [spec.min_approved_hits],
                "ActionsGuarded": "DiscoverPreviewAndAccept",
            }
        )
    if spec.locales:
        values = []
        for loc in spec.locales:
            country, _, sub = loc.partition("-")
            values.append({"Country": country, **({"Subdivision": sub} if sub else {})})
        reqs.append(
            {
                "QualificationTypeId": SYSTEM_QUALIFICATIONS["locale"],
                "Comparator": "In",
                "LocaleValues": values,
                "ActionsGuarded": "DiscoverPreviewAndAccept",
            }
        )
    return reqs


@dataclass
class Plan:
    """What a command will do (or did): one line per action and the money it moves."""

    verb: str
    environment: str
    actions: list[dict[str, Any]] = field(default_factory=list)
    spend_cents: int = 0  # new money committed against the cap
    moves_cents: int = 0  # money paid out by it (approvals pay committed rewards)
    notes: list[str] = field(default_factory=list)
    done: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "verb": self.verb,
            "environment": self.environment,
            "actions": self.actions,
            "spend_usd": self.spend_cents / 100,
            "pays_usd": self.moves_cents / 100,
            "notes": self.notes,
            "done": self.done,
        }


def _error_code(exc: Exception) -> tuple[str, str]:
    response = getattr(exc, "response", None) or {}
    err = response.get("Error", {})
    return str(err.get("Code", type(exc).__name__)), str(err.get("Message", exc))


def _client_errors() -> tuple[type[Exception], ...]:
    from botocore.exceptions import BotoCoreError, ClientError

    return (ClientError, BotoCoreError)


def _iso(value: Any) -> str | None:
    if isinstance(value, datetime):
        if value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        text: str = value.astimezone(UTC).isoformat()
        return text.replace("+00:00", "Z")
    return None if value is None else str(value)


class Mturk:
    """The study's MTurk operations in one environment (``sandbox`` or ``live``)."""

    def __init__(
        self,
        client: Any,
        sessions: sessionmaker[Session],
        study: StudyConfig,
        environment: str,
        *,
        extra_hits: Sequence[str] = (),
        now: Callable[[], datetime] = utcnow,
    ) -> None:
        if environment not in ENDPOINTS:
            raise ValueError(f"environment must be sandbox or live, not {environment!r}")
        self.client = client
        self.sessions = sessions
        self.study = study
        self.environment = environment
        self.extra_hits = tuple(extra_hits)
        self.now = now

    # --- helpers ---------------------------------------------------------------------

    def _call(self, operation: str, **params: Any) -> dict[str, Any]:
        method = getattr(self.client, operation)
        try:
            return dict(method(**params))
        except _client_errors() as exc:
            code, message = _error_code(exc)
            raise MturkError(f"MTurk refused {operation}: {code}: {message}") from exc

    def _pages(self, operation: str, key: str, **params: Any) -> Iterator[dict[str, Any]]:
        token: str | None = None
        while True:
            page = self._call(operation, **params, **({"NextToken": token} if token else {}))
            yield from page.get(key, [])
            token = page.get("NextToken")
            if not token:
                return

    def _check(self, session: Session, plan: Plan, what: str) -> None:
        """The spend cap on ``plan``'s new spending; the refusal carries the plan."""
        try:
            ledger.check_spend(
                session,
                self.study,
                platform="mturk",
                environment=self.environment,
                new_cents=plan.spend_cents,
                what=what,
            )
        except ledger.SpendCapExceeded as exc:
            exc.plan = plan  # type: ignore[attr-defined]
            raise

    def balance(self) -> dict[str, Any]:
        """The requester account's balance (the sandbox always reports $10,000)."""
        answer = self._call("get_account_balance")
        return {
            "environment": self.environment,
            "available_usd": answer.get("AvailableBalance"),
            "on_hold_usd": answer.get("OnHoldBalance"),
        }

    def _check_balance(self, needed_cents: int) -> None:
        """Live only: refuse before anything is sent when the account cannot pay
        ``needed_cents`` (MTurk would refuse each request on its own, half way through)."""
        if self.environment != "live" or needed_cents <= 0:
            return
        available = cents(self.balance()["available_usd"] or "0")
        if available < needed_cents:
            raise ledger.Refused(
                f"the MTurk account has ${dollars(available)} available and this needs "
                f"${dollars(needed_cents)} (fees included): add funds on "
                "requester.mturk.com first. Nothing was sent."
            )

    def _postings(self, session: Session, kind: str) -> list[Posting]:
        return list(
            session.scalars(
                sa.select(Posting)
                .where(
                    Posting.study_id == self.study.id,
                    Posting.platform == "mturk",
                    Posting.environment == self.environment,
                    Posting.kind == kind,
                )
                .order_by(Posting.id)
            )
        )

    def _hit_ids(self, session: Session) -> list[str]:
        ids = [p.external_id for p in self._postings(session, "hit") if p.external_id]
        return list(dict.fromkeys([*ids, *self.extra_hits]))

    def _participants(self, session: Session) -> list[Participant]:
        """The study's MTurk participants who came through one of this environment's
        HITs (by the ``hitId`` of their link)."""
        hits = self._hit_ids(session)
        if not hits:
            return []
        return list(
            session.scalars(
                sa.select(Participant)
                .where(
                    Participant.study_id == self.study.id,
                    Participant.platform == "mturk",
                    Participant.hit_id.in_(hits),
                )
                .order_by(Participant.created_at, Participant.id)
            )
        )

    def _snapshot(self, session: Session) -> dict[str, dict[str, Any]]:
        """MTurk's assignments as the last reconcile stored them, by assignment id."""
        out: dict[str, dict[str, Any]] = {}
        for p in self._postings(session, "hit"):
            out.update(p.details.get("snapshot", {}))
        return out

    def _fetch_assignments(self) -> dict[str, dict[str, Any]]:
        """MTurk's submitted assignments of every HIT of the study, by assignment id, and
        stored on each HIT's posting as the snapshot dry runs plan from."""
        with self.sessions() as session:
            hits = self._hit_ids(session)
        found: dict[str, dict[str, Any]] = {}
        per_hit: dict[str, dict[str, dict[str, Any]]] = {}
        for hit in hits:
            per_hit[hit] = {}
            for a in self._pages(
                "list_assignments_for_hit",
                "Assignments",
                HITId=hit,
                MaxResults=100,
                AssignmentStatuses=list(SUBMITTED_THERE),
            ):
                row = {
                    "assignment_id": a["AssignmentId"],
                    "worker_id": a["WorkerId"],
                    "hit_id": a["HITId"],
                    "status": a["AssignmentStatus"],
                    "submitted_at": _iso(a.get("SubmitTime")),
                }
                per_hit[hit][a["AssignmentId"]] = row
                found[a["AssignmentId"]] = row
        with self.sessions() as session, session.begin():
            for p in self._postings(session, "hit"):
                if p.external_id in per_hit:
                    p.details = {
                        **p.details,
                        "snapshot": per_hit[p.external_id],
                        "reconciled_at": _iso(self.now()),
                    }
        return found

    def _reject_marks(
        self, participant: Participant | None, there: dict[str, Any] | None
    ) -> list[str]:
        """The ``[review] reject`` rules that mark this submission (none if MTurk does
        not list it as submitted and awaiting review)."""
        if there is None or there["status"] != "Submitted":
            return []
        rules = set(self.study.review.reject)
        marks = []
        if participant is None:
            if "unknown" in rules:
                marks.append("unknown")
            return marks
        if participant.status == "screened_out" and "screened_out" in rules:
            marks.append("screened_out")
        elif (
            participant.status not in ledger.FINISHED_STATUSES
            and participant.status != "screened_out"
            and "not_completed" in rules
        ):
            marks.append("not_completed")
        return marks

    # --- create-hit and the study's qualification ------------------------------------

    def _qualification_name(self) -> str:
        return f"assistlab {self.study.id}: took part"

    def block(self, *, dry_run: bool) -> Plan:
        """Create the study's qualification if it does not exist yet, and give it to every
        MTurk worker of this study or of ``excluded_studies`` who does not have it yet."""
        plan = Plan("block", self.environment)
        studies = [self.study.id, *self.study.excluded_studies]
        with self.sessions() as session:
            quals = self._postings(session, "qualification")
            qual = quals[0] if quals else None
            given = set(qual.details.get("workers", [])) if qual else set()
            workers = sorted(
                set(
                    session.scalars(
                        sa.select(Participant.worker_id).where(
                            Participant.study_id.in_(studies), Participant.platform == "mturk"
                        )
                    )
                )
                - given
            )
        qual_id = qual.external_id if qual is not None else None
        if qual_id is None:
            plan.actions.append(
                {"action": "CreateQualificationType", "name": self._qualification_name()}
            )
        plan.actions += [
            {"action": "AssociateQualificationWithWorker", "worker_id": w} for w in workers
        ]
        if dry_run:
            return plan
        if qual_id is None:
            qual_id = self._create_qualification()
        newly: list[str] = []
        try:
            for w in workers:
                self._call(
                    "associate_qualification_with_worker",
                    QualificationTypeId=qual_id,
                    WorkerId=w,
                    IntegerValue=1,
                    SendNotification=False,
                )
                newly.append(w)
        finally:
            with self.sessions() as session, session.begin():
                row = self._postings(session, "qualification")[0]
                row.details = {
                    **row.details,
                    "workers": sorted(set(row.details.get("workers", [])) | set(newly)),
                }
        plan.done += [{"action": "AssociateQualificationWithWorker", "worker_id": w} for w in newly]
        return plan

    def _create_qualification(self) -> str:
        name = self._qualification_name()
        params = {
            "Name": name,
            "Description": (
                f"Given by the requester to every worker who took part in the study "
                f"'{self.study.name}', so that nobody takes part twice."
            )[:2000],
            "QualificationTypeStatus": "Active",
            "Keywords": "assistlab",
        }
        try:
            answer = self._call("create_qualification_type", **params)
            qual_id = str(answer["QualificationType"]["QualificationTypeId"])
        except MturkError as exc:
            # created by an earlier run that crashed before recording it: MTurk refuses a
            # second type of the same name, so look the first one up
            qual_id = self._find_qualification(name) or ""
            if not qual_id:
                raise exc
        with self.sessions() as session, session.begin():
            session.add(
                Posting(
                    study_id=self.study.id,
                    platform="mturk",
                    environment=self.environment,
                    kind="qualification",
                    external_id=qual_id,
                    status="created",
                    committed_cents=0,
                    details={"name": name, "workers": []},
                )
            )
        return qual_id

    def _find_qualification(self, name: str) -> str | None:
        for q in self._pages(
            "list_qualification_types",
            "QualificationTypes",
            Query=name,
            MustBeRequestable=False,
            MustBeOwnedByCaller=True,
            MaxResults=100,
        ):
            if q.get("Name") == name:
                return str(q["QualificationTypeId"])
        return None

    def create_hit(self, spec: HitSpec, *, dry_run: bool) -> Plan:
        """Post a HIT: check the spend cap, bring the study's qualification up to date,
        write the posting ``pending`` with its token, create the HIT with that token, and
        record its id. A rerun after a crash finds the pending posting and retries it."""
        plan = Plan("create-hit", self.environment)
        with self.sessions() as session:
            pending = [p for p in self._postings(session, "hit") if p.status == "pending"]
        if pending:
            plan.notes.append(
                f"an earlier create-hit (posting {pending[0].id}) did not record MTurk's "
                "answer: it is retried with the same token and its first settings, which "
                "MTurk will not turn into a second HIT"
            )
        plan.spend_cents = 0 if pending else spec.committed_cents
        plan.actions += self.block(dry_run=True).actions
        plan.actions.append(
            {
                "action": "CreateHIT",
                "title": spec.title,
                "url": spec.url,
                "reward_usd": dollars(spec.reward_cents),
                "assignments": spec.assignments,
                "committed_usd": dollars(spec.committed_cents),
            }
        )
        with self.sessions() as session:
            self._check(
                session,
                plan,
                f"a HIT of {spec.assignments} assignments at ${dollars(spec.reward_cents)}",
            )
        if dry_run:
            return plan
        self._check_balance(plan.spend_cents)
        self.block(dry_run=False)
        qual_id = self._qualification_id()
        with self.sessions() as session, session.begin():
            pending = [p for p in self._postings(session, "hit") if p.status == "pending"]
            if pending:
                row = pending[0]
            else:
                n = len(self._postings(session, "hit"))
                token = ledger.request_token(self.study.id, "hit", self.environment, str(n))
                row = Posting(
                    study_id=self.study.id,
                    platform="mturk",
                    environment=self.environment,
                    kind="hit",
                    token=token,
                    status="pending",
                    committed_cents=spec.committed_cents,
                    details=self._hit_details(spec),
                )
                session.add(row)
                session.flush()
            row_id, token = row.id, str(row.token)
            details = dict(row.details)
        params = self._create_hit_params(details, qual_id, token)
        try:
            answer = self._call("create_hit", **params)
            hit = answer["HIT"]
        except MturkError:
            hit = self._find_hit(token)
            if hit is None:
                raise
            plan.notes.append("MTurk had created the HIT already (same token): recorded it")
        with self.sessions() as session, session.begin():
            row = session.get_one(Posting, row_id)
            row.external_id = str(hit["HITId"])
            row.status = "created"
            expiration = hit.get("Expiration")
            row.expires_at = expiration if isinstance(expiration, datetime) else None
            row.details = {**row.details, "hit_type_id": hit.get("HITTypeId")}
        group = hit.get("HITGroupId") or hit.get("HITTypeId")
        plan.done.append(
            {
                "action": "CreateHIT",
                "hit_id": hit["HITId"],
                "preview": f"{PREVIEW_URLS[self.environment]}{group}" if group else None,
            }
        )
        return plan

    def _qualification_id(self) -> str:
        with self.sessions() as session:
            quals = self._postings(session, "qualification")
            if not quals or quals[0].external_id is None:
                raise MturkError("the study's qualification was not recorded")
            return str(quals[0].external_id)

    @staticmethod
    def _hit_details(spec: HitSpec) -> dict[str, Any]:
        return {
            "url": spec.url,
            "title": spec.title,
            "description": spec.description,
            "keywords": list(spec.keywords),
            "reward_cents": spec.reward_cents,
            "assignments": spec.assignments,
            "lifetime_s": spec.lifetime_s,
            "duration_s": spec.duration_s,
            "auto_approve_s": spec.auto_approve_s,
            "min_approval_rate": spec.min_approval_rate,
            "min_approved_hits": spec.min_approved_hits,
            "locales": list(spec.locales),
            "frame_height": spec.frame_height,
        }

    def _create_hit_params(
        self, d: dict[str, Any], qual_id: str | None, token: str
    ) -> dict[str, Any]:
        spec = HitSpec(
            url=d["url"],
            title=d["title"],
            description=d["description"],
            keywords=tuple(d["keywords"]),
            reward_cents=d["reward_cents"],
            assignments=d["assignments"],
            lifetime_s=d["lifetime_s"],
            duration_s=d["duration_s"],
            auto_approve_s=d["auto_approve_s"],
            min_approval_rate=d["min_approval_rate"],
            min_approved_hits=d["min_approved_hits"],
            locales=tuple(d["locales"]),
            frame_height=d["frame_height"],
        )
        return {
            "MaxAssignments": spec.assignments,
            "AutoApprovalDelayInSeconds": spec.auto_approve_s,
            "LifetimeInSeconds": spec.lifetime_s,
            "AssignmentDurationInSeconds": spec.duration_s,
            "Reward": dollars(spec.reward_cents),
            "Title": spec.title,
            "Keywords": ", ".join(spec.keywords),
            "Description": spec.description,
            "Question": external_question(spec.url, spec.frame_height),
            "RequesterAnnotation": f"{ANNOTATION_PREFIX}{self.study.id}:{token}",
            "QualificationRequirements": qualification_requirements(spec, qual_id),
            "UniqueRequestToken": token,
        }

    def _find_hit(self, token: str) -> dict[str, Any] | None:
        annotation = f"{ANNOTATION_PREFIX}{self.study.id}:{token}"
        for hit in self._pages("list_hits", "HITs", MaxResults=100):
            if hit.get("RequesterAnnotation") == annotation:
                return hit
        return None

    # --- list and reconcile ----------------------------------------------------------

    def list_hits(self) -> list[dict[str, Any]]:
        """The study's HITs in this environment, as MTurk reports them now."""
        with self.sessions() as session:
            hits = self._hit_ids(session)
        out = []
        for hit_id in hits:
            hit = self._call("get_hit", HITId=hit_id)["HIT"]
            out.append(
                {
                    "hit_id": hit["HITId"],
                    "title": hit.get("Title"),
                    "status": hit.get("HITStatus"),
                    "reward_usd": hit.get("Reward"),
                    "assignments": hit.get("MaxAssignments"),
                    "available": hit.get("NumberOfAssignmentsAvailable"),
                    "pending": hit.get("NumberOfAssignmentsPending"),
                    "completed": hit.get("NumberOfAssignmentsCompleted"),
                    "expires": _iso(hit.get("Expiration")),
                    "created": _iso(hit.get("CreationTime")),
                }
            )
        return out

    def reconcile(self, *, apply: bool) -> dict[str, Any]:
        """MTurk's submitted assignments against the participant table (docs/requester.md
        "Reconcile"). With ``apply``, statuses here follow MTurk's decisions (approved,
        rejected) and attempts whose assignment deadline passed unsubmitted are marked
        ``returned``."""
        there = self._fetch_assignments()
        now = self.now()
        rows: list[dict[str, Any]] = []
        changed: list[dict[str, Any]] = []
        with self.sessions() as session, session.begin():
            details = {p.external_id: p.details for p in self._postings(session, "hit")}
            participants = self._participants(session)
            by_assignment = {p.assignment_id: p for p in participants}
            for aid, a in sorted(there.items()):
                p = by_assignment.get(aid)
                if p is None:
                    category = "unknown_here"
                elif p.status in ledger.FINISHED_STATUSES:
                    category = "matched"
                else:
                    category = "not_completed_here"
                rows.append(self._row(category, p, a))
            for p in participants:
                if p.assignment_id in there:
                    continue
                duration = details.get(p.hit_id, {}).get("duration_s", 0)
                deadline = p.created_at + timedelta(seconds=int(duration or 0))
                if p.status in ledger.FINISHED_STATUSES:
                    category = "submitted_here_not_there"
                elif p.status in ("returned", "abandoned", "screened_out"):
                    category = p.status
                elif duration and now > deadline:
                    category = "returned_or_abandoned"
                    if apply:
                        was = p.status
                        service.advance(session, p, "returned", now=now)
                        changed.append({"participant_id": p.id, "from": was, "to": "returned"})
                else:
                    category = "in_progress"
                rows.append(self._row(category, p, None))
            if apply:
                for row in rows:
                    p = by_assignment.get(row["assignment_id"])
                    target = {"Approved": "approved", "Rejected": "rejected"}.get(
                        row["mturk_status"] or ""
                    )
                    if p is None or target is None or p.status == target:
                        continue
                    if p.status == "bonused" and target == "approved":
                        continue
                    was = p.status
                    if was == "completed":
                        service.advance(session, p, "submitted", now=now)
                    if target in service.ALLOWED.get(p.status, ()):
                        service.advance(session, p, target, now=now)
                        changed.append({"participant_id": p.id, "from": was, "to": target})
        counts: dict[str, int] = {}
        for row in rows:
            counts[row["category"]] = counts.get(row["category"], 0) + 1
        return {
            "study": self.study.id,
            "environment": self.environment,
            "reconciled_at": _iso(now),
            "counts": counts,
            "rows": rows,
            "changed": changed,
        }

    def _row(
        self, category: str, p: Participant | None, a: dict[str, Any] | None
    ) -> dict[str, Any]:
        return {
            "category": category,
            "worker_id": a["worker_id"] if a else p.worker_id if p else None,
            "assignment_id": a["assignment_id"] if a else p.assignment_id if p else None,
            "hit_id": a["hit_id"] if a else p.hit_id if p else None,
            "mturk_status": a["status"] if a else None,
            "submitted_at": a["submitted_at"] if a else None,
            "participant_id": p.id if p else None,
            "status_here": p.status if p else None,
            "reject_rules": self._reject_marks(p, a),
        }

    # --- approve, reject ---------------------------------------------------------------

    def _review_plan(self, verb: str, there: dict[str, dict[str, Any]]) -> Plan:
        plan = Plan(verb, self.environment)
        with self.sessions() as session:
            participants = {p.assignment_id: p for p in self._participants(session)}
            hits = {p.external_id: p.details for p in self._postings(session, "hit")}
        for aid, a in sorted(there.items()):
            if a["status"] != "Submitted":
                continue
            p = participants.get(aid)
            marks = self._reject_marks(p, a)
            reward = int(hits.get(a["hit_id"], {}).get("reward_cents", 0))
            n = int(hits.get(a["hit_id"], {}).get("assignments", 1))
            base = {
                "assignment_id": aid,
                "worker_id": a["worker_id"],
                "participant_id": p.id if p else None,
                "status_here": p.status if p else None,
            }
            if verb == "approve" and not marks and p is not None:
                if p.status in ("completed", "submitted"):
                    plan.actions.append({"action": "ApproveAssignment", **base})
                    plan.moves_cents += reward + mturk_reward_fee_cents(reward, n)
            elif verb == "reject" and marks:
                plan.actions.append({"action": "RejectAssignment", **base, "rules": marks})
        return plan

    def approve(self, *, dry_run: bool, feedback: str | None = None) -> Plan:
        """Approve every submission MTurk awaits a decision on whose participant finished
        the trials here and that no ``[review]`` rule marks. Approving pays the reward the
        HIT committed (no new spending against the cap)."""
        there = self._snapshot_or_fetch(dry_run)
        plan = self._review_plan("approve", there)
        if dry_run:
            plan.notes.append(self._snapshot_note())
            return plan
        for action in plan.actions:
            params: dict[str, Any] = {"AssignmentId": action["assignment_id"]}
            if feedback:
                params["RequesterFeedback"] = feedback
            outcome = self._decide("approve_assignment", params, "Approved")
            self._record_decision(action["participant_id"], "approved")
            plan.done.append({**action, "outcome": outcome})
        return plan

    def reject(self, *, dry_run: bool, reason: str | None = None) -> Plan:
        """Reject the submissions the study's ``[review] reject`` rules mark (none when
        the study names no rule), with ``reason`` or ``[review] reason``."""
        if not self.study.review.reject:
            raise ledger.Refused(
                "the study file's [review] reject names no rule, so nothing may be "
                "rejected: rejecting harms a worker's record. Add the rules that apply "
                "(unknown, not_completed, screened_out) to [review] reject first"
            )
        there = self._snapshot_or_fetch(dry_run)
        plan = self._review_plan("reject", there)
        text = reason or self.study.review.reason
        if dry_run:
            plan.notes += [self._snapshot_note(), f"workers would read: {text!r}"]
            return plan
        for action in plan.actions:
            params = {"AssignmentId": action["assignment_id"], "RequesterFeedback": text}
            outcome = self._decide("reject_assignment", params, "Rejected")
            if action["participant_id"] is not None:
                self._record_decision(action["participant_id"], "rejected")
            plan.done.append({**action, "outcome": outcome})
        return plan

    def _snapshot_note(self) -> str:
        with self.sessions() as session:
            times = [
                str(p.details["reconciled_at"])
                for p in self._postings(session, "hit")
                if p.details.get("reconciled_at")
            ]
        if not times:
            return (
                "MTurk's assignments were never read here: run `assistlab mturk reconcile` "
                "first (a dry run sends no request)"
            )
        return (
            f"planned from MTurk's assignments as read at {min(times)} (`assistlab mturk "
            "reconcile` reads them afresh)"
        )

    def _snapshot_or_fetch(self, dry_run: bool) -> dict[str, dict[str, Any]]:
        if not dry_run:
            return self._fetch_assignments()
        with self.sessions() as session:
            return self._snapshot(session)

    def _decide(self, operation: str, params: dict[str, Any], target: str) -> str:
        """Approve or reject one assignment; if MTurk refuses because it is decided
        already (an auto-approval, an earlier run), say what it is now."""
        try:
            self._call(operation, **params)
            return target.lower()
        except MturkError:
            now = self._call("get_assignment", AssignmentId=params["AssignmentId"])
            status = now["Assignment"]["AssignmentStatus"]
            if status == target:
                return f"{target.lower()} already"
            raise

    def _record_decision(self, participant_id: str, status: str) -> None:
        with self.sessions() as session, session.begin():
            p = session.get(Participant, participant_id)
            if p is None or p.status == status or p.status == "bonused":
                return
            if p.status == "completed":
                service.advance(session, p, "submitted")
            if status in service.ALLOWED.get(p.status, ()):
                service.advance(session, p, status)

    # --- bonuses -----------------------------------------------------------------------

    def bonus_plan(self) -> tuple[Plan, list[ledger.BonusDue], list[Payment]]:
        """Who is owed a bonus: approved participants with a bonus above 0 and no row in
        the ledger yet (new), and the ledger's pending rows (retried)."""
        plan = Plan("bonus", self.environment)
        with self.sessions() as session:
            new: list[ledger.BonusDue] = []
            for p in self._participants(session):
                if p.status not in ledger.BONUS_STATUSES:
                    continue
                if ledger.payment_for(session, p.id, self.environment) is not None:
                    continue
                due = ledger.bonus_due(session, self.study, p, platform="mturk")
                if due.amount_cents > 0:
                    new.append(due)
            pending = [
                r
                for r in ledger.ledger_rows(
                    session, self.study.id, platform="mturk", environment=self.environment
                )
                if r.status == "pending"
            ]
            for r in pending:
                session.expunge(r)
        for r in pending:
            plan.actions.append(
                {
                    "action": "SendBonus (retry)",
                    "payment_id": r.id,
                    "worker_id": r.worker_id,
                    "assignment_id": r.assignment_id,
                    "bonus_usd": dollars(r.amount_cents),
                    "fee_usd": dollars(r.fee_cents),
                    "token": r.token,
                }
            )
            plan.moves_cents += r.amount_cents + r.fee_cents
        for due in new:
            plan.actions.append(
                {
                    "action": "SendBonus",
                    "participant_id": due.participant.id,
                    "worker_id": due.participant.worker_id,
                    "assignment_id": due.participant.assignment_id,
                    "bonus_usd": dollars(due.amount_cents),
                    "fee_usd": dollars(due.fee_cents),
                }
            )
            plan.spend_cents += due.amount_cents + due.fee_cents
            plan.moves_cents += due.amount_cents + due.fee_cents
        return plan, new, pending

    def bonus(self, *, dry_run: bool, stale_after: timedelta = timedelta(hours=12)) -> Plan:
        """Pay every bonus owed (:meth:`bonus_plan`) through the ledger.

        New bonuses are written ``pending`` (all of them, in one transaction, after the
        spend cap check) before any is sent. Each request carries the row's token and is
        counted (``attempts``, ``sent_at``) before it goes out; the answer marks the row
        ``paid``. A pending row is sent again with the same token, which MTurk refuses to
        pay twice: that refusal, confirmed by ListBonusPayments, marks it paid. MTurk
        keeps a token 24 hours, so a row never sent from this ledger, or last sent more
        than ``stale_after`` ago, is first looked up with ListBonusPayments and only sent
        if MTurk has no such bonus for the assignment."""
        plan, new, _ = self.bonus_plan()
        with self.sessions() as session:
            self._check(session, plan, f"{len(new)} new bonus(es)")
        if dry_run:
            return plan
        self._check_balance(plan.moves_cents)
        reason = self.study.review.bonus_reason
        with self.sessions() as session, session.begin():
            self._check(session, plan, f"{len(new)} new bonus(es)")
            for due in new:
                p = session.get_one(Participant, due.participant.id)
                fresh = ledger.bonus_due(session, self.study, p, platform="mturk")
                ledger.pending_payment(
                    session,
                    self.study,
                    fresh,
                    platform="mturk",
                    environment=self.environment,
                    reason=reason,
                )
        with self.sessions() as session:
            ids = [
                r.id
                for r in ledger.ledger_rows(
                    session, self.study.id, platform="mturk", environment=self.environment
                )
                if r.status == "pending"
            ]
        for payment_id in ids:
            plan.done.append(self._pay(payment_id, stale_after))
        return plan

    def _pay(self, payment_id: int, stale_after: timedelta) -> dict[str, Any]:
        with self.sessions() as session:
            row = session.get_one(Payment, payment_id)
            session.expunge(row)
        result = {
            "payment_id": row.id,
            "worker_id": row.worker_id,
            "assignment_id": row.assignment_id,
            "bonus_usd": dollars(row.amount_cents),
            "token": row.token,
        }
        # The token protects a resend for 24 hours. A row never sent from this ledger may
        # still have been paid (a database restored from an older backup, a bonus paid by
        # hand), and one sent long ago is past its token's life: for both, MTurk's own
        # list of the assignment's bonuses is asked first.
        if row.sent_at is None or self.now() - row.sent_at > stale_after:
            if self._bonus_on_mturk(row):
                self._mark(payment_id, paid=True, note=None)
                return {**result, "outcome": "paid already (found by ListBonusPayments)"}
        with self.sessions() as session, session.begin():
            live = session.get_one(Payment, payment_id)
            live.attempts += 1
            live.sent_at = self.now()
        try:
            self.client.send_bonus(
                WorkerId=row.worker_id,
                BonusAmount=dollars(row.amount_cents),
                AssignmentId=row.assignment_id,
                Reason=row.reason,
                UniqueRequestToken=row.token,
            )
        except _client_errors() as exc:
            code, message = _error_code(exc)
            if row.sent_at is not None:
                # a resend: MTurk refuses a token it has paid under; make sure it is that
                if self._bonus_on_mturk(row):
                    self._mark(payment_id, paid=True, note=None)
                    return {**result, "outcome": "paid already (MTurk knew the token)"}
            self._mark(payment_id, paid=False, note=f"{code}: {message}")
            return {**result, "outcome": f"not paid: {code}: {message}"}
        self._mark(payment_id, paid=True, note=None)
        return {**result, "outcome": "paid"}

    def _bonus_on_mturk(self, row: Payment) -> bool:
        for b in self._pages(
            "list_bonus_payments", "BonusPayments", AssignmentId=row.assignment_id, MaxResults=100
        ):
            if b.get("WorkerId") == row.worker_id and cents(b.get("BonusAmount", "0")) == (
                row.amount_cents
            ):
                return True
        return False

    def _mark(self, payment_id: int, *, paid: bool, note: str | None) -> None:
        with self.sessions() as session, session.begin():
            row = session.get_one(Payment, payment_id)
            if paid:
                ledger.mark_paid(session, row, now=self.now())
            else:
                row.error = note

    # --- expire ------------------------------------------------------------------------

    def expire(self, hit_ids: Iterable[str] | None, *, dry_run: bool) -> Plan:
        """Stop offering the study's HITs (all of them, or ``hit_ids``): MTurk's
        UpdateExpirationForHIT to a time in the past. Workers who accepted one can still
        submit it; unfilled assignments cost nothing."""
        plan = Plan("expire", self.environment)
        with self.sessions() as session:
            rows = [p for p in self._postings(session, "hit") if p.status == "created"]
            known = {p.external_id for p in rows}
        wanted = list(hit_ids) if hit_ids is not None else sorted(x for x in known if x)
        unknown = [h for h in wanted if h not in known]
        if unknown:
            raise ledger.Refused(
                f"not a live HIT of study {self.study.id} in the {self.environment}: "
                f"{', '.join(unknown)} (`assistlab mturk list` shows its HITs)"
            )
        plan.actions = [{"action": "UpdateExpirationForHIT", "hit_id": h} for h in wanted]
        if dry_run:
            return plan
        past = datetime(2015, 1, 1, tzinfo=UTC)
        for h in wanted:
            self._call("update_expiration_for_hit", HITId=h, ExpireAt=past)
            with self.sessions() as session, session.begin():
                row = session.scalar(
                    sa.select(Posting).where(
                        Posting.platform == "mturk",
                        Posting.environment == self.environment,
                        Posting.external_id == h,
                    )
                )
                if row is not None:
                    row.status = "expired"
                    row.expires_at = self.now()
            plan.done.append({"action": "UpdateExpirationForHIT", "hit_id": h})
        return plan
