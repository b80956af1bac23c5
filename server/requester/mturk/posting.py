"""Posting the study on MTurk: the HIT a study file describes (:class:`HitSpec`, an
ExternalQuestion pointing at the study's page, the qualification requirements), the
study's own qualification kept on every worker who took part (``block``), posting a HIT
behind the spend cap and a request token (``create_hit``), listing the study's HITs and
taking them down (``expire``)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any
from xml.sax.saxutils import escape

import sqlalchemy as sa

from server.requester import ledger
from server.requester.cost import cents, dollars, mturk_reward_fee_cents
from server.requester.mturk.client import PREVIEW_URLS, MturkError, iso
from server.requester.mturk.records import MturkRecords, Plan
from server.study.config import StudyConfig
from server.study.models.payment import Posting
from server.study.models.study import Participant

__all__ = [
    "SYSTEM_QUALIFICATIONS",
    "HitSpec",
    "MturkPosting",
    "external_question",
    "hit_spec",
    "qualification_requirements",
]

# MTurk's system qualification types (the same ids in the sandbox and live).
SYSTEM_QUALIFICATIONS = {
    "approval_rate": "000000000000000000L0",  # Worker_PercentAssignmentsApproved
    "approved_hits": "00000000000000000040",  # Worker_NumberHITsApproved
    "locale": "00000000000000000071",  # Worker_Locale
}
ANNOTATION_PREFIX = "assistlab:"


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


class MturkPosting(MturkRecords):
    """The study's HITs and its qualification on MTurk."""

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
                    "expires": iso(hit.get("Expiration")),
                    "created": iso(hit.get("CreationTime")),
                }
            )
        return out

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
