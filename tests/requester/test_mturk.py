"""``assistlab mturk``'s requests, checked by botocore's Stubber against MTurk's real API
model (every parameter's name and type is validated before the stub answers), and the
ledger's promise: a bonus is never paid twice, whatever crashes between the request
and the ledger's update.

Each test runs on a fresh, migrated SQLite file and, with ASSISTLAB_TEST_POSTGRES_URL,
on a fresh PostgreSQL database.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import boto3
import pytest
import sqlalchemy as sa
from botocore.stub import ANY, Stubber
from sqlalchemy.orm import Session, sessionmaker

from server.bots.local import ROOT
from server.cli import main
from server.db import make_engine, session_factory, upgrade
from server.requester import ledger
from server.requester.mturk.client import ENDPOINTS
from server.requester.mturk.operations import Mturk
from server.requester.mturk.posting import SYSTEM_QUALIFICATIONS, hit_spec
from server.study.config import StudyConfig, parse_study
from server.study.models.payment import Payment, Posting
from server.study.models.study import Episode, Participant
from server.study.service import ensure_study

STUDY = """
id = "pay-test"
name = "Payment test"
maps = ["open"]
conditions = ["direct", "learned"]
trials_per_participant = 2
excluded_studies = ["pilot"]

[payment]
base_usd = 1.5
bonus_per_point_usd = 0.02
bonus_cap_usd = 1.0
reference_cost = 100.0
spend_cap_usd = 40.0

[mturk]
assignments = 9
keywords = ["game", "robot"]
locales = ["US", "CA"]

[review]
reject = ["unknown", "not_completed"]
"""
PILOT = 'id = "pilot"\nname = "Pilot"\nmaps = ["open"]\nconditions = ["direct"]\n'
URL = "https://study.example.org/study"
T0 = datetime(2026, 12, 1, 12, 0, tzinfo=UTC)
HIT = "3HITAAAAAAAAAAAAAAAAAAAAAAAAAA"
QUAL = "3QUALAAAAAAAAAAAAAAAAAAAAAAAAA"


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'pay.db'}"
    else:
        url = request.getfixturevalue("postgres_url")
    upgrade(url)
    return url


@pytest.fixture
def study() -> StudyConfig:
    return parse_study(STUDY, source="pay-test.toml")


@pytest.fixture
def sessions(db_url: str, study: StudyConfig) -> Iterator[sessionmaker[Session]]:
    engine = make_engine(db_url)
    factory = session_factory(engine)
    with factory() as s:
        ensure_study(s, study)
        ensure_study(s, parse_study(PILOT, source="pilot.toml"))
        s.commit()
    try:
        yield factory
    finally:
        engine.dispose()


def _client() -> Any:
    return boto3.client(
        "mturk",
        region_name="us-east-1",
        endpoint_url=ENDPOINTS["sandbox"],
        aws_access_key_id="testing",
        aws_secret_access_key="testing",
    )


@pytest.fixture
def stubbed() -> Iterator[tuple[Any, Stubber]]:
    client = _client()
    with Stubber(client) as stubber:
        yield client, stubber
        stubber.assert_no_pending_responses()


def _participant(
    s: Session,
    worker: str,
    assignment: str,
    status: str,
    *,
    study_id: str = "pay-test",
    hit: str | None = HIT,
    cost: float | None = None,
    created: datetime = T0,
) -> Participant:
    p = Participant(
        study_id=study_id,
        platform="mturk",
        worker_id=worker,
        assignment_id=assignment,
        hit_id=hit,
        status=status,
        condition="learned",
        created_at=created,
    )
    s.add(p)
    s.flush()
    if cost is not None:
        for i, c in enumerate((cost / 2, cost / 2)):
            s.add(
                Episode(
                    participant_id=p.id,
                    study_id=study_id,
                    trial_index=i + 1,
                    attempt=0,
                    practice=False,
                    condition="learned",
                    map_name="open",
                    map_digest="x",
                    goal=0,
                    started_at=created,
                    ended_at=created,
                    outcome="reached",
                    n_steps=10,
                    user_cost=c,
                    total_time=10.0,
                    n_inputs=10,
                )
            )
        # a practice trial and a restarted attempt: neither counts for the bonus
        s.add(
            Episode(
                participant_id=p.id,
                study_id=study_id,
                trial_index=0,
                attempt=0,
                practice=True,
                condition="direct",
                map_name="open",
                map_digest="x",
                goal=0,
                started_at=created,
                outcome="reached",
                n_steps=5,
                user_cost=500.0,
                total_time=5.0,
                n_inputs=5,
            )
        )
    return p


def _hit_posting(s: Session, *, reward_cents: int = 150, assignments: int = 9) -> None:
    s.add(
        Posting(
            study_id="pay-test",
            platform="mturk",
            environment="sandbox",
            kind="hit",
            external_id=HIT,
            token="assistlab-hit-token",
            status="created",
            committed_cents=assignments * (reward_cents + 30),
            details={
                "reward_cents": reward_cents,
                "assignments": assignments,
                "duration_s": 3600,
            },
        )
    )


def _assignment(aid: str, worker: str, status: str = "Submitted") -> dict[str, Any]:
    return {
        "AssignmentId": aid,
        "WorkerId": worker,
        "HITId": HIT,
        "AssignmentStatus": status,
        "SubmitTime": T0 + timedelta(minutes=20),
    }


def _turk(client: Any, sessions: sessionmaker[Session], study: StudyConfig, **kw: Any) -> Mturk:
    return Mturk(
        client, sessions, study, "sandbox", now=kw.pop("now", lambda: T0 + timedelta(hours=3)), **kw
    )


# --- create-hit and the study's qualification ------------------------------------------


def test_create_hit_blocks_earlier_workers_and_asks_for_the_qualifications(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed
    with sessions.begin() as s:
        _participant(s, "A1EARLIER", "ASG1", "approved", hit=None)
        _participant(s, "A2PILOT", "ASG2", "submitted", study_id="pilot", hit=None)
        _participant(s, "A3OTHERPLATFORM", "ASG3", "submitted", hit=None).platform = "prolific"
    stubber.add_response(
        "create_qualification_type",
        {"QualificationType": {"QualificationTypeId": QUAL, "Name": "assistlab pay-test"}},
        {
            "Name": "assistlab pay-test: took part",
            "Description": ANY,
            "QualificationTypeStatus": "Active",
            "Keywords": "assistlab",
        },
    )
    for worker in ("A1EARLIER", "A2PILOT"):  # this study's and the excluded study's
        stubber.add_response(
            "associate_qualification_with_worker",
            {},
            {
                "QualificationTypeId": QUAL,
                "WorkerId": worker,
                "IntegerValue": 1,
                "SendNotification": False,
            },
        )
    token = ledger.request_token("pay-test", "hit", "sandbox", "0")
    stubber.add_response(
        "create_hit",
        {
            "HIT": {
                "HITId": HIT,
                "HITTypeId": "3TYPE",
                "HITGroupId": "3GROUP",
                "Expiration": T0 + timedelta(days=3),
            }
        },
        {
            "MaxAssignments": 9,
            "AutoApprovalDelayInSeconds": 3 * 86400,
            "LifetimeInSeconds": 72 * 3600,
            "AssignmentDurationInSeconds": 3600,
            "Reward": "1.50",
            "Title": "Payment test",
            "Keywords": "game, robot",
            "Description": study.consent.description,
            "Question": (
                '<ExternalQuestion xmlns="http://mechanicalturk.amazonaws.com/'
                'AWSMechanicalTurkDataSchemas/2006-07-14/ExternalQuestion.xsd">'
                f"<ExternalURL>{URL}?a=1&amp;b=2</ExternalURL><FrameHeight>0</FrameHeight>"
                "</ExternalQuestion>"
            ),
            "RequesterAnnotation": f"assistlab:pay-test:{token}",
            "QualificationRequirements": [
                {
                    "QualificationTypeId": QUAL,
                    "Comparator": "DoesNotExist",
                    "ActionsGuarded": "DiscoverPreviewAndAccept",
                },
                {
                    "QualificationTypeId": SYSTEM_QUALIFICATIONS["approval_rate"],
                    "Comparator": "GreaterThanOrEqualTo",
                    "IntegerValues": [95],
                    "ActionsGuarded": "DiscoverPreviewAndAccept",
                },
                {
                    "QualificationTypeId": SYSTEM_QUALIFICATIONS["approved_hits"],
                    "Comparator": "GreaterThanOrEqualTo",
                    "IntegerValues": [100],
                    "ActionsGuarded": "DiscoverPreviewAndAccept",
                },
                {
                    "QualificationTypeId": SYSTEM_QUALIFICATIONS["locale"],
                    "Comparator": "In",
                    "LocaleValues": [{"Country": "US"}, {"Country": "CA"}],
                    "ActionsGuarded": "DiscoverPreviewAndAccept",
                },
            ],
            "UniqueRequestToken": token,
        },
    )
    plan = _turk(client, sessions, study).create_hit(
        hit_spec(study, f"{URL}?a=1&b=2"), dry_run=False
    )
    assert plan.done[-1]["hit_id"] == HIT
    assert plan.done[-1]["preview"].endswith("groupId=3GROUP")
    assert plan.spend_cents == 9 * (150 + 30)  # 9 assignments: MTurk's 20% fee
    with sessions() as s:
        hit = s.scalar(sa.select(Posting).where(Posting.kind == "hit"))
        qual = s.scalar(sa.select(Posting).where(Posting.kind == "qualification"))
        assert hit is not None
        assert qual is not None
        assert (hit.external_id, hit.status, hit.committed_cents) == (HIT, "created", 1620)
        assert hit.token == token
        assert qual.external_id == QUAL
        assert qual.details["workers"] == ["A1EARLIER", "A2PILOT"]
        assert ledger.environment_spend_cents(s, "pay-test", "mturk", "sandbox") == 1620


def test_the_qualification_is_given_only_to_workers_who_do_not_have_it_yet(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed
    with sessions.begin() as s:
        s.add(
            Posting(
                study_id="pay-test",
                platform="mturk",
                environment="sandbox",
                kind="qualification",
                external_id=QUAL,
                status="created",
                details={"workers": ["A1OLD"]},
            )
        )
        _participant(s, "A1OLD", "ASG1", "approved")
        _participant(s, "A2NEW", "ASG2", "started")
    stubber.add_response(
        "associate_qualification_with_worker",
        {},
        {
            "QualificationTypeId": QUAL,
            "WorkerId": "A2NEW",
            "IntegerValue": 1,
            "SendNotification": False,
        },
    )
    plan = _turk(client, sessions, study).block(dry_run=False)
    assert [d["worker_id"] for d in plan.done] == ["A2NEW"]


def test_a_hit_too_dear_for_the_spend_cap_is_refused_before_any_request(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, _ = stubbed  # nothing stubbed: any request would fail the test
    with sessions.begin() as s:
        _hit_posting(s)  # $16.20 committed already
    turk = _turk(client, sessions, study)
    # 9 x (1.50 + 0.30) = 16.20 more is 32.40 <= 40: would pass; 2.50 a HIT would not
    with pytest.raises(ledger.SpendCapExceeded, match=r"\$40\.00"):
        turk.create_hit(hit_spec(study, URL, reward_usd=2.5), dry_run=False)
    with pytest.raises(ledger.SpendCapExceeded, match=r"\$23\.80 is left"):
        turk.create_hit(hit_spec(study, URL, reward_usd=2.5), dry_run=True)
    with sessions() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Posting)) == 1


# --- reconcile --------------------------------------------------------------------------


def _population(s: Session) -> dict[str, Participant]:
    late = T0 - timedelta(hours=5)  # a deadline (1 h) long past at T0 + 3 h
    return {
        "matched": _participant(s, "A1MATCHED", "ASG1", "submitted", cost=40.0),
        "finished_not_there": _participant(s, "A2FINISHED", "ASG2", "completed", cost=60.0),
        "not_completed": _participant(s, "A3GAVEUP", "ASG3", "started", created=late),
        "gone": _participant(s, "A4GONE", "ASG4", "started", created=late),
        "playing": _participant(
            s, "A5PLAYING", "ASG5", "started", created=T0 + timedelta(hours=2, minutes=50)
        ),
        "approved_there": _participant(s, "A6AUTO", "ASG6", "submitted", cost=90.0),
    }


def _list_assignments(stubber: Stubber) -> None:
    """MTurk's submitted assignments of the HIT, over two pages."""
    expected = {
        "HITId": HIT,
        "MaxResults": 100,
        "AssignmentStatuses": ["Submitted", "Approved", "Rejected"],
    }
    stubber.add_response(
        "list_assignments_for_hit",
        {
            "Assignments": [_assignment("ASG1", "A1MATCHED"), _assignment("ASG9", "A9STRANGER")],
            "NextToken": "page2",
            "NumResults": 2,
        },
        expected,
    )
    stubber.add_response(
        "list_assignments_for_hit",
        {
            "Assignments": [
                _assignment("ASG3", "A3GAVEUP"),
                _assignment("ASG6", "A6AUTO", "Approved"),
            ],
            "NumResults": 2,
        },
        {**expected, "NextToken": "page2"},
    )


def test_reconcile_sorts_every_assignment_and_participant_into_its_category(
    stubbed: tuple[Any, Stubber],
    sessions: sessionmaker[Session],
    study: StudyConfig,
    tmp_path: Path,
) -> None:
    client, stubber = stubbed
    with sessions.begin() as s:
        _hit_posting(s)
        people = _population(s)
        ids = {k: p.id for k, p in people.items()}
    _list_assignments(stubber)
    rec = _turk(client, sessions, study).reconcile(apply=True)
    by_assignment = {r["assignment_id"]: r for r in rec["rows"]}
    assert {a: r["category"] for a, r in by_assignment.items()} == {
        "ASG1": "matched",
        "ASG9": "unknown_here",
        "ASG3": "not_completed_here",
        "ASG6": "matched",
        "ASG2": "submitted_here_not_there",
        "ASG4": "returned_or_abandoned",
        "ASG5": "in_progress",
    }
    assert by_assignment["ASG9"]["reject_rules"] == ["unknown"]
    assert by_assignment["ASG3"]["reject_rules"] == ["not_completed"]
    assert by_assignment["ASG1"]["reject_rules"] == []
    assert rec["counts"]["matched"] == 2
    with sessions() as s:
        status = {k: s.get_one(Participant, i).status for k, i in ids.items()}
        # --apply: MTurk's auto-approval is copied; the attempt past its deadline returned
        assert status["approved_there"] == "approved"
        assert status["gone"] == "returned"
        assert status["playing"] == "started"
        assert status["not_completed"] == "started"  # its fate is reject's, not reconcile's
        snapshot = s.scalar(sa.select(Posting).where(Posting.kind == "hit"))
        assert snapshot is not None
        assert set(snapshot.details["snapshot"]) == {"ASG1", "ASG9", "ASG3", "ASG6"}
    # the dry runs of approve and reject plan from it, with no request (none is stubbed)
    turk = _turk(client, sessions, study)
    approve = turk.approve(dry_run=True)
    assert [a["assignment_id"] for a in approve.actions] == ["ASG1"]
    assert "planned from MTurk's assignments as read at" in approve.notes[0]
    reject = turk.reject(dry_run=True)
    assert sorted(a["assignment_id"] for a in reject.actions) == ["ASG3", "ASG9"]


# --- approve, reject --------------------------------------------------------------------


def test_approve_only_finished_unmarked_submissions_and_reject_only_marked_ones(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed
    with sessions.begin() as s:
        _hit_posting(s)
        people = _population(s)
        ids = {k: p.id for k, p in people.items()}
    _list_assignments(stubber)
    stubber.add_response("approve_assignment", {}, {"AssignmentId": "ASG1"})
    turk = _turk(client, sessions, study)
    plan = turk.approve(dry_run=False)
    assert [d["assignment_id"] for d in plan.done] == ["ASG1"]
    assert plan.moves_cents == 150 + 30
    # reject: the unknown assignment and the unfinished participant, with the reason
    _list_assignments(stubber)
    for aid in ("ASG3", "ASG9"):
        stubber.add_response(
            "reject_assignment", {}, {"AssignmentId": aid, "RequesterFeedback": study.review.reason}
        )
    plan = turk.reject(dry_run=False)
    assert sorted(d["assignment_id"] for d in plan.done) == ["ASG3", "ASG9"]
    with sessions() as s:
        assert s.get_one(Participant, ids["matched"]).status == "approved"
        assert s.get_one(Participant, ids["not_completed"]).status == "started"  # no move
        assert s.get_one(Participant, ids["finished_not_there"]).status == "completed"


def test_approving_what_mturk_approved_already_is_recorded_not_an_error(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed
    with sessions.begin() as s:
        _hit_posting(s)
        pid = _participant(s, "A1MATCHED", "ASG1", "submitted").id
    stubber.add_response(
        "list_assignments_for_hit",
        {"Assignments": [_assignment("ASG1", "A1MATCHED")]},
        {
            "HITId": HIT,
            "MaxResults": 100,
            "AssignmentStatuses": ["Submitted", "Approved", "Rejected"],
        },
    )
    stubber.add_client_error(
        "approve_assignment",
        "RequestError",
        "This operation can be called with a status of: Submitted",
        expected_params={"AssignmentId": "ASG1"},
    )
    stubber.add_response(
        "get_assignment",
        {"Assignment": _assignment("ASG1", "A1MATCHED", "Approved"), "HIT": {"HITId": HIT}},
        {"AssignmentId": "ASG1"},
    )
    plan = _turk(client, sessions, study).approve(dry_run=False)
    assert plan.done[0]["outcome"] == "approved already"
    with sessions() as s:
        assert s.get_one(Participant, pid).status == "approved"


def test_reject_refuses_when_the_study_names_no_rule(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, _ = stubbed
    lenient = study.model_copy(update={"review": study.review.model_copy(update={"reject": []})})
    with pytest.raises(ledger.Refused, match=r"\[review\] reject names no rule"):
        _turk(client, sessions, lenient).reject(dry_run=False)


# --- bonuses and the ledger -------------------------------------------------------------


def _approved(sessions: sessionmaker[Session], cost: float = 40.0) -> str:
    with sessions.begin() as s:
        _hit_posting(s)
        return _participant(s, "A1MATCHED", "ASG1", "approved", cost=cost).id


def _send_bonus(stubber: Stubber, token: str, error: str | None = None) -> None:
    # (100 - 40) points x $0.02 = $1.20, capped at $1.00
    params = {
        "WorkerId": "A1MATCHED",
        "BonusAmount": "1.00",
        "AssignmentId": "ASG1",
        "Reason": "A bonus for efficient play in the robot game. Thank you for taking part!",
        "UniqueRequestToken": token,
    }
    if error is None:
        stubber.add_response("send_bonus", {}, params)
    else:
        stubber.add_client_error(
            "send_bonus", "RequestError", error, http_status_code=400, expected_params=params
        )


def _list_bonuses(stubber: Stubber, paid: bool) -> None:
    stubber.add_response(
        "list_bonus_payments",
        {
            "BonusPayments": [
                {
                    "WorkerId": "A1MATCHED",
                    "BonusAmount": "1.00",
                    "AssignmentId": "ASG1",
                    "Reason": "r",
                    "GrantTime": T0,
                }
            ]
            if paid
            else [],
            "NumResults": int(paid),
        },
        {"AssignmentId": "ASG1", "MaxResults": 100},
    )


def test_bonus_is_computed_from_the_rule_and_the_stored_trials_and_paid_once(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed
    pid = _approved(sessions)
    token = ledger.request_token("pay-test", pid, "bonus", "sandbox")
    _list_bonuses(stubber, paid=False)  # MTurk has no bonus for the assignment yet
    _send_bonus(stubber, token)
    turk = _turk(client, sessions, study)
    plan = turk.bonus(dry_run=False)
    assert [d["outcome"] for d in plan.done] == ["paid"]
    assert plan.spend_cents == 100 + 20  # the bonus and MTurk's 20%
    # a second run finds nothing owed and sends nothing (no stub is queued)
    again = turk.bonus(dry_run=False)
    assert again.actions == []
    assert again.done == []
    with sessions() as s:
        row = s.scalar(sa.select(Payment))
        assert row is not None
        assert (row.status, row.amount_cents, row.fee_cents, row.attempts) == ("paid", 100, 20, 1)
        assert row.rule["scored_cost"] == pytest.approx(40.0)  # practice trial left out
        assert s.get_one(Participant, pid).status == "bonused"


class Crash(Exception):
    """The process dies between MTurk's answer and the ledger's update."""


def test_a_crash_after_the_bonus_request_is_retried_with_the_same_token_and_pays_once(
    stubbed: tuple[Any, Stubber],
    sessions: sessionmaker[Session],
    study: StudyConfig,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    client, stubber = stubbed
    pid = _approved(sessions)
    token = ledger.request_token("pay-test", pid, "bonus", "sandbox")
    _list_bonuses(stubber, paid=False)
    _send_bonus(stubber, token)  # MTurk pays...

    def crash(*args: Any, **kwargs: Any) -> None:
        raise Crash

    monkeypatch.setattr(ledger, "mark_paid", crash)  # ...and the ledger never hears of it
    with pytest.raises(Crash):
        _turk(client, sessions, study).bonus(dry_run=False)
    monkeypatch.undo()
    with sessions() as s:
        row = s.scalar(sa.select(Payment))
        assert row is not None
        assert (row.status, row.attempts, row.token) == ("pending", 1, token)
        assert row.sent_at is not None
    # The rerun (a new process: a new Mturk) sends the same token; MTurk refuses a token it
    # has paid under, and ListBonusPayments confirms the bonus: the row becomes paid.
    _send_bonus(
        stubber,
        token,
        error=f"The value of UniqueRequestToken {token} has already been used (RequestId x)",
    )
    _list_bonuses(stubber, paid=True)
    plan = _turk(client, sessions, study, now=lambda: T0 + timedelta(hours=4)).bonus(dry_run=False)
    assert [d["outcome"] for d in plan.done] == ["paid already (MTurk knew the token)"]
    assert plan.spend_cents == 0  # the retry is no new spending
    with sessions() as s:
        rows = s.scalars(sa.select(Payment)).all()
        assert [(r.status, r.attempts) for r in rows] == [("paid", 2)]
        assert s.get_one(Participant, pid).status == "bonused"
        assert ledger.environment_spend_cents(s, "pay-test", "mturk", "sandbox") == 1620 + 120


def test_a_request_that_never_reached_mturk_is_sent_again_and_paid(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed
    pid = _approved(sessions)
    token = ledger.request_token("pay-test", pid, "bonus", "sandbox")
    _list_bonuses(stubber, paid=False)
    stubber.add_client_error(
        "send_bonus",
        "ServiceUnavailable",
        "try again",
        http_status_code=503,
        expected_params={
            "WorkerId": "A1MATCHED",
            "BonusAmount": "1.00",
            "AssignmentId": "ASG1",
            "Reason": ANY,
            "UniqueRequestToken": token,
        },
    )
    turk = _turk(client, sessions, study)
    first = turk.bonus(dry_run=False)
    assert first.done[0]["outcome"].startswith("not paid: ServiceUnavailable")
    # the retry: MTurk has no bonus under the token (the refusal was real), then pays
    _send_bonus(stubber, token)
    second = turk.bonus(dry_run=False)
    assert [d["outcome"] for d in second.done] == ["paid"]
    with sessions() as s:
        row = s.scalar(sa.select(Payment))
        assert row is not None
        assert (row.status, row.attempts, row.error) == ("paid", 2, None)


def test_a_pending_bonus_older_than_the_tokens_life_is_looked_up_not_resent(
    stubbed: tuple[Any, Stubber],
    sessions: sessionmaker[Session],
    study: StudyConfig,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """MTurk keeps a token 24 hours: after that a resend could pay again, so the ledger
    asks ListBonusPayments first."""
    client, stubber = stubbed
    pid = _approved(sessions)
    token = ledger.request_token("pay-test", pid, "bonus", "sandbox")
    _list_bonuses(stubber, paid=False)
    _send_bonus(stubber, token)
    monkeypatch.setattr(ledger, "mark_paid", lambda *a, **k: (_ for _ in ()).throw(Crash()))
    with pytest.raises(Crash):
        _turk(client, sessions, study).bonus(dry_run=False)
    monkeypatch.undo()
    _list_bonuses(stubber, paid=True)  # and no send_bonus is stubbed
    later = _turk(client, sessions, study, now=lambda: T0 + timedelta(days=2))
    plan = later.bonus(dry_run=False)
    assert [d["outcome"] for d in plan.done] == ["paid already (found by ListBonusPayments)"]


def test_the_spend_cap_refuses_bonuses_before_any_row_or_request(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, _ = stubbed
    _approved(sessions)
    tight = study.model_copy(
        update={"payment": study.payment.model_copy(update={"spend_cap_usd": 16.5})}
    )  # 16.20 committed by the HIT; a 1.00 bonus + 0.20 fee would pass 16.50
    with pytest.raises(ledger.SpendCapExceeded, match=r"\$0\.30 is left"):
        _turk(client, sessions, tight).bonus(dry_run=False)
    with sessions() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Payment)) == 0


def test_live_spending_without_a_spend_cap_is_refused(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, _ = stubbed
    uncapped = study.model_copy(
        update={"payment": study.payment.model_copy(update={"spend_cap_usd": None})}
    )
    with pytest.raises(ledger.SpendCapExceeded, match="sets no spend cap"):
        Mturk(client, sessions, uncapped, "live").create_hit(hit_spec(uncapped, URL), dry_run=True)


# --- expire, and dry runs ---------------------------------------------------------------


def test_expire_sets_the_hits_expiration_in_the_past(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed
    with sessions.begin() as s:
        _hit_posting(s)
    stubber.add_response(
        "update_expiration_for_hit",
        {},
        {"HITId": HIT, "ExpireAt": datetime(2015, 1, 1, tzinfo=UTC)},
    )
    turk = _turk(client, sessions, study)
    assert [d["hit_id"] for d in turk.expire(None, dry_run=False).done] == [HIT]
    with sessions() as s:
        assert s.scalar(sa.select(Posting.status)) == "expired"
    with pytest.raises(ledger.Refused, match="not a live HIT"):
        turk.expire([HIT], dry_run=True)


def test_every_dry_run_makes_no_request_and_changes_nothing(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed  # nothing stubbed: a request fails the test
    with sessions.begin() as s:
        _hit_posting(s)
        people = _population(s)
        s.get_one(Participant, people["matched"].id).status = "approved"
    sent: list[str] = []
    client.meta.events.register("before-call.mturk.*", lambda model, **kw: sent.append(model.name))
    turk = _turk(client, sessions, study)
    plans = [
        turk.create_hit(hit_spec(study, URL), dry_run=True),
        turk.block(dry_run=True),
        turk.approve(dry_run=True),
        turk.reject(dry_run=True),
        turk.bonus(dry_run=True),
        turk.expire(None, dry_run=True),
    ]
    assert sent == []
    assert [a["action"] for a in plans[0].actions][-1] == "CreateHIT"
    assert plans[4].actions[0]["bonus_usd"] == "1.00"
    assert plans[5].actions == [{"action": "UpdateExpirationForHIT", "hit_id": HIT}]
    assert "never read here: run `assistlab mturk reconcile` first" in plans[2].notes[0]
    with sessions() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Payment)) == 0
        assert s.scalar(sa.select(sa.func.count()).select_from(Posting)) == 1


# --- the command line ---------------------------------------------------------------------


def _study_file(tmp_path: Path) -> Path:
    path = tmp_path / "pay-test.toml"
    path.write_text(STUDY)
    return path


def test_the_command_line_posts_a_hit_through_the_stubbed_client(
    stubbed: tuple[Any, Stubber],
    sessions: sessionmaker[Session],
    db_url: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    client, stubber = stubbed
    from server.requester import mturk_cli

    monkeypatch.setattr(mturk_cli, "_client", lambda environment, profile: client)
    stubber.add_response(
        "create_qualification_type",
        {"QualificationType": {"QualificationTypeId": QUAL}},
        {"Name": ANY, "Description": ANY, "QualificationTypeStatus": "Active", "Keywords": ANY},
    )
    stubber.add_response("create_hit", {"HIT": {"HITId": HIT, "HITTypeId": "3TYPE"}}, None)
    out = tmp_path / "hit.json"
    code = main(
        [
            "mturk",
            "create-hit",
            "--study",
            str(_study_file(tmp_path)),
            "--database-url",
            db_url,
            "--url",
            URL,
            "--assignments",
            "5",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "CreateHIT" in text
    assert HIT in text
    assert "$9.00" in text
    assert '"hit_id": "' + HIT in out.read_text()


def test_live_without_yes_refuses_in_a_non_interactive_shell(
    sessions: sessionmaker[Session], db_url: str, tmp_path: Path
) -> None:
    _approved(sessions)
    env = {
        "PATH": "/usr/bin:/bin",
        "HOME": str(tmp_path),
        "AWS_ACCESS_KEY_ID": "x",
        "AWS_SECRET_ACCESS_KEY": "y",
        "AWS_EC2_METADATA_DISABLED": "true",
    }
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "mturk",
            "bonus",
            "--live",
            "--study",
            str(_study_file(tmp_path)),
            "--database-url",
            db_url,
        ],
        cwd=ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert run.returncode == 2, run.stdout + run.stderr
    assert "not interactive" in run.stderr
    assert "--yes" in run.stderr
    assert "Traceback" not in run.stderr
    with sessions() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Payment)) == 0


def test_a_dry_run_needs_no_credentials_and_prints_the_total(
    sessions: sessionmaker[Session],
    db_url: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _approved(sessions)
    for var in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_PROFILE"):
        monkeypatch.delenv(var, raising=False)
    code = main(
        [
            "mturk",
            "bonus",
            "--dry-run",
            "--study",
            str(_study_file(tmp_path)),
            "--database-url",
            db_url,
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "SendBonus" in text
    assert "$1.20" in text
    assert "nothing was sent" in text


def test_list_reports_each_hit_of_the_study_as_mturk_does(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed
    with sessions.begin() as s:
        _hit_posting(s)
    stubber.add_response(
        "get_hit",
        {
            "HIT": {
                "HITId": HIT,
                "Title": "Payment test",
                "HITStatus": "Assignable",
                "Reward": "1.50",
                "MaxAssignments": 9,
                "NumberOfAssignmentsAvailable": 7,
                "NumberOfAssignmentsPending": 1,
                "NumberOfAssignmentsCompleted": 1,
                "Expiration": T0 + timedelta(days=3),
                "CreationTime": T0,
            }
        },
        {"HITId": HIT},
    )
    (hit,) = _turk(client, sessions, study).list_hits()
    assert (hit["status"], hit["available"], hit["expires"]) == (
        "Assignable",
        7,
        "2026-12-04T12:00:00Z",
    )


def test_reconcile_on_the_command_line_writes_the_table_and_the_json(
    stubbed: tuple[Any, Stubber],
    sessions: sessionmaker[Session],
    db_url: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import json

    from server.requester import mturk_cli

    client, stubber = stubbed
    monkeypatch.setattr(mturk_cli, "_client", lambda environment, profile: client)
    with sessions.begin() as s:
        _hit_posting(s)
        _population(s)
    _list_assignments(stubber)
    out = tmp_path / "rec.json"
    assert (
        main(
            [
                "mturk",
                "reconcile",
                "--study",
                str(_study_file(tmp_path)),
                "--database-url",
                db_url,
                "--json",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "unknown_here 1" in text
    assert "A9STRANGER" in text
    data = json.loads(out.read_text())
    # the command's clock is today's: both attempts that never submitted are long past
    # their deadline (T0 + 1 h)
    assert data["counts"] == {
        "matched": 2,
        "unknown_here": 1,
        "not_completed_here": 1,
        "submitted_here_not_there": 1,
        "returned_or_abandoned": 2,
    }
    assert data["changed"] == []  # without --apply nothing changes here


def test_confirm_asks_for_the_study_id_in_a_terminal() -> None:
    import io

    from server.requester.common import confirm

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = io.StringIO()
    assert (
        confirm("it spends", study_id="pay-test", yes=False, stdin=Tty("pay-test\n"), stdout=out)
        is None
    )
    assert "Type the study id (pay-test)" in out.getvalue()
    assert (
        confirm(
            "it spends", study_id="pay-test", yes=False, stdin=Tty("yes\n"), stdout=io.StringIO()
        )
        == "not confirmed: nothing was sent"
    )
    assert confirm("it spends", study_id="pay-test", yes=True) is None


def test_live_spending_is_refused_before_any_write_when_the_balance_is_short(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    client, stubber = stubbed
    stubber.add_response("get_account_balance", {"AvailableBalance": "10.00"}, {})
    turk = Mturk(client, sessions, study, "live")
    with pytest.raises(ledger.Refused, match=r"\$10\.00 available and this needs \$16\.20"):
        turk.create_hit(hit_spec(study, URL), dry_run=False)
    with sessions() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Posting)) == 0


def test_the_ledger_command_lists_the_rows_and_totals(
    stubbed: tuple[Any, Stubber],
    sessions: sessionmaker[Session],
    study: StudyConfig,
    db_url: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import json

    client, stubber = stubbed
    pid = _approved(sessions)
    _list_bonuses(stubber, paid=False)
    _send_bonus(stubber, ledger.request_token("pay-test", pid, "bonus", "sandbox"))
    _turk(client, sessions, study).bonus(dry_run=False)
    out = tmp_path / "ledger.json"
    assert (
        main(
            [
                "mturk",
                "ledger",
                "--study",
                str(_study_file(tmp_path)),
                "--database-url",
                db_url,
                "--json",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "A1MATCHED" in text
    assert "mturk/sandbox  paid" in text
    data = json.loads(out.read_text())
    assert [(r["status"], r["amount_cents"], r["fee_cents"]) for r in data["rows"]] == [
        ("paid", 100, 20)
    ]
    assert data["summary"]["mturk/sandbox"]["paid"]["rows"] == 1


def test_a_bonus_the_ledger_forgot_is_found_on_mturk_and_not_paid_again(
    stubbed: tuple[Any, Stubber], sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    """A database restored from a backup older than the payment: the participant is
    ``approved`` again and the ledger has no row. MTurk's list of the assignment's bonuses
    is asked before the first send, and the bonus there marks the new row paid."""
    client, stubber = stubbed
    pid = _approved(sessions)
    _list_bonuses(stubber, paid=True)  # and no send_bonus is stubbed
    plan = _turk(client, sessions, study).bonus(dry_run=False)
    assert [d["outcome"] for d in plan.done] == ["paid already (found by ListBonusPayments)"]
    with sessions() as s:
        row = s.scalar(sa.select(Payment))
        assert row is not None
        assert (row.status, row.attempts) == ("paid", 0)
        assert s.get_one(Participant, pid).status == "bonused"


def test_the_stubbed_client_validates_requests_against_mturks_model(
    stubbed: tuple[Any, Stubber],
) -> None:
    """What makes the tests above worth something: a request with a wrong name or type
    fails against MTurk's API model before any stubbed answer is handed out."""
    from botocore.exceptions import ParamValidationError

    client, stubber = stubbed
    stubber.add_response("send_bonus", {}, None)
    with pytest.raises(ParamValidationError, match="BonusAmount"):
        client.send_bonus(WorkerId="W", BonusAmount=1.0, AssignmentId="A", Reason="r")
    with pytest.raises(ParamValidationError, match="UniqueToken"):
        client.send_bonus(
            WorkerId="W", BonusAmount="1.00", AssignmentId="A", Reason="r", UniqueToken="t"
        )
    client.send_bonus(WorkerId="W", BonusAmount="1.00", AssignmentId="A", Reason="r")


def test_a_bonus_never_sent_can_be_cancelled_and_is_then_never_paid(
    stubbed: tuple[Any, Stubber],
    sessions: sessionmaker[Session],
    study: StudyConfig,
    db_url: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    client, stubber = stubbed
    pid = _approved(sessions)
    # a row written, then the run stopped before the first send (the listing failed)
    stubber.add_client_error("list_bonus_payments", "ServiceUnavailable", "down", 503)
    with pytest.raises(ledger.Refused, match="ServiceUnavailable"):
        _turk(client, sessions, study).bonus(dry_run=False)
    with sessions() as s:
        row = s.scalar(sa.select(Payment))
        assert row is not None
        assert (row.status, row.sent_at) == ("pending", None)
        payment_id = row.id
    study_file = str(_study_file(tmp_path))
    base = ["mturk", "bonus", "--study", study_file, "--database-url", db_url]
    assert main([*base, "--cancel", str(payment_id), "--dry-run"]) == 0
    assert "would cancel" in capsys.readouterr().out
    with sessions() as s:
        assert s.get_one(Payment, payment_id).status == "pending"
    assert main([*base, "--cancel", str(payment_id)]) == 0
    with sessions() as s:
        assert s.get_one(Payment, payment_id).status == "cancelled"
        assert s.get_one(Participant, pid).status == "approved"
        # the cap no longer counts it
        assert ledger.environment_spend_cents(s, "pay-test", "mturk", "sandbox") == 1620
    # no later run writes or sends it again (nothing is stubbed)
    again = _turk(client, sessions, study).bonus(dry_run=False)
    assert again.actions == []
    assert again.done == []
    # a row that was sent may have been paid: it cannot be cancelled
    with sessions.begin() as s:
        s.get_one(Payment, payment_id).status = "pending"
        s.get_one(Payment, payment_id).sent_at = T0
    with pytest.raises(SystemExit):
        main([*base, "--cancel", str(payment_id)])
    assert "may have been paid" in capsys.readouterr().err
