"""The review rules both platforms share (server/requester/review_rules.py): the status
groups hold together, each platform's statuses map onto the same decisions, and MTurk's
and Prolific's approve and reject pick the same participants for every status here. A
platform that grew its own rule again fails here."""

from __future__ import annotations

import typing
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy.orm import Session, sessionmaker

from server.db import make_engine, session_factory, upgrade
from server.requester import review_rules
from server.requester.mturk.operations import Mturk
from server.requester.prolific.reconcile import LEFT_CATEGORY, SnapshotClient
from server.requester.prolific.review import REJECTION_CATEGORY, plan_approve, plan_reject
from server.requester.review_rules import (
    BONUS_STATUSES,
    DECISIONS,
    FINISHED_STATUSES,
    LEFT_STATUSES,
    MTURK,
    PAID_STATUSES,
    PROLIFIC,
    PlatformStatuses,
)
from server.study import service
from server.study.config import REJECT_RULES, Review, StudyConfig, parse_study
from server.study.models.payment import Posting
from server.study.models.study import Participant
from server.study.service import ensure_study

REASON = (
    "Your submission could not be accepted: the study's records show that the task was not "
    "completed as the instructions asked."
)
STUDY = f"""
id = "rules-test"
name = "Rules test"
maps = ["open"]
conditions = ["direct"]
trials_per_participant = 2

[payment]
base_usd = 1.0
spend_cap_usd = 100.0

[review]
reject = ["unknown", "not_completed", "screened_out"]
reason = "{REASON}"
"""
HIT = "3HITRULESAAAAAAAAAAAAAAAAAAAAA"
PLATFORMS = (MTURK, PROLIFIC)
# every status a participant can have here
STATUSES = tuple(service.ALLOWED)


def test_the_status_groups_here_hold_together() -> None:
    assert set(PAID_STATUSES) <= set(FINISHED_STATUSES)
    assert set(FINISHED_STATUSES) - set(PAID_STATUSES) == {"rejected"}
    assert set(BONUS_STATUSES) <= set(PAID_STATUSES)
    assert not set(LEFT_STATUSES) & set(FINISHED_STATUSES)
    assert set(FINISHED_STATUSES) | set(LEFT_STATUSES) <= set(STATUSES)
    # what is neither finished nor left is still live: it may leave
    for status in set(STATUSES) - set(FINISHED_STATUSES) - set(LEFT_STATUSES):
        assert {"returned", "abandoned"} <= set(service.ALLOWED[status])
    assert set(DECISIONS) == set(service.ALLOWED["submitted"]) - {"bonused"}


def test_the_reject_rules_are_the_study_file_s_and_prolific_has_a_category_for_each() -> None:
    (literal,) = typing.get_args(Review.model_fields["reject"].annotation)
    assert set(REJECT_RULES) == set(typing.get_args(literal))
    assert set(REJECTION_CATEGORY) == set(REJECT_RULES)


@pytest.mark.parametrize("status", [None, *STATUSES])
def test_every_status_here_is_approvable_or_marked_by_at_most_one_rule(
    status: str | None,
) -> None:
    rule = review_rules.reject_rule(status)
    if status is None:
        assert rule == "unknown"
    elif status == "screened_out":
        assert rule == "screened_out"
    elif status in FINISHED_STATUSES:
        assert rule is None
    else:
        assert rule == "not_completed"
    assert not (rule is not None and review_rules.approvable(status))
    assert review_rules.reject_marks(status, REJECT_RULES) == ([rule] if rule else [])
    assert review_rules.reject_marks(status, []) == []


@pytest.mark.parametrize("platform", PLATFORMS, ids=lambda p: p.platform)
def test_each_platform_s_statuses_map_onto_the_same_decisions(
    platform: PlatformStatuses,
) -> None:
    assert platform.awaiting in platform.submitted
    assert set(platform.decisions) <= set(platform.submitted)
    assert platform.awaiting not in platform.decisions
    # both platforms' decisions are recorded here, both of them
    assert sorted(platform.decisions.values()) == sorted(DECISIONS)
    # the platform's word that an attempt ended unsubmitted is never a submission
    assert not set(platform.left) & set(platform.submitted)
    assert set(platform.left.values()) <= {"returned", "abandoned"}
    # each platform has exactly one way to learn that an attempt ended unsubmitted
    assert bool(platform.left) != (platform.unlisted_past_deadline is not None)
    if platform.unlisted_past_deadline is not None:
        assert platform.unlisted_past_deadline in ("returned", "abandoned")


def test_prolific_s_reconcile_has_a_category_for_each_way_of_leaving() -> None:
    assert set(LEFT_CATEGORY) == set(PROLIFIC.left)


@pytest.fixture
def sessions(tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    url = f"sqlite:///{tmp_path / 'rules.db'}"
    upgrade(url)
    engine = make_engine(url)
    factory = session_factory(engine)
    try:
        yield factory
    finally:
        engine.dispose()


@pytest.fixture
def study(sessions: sessionmaker[Session]) -> StudyConfig:
    study = parse_study(STUDY, source="rules-test.toml")
    with sessions() as s:
        ensure_study(s, study)
        s.commit()
    return study


def _seed_both_platforms(sessions: sessionmaker[Session], study: StudyConfig) -> None:
    """One participant of each status here on each platform, each with a submission
    awaiting review there (as the last read stored it), and one submission there that
    no participant here has."""
    mturk_snapshot = {}
    prolific_snapshot = []
    with sessions() as s:
        for i, status in enumerate([*STATUSES, None]):
            key = f"{i:02d}"
            mturk_snapshot[f"A{key}"] = {
                "assignment_id": f"A{key}",
                "worker_id": f"W{key}",
                "hit_id": HIT,
                "status": MTURK.awaiting,
                "submitted_at": None,
            }
            prolific_snapshot.append(
                {"id": f"se{key}", "participant_id": f"pw{key}", "status": PROLIFIC.awaiting}
            )
            if status is None:
                continue  # unknown here
            for platform, worker, assignment, hit in (
                ("mturk", f"W{key}", f"A{key}", HIT),
                ("prolific", f"pw{key}", f"se{key}", "st1"),
            ):
                s.add(
                    Participant(
                        study_id=study.id,
                        platform=platform,
                        worker_id=worker,
                        assignment_id=assignment,
                        hit_id=hit,
                        external_session_id=assignment if platform == "prolific" else None,
                        condition="direct",
                        status=status,
                    )
                )
        s.add_all(
            [
                Posting(
                    study_id=study.id,
                    platform="mturk",
                    environment="sandbox",
                    kind="hit",
                    external_id=HIT,
                    status="created",
                    committed_cents=0,
                    details={
                        "reward_cents": 100,
                        "assignments": 9,
                        "snapshot": mturk_snapshot,
                        "reconciled_at": "2026-12-01T12:00:00Z",
                    },
                ),
                Posting(
                    study_id=study.id,
                    platform="prolific",
                    environment="live",
                    kind="study",
                    external_id="st1",
                    status="created",
                    committed_cents=0,
                    details={
                        "body": {"reward": 100},
                        "snapshot": prolific_snapshot,
                        "snapshot_at": "2026-12-01T12:00:00Z",
                    },
                ),
            ]
        )
        s.commit()


def test_mturk_and_prolific_approve_and_reject_the_same_participants(
    sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    _seed_both_platforms(sessions, study)
    # dry runs: planned from the stored reads, no request to either platform
    turk = Mturk(None, sessions, study, "sandbox")
    mturk_approved = {a["status_here"] for a in turk.approve(dry_run=True).actions}
    mturk_rejected = {(a["status_here"], *a["rules"]) for a in turk.reject(dry_run=True).actions}
    with sessions() as s:
        snapshot = SnapshotClient(s, study.id)
        approve = plan_approve(s, study, snapshot)
        reject = plan_reject(s, study, snapshot)
        prolific_approved = {i.participant.status for i in approve.items if i.participant}
        prolific_rejected = {
            (i.participant.status if i.participant else None, i.rule) for i in reject.items
        }
    assert mturk_approved == prolific_approved == set(PAID_STATUSES)
    expected = {(status, review_rules.reject_rule(status)) for status in [None, *STATUSES]}
    expected = {(status, rule) for status, rule in expected if rule is not None}
    assert mturk_rejected == prolific_rejected == expected


@pytest.mark.parametrize("decision", DECISIONS)
@pytest.mark.parametrize("status", STATUSES)
def test_a_decision_is_recorded_here_wherever_the_status_allows_it(
    sessions: sessionmaker[Session], study: StudyConfig, status: str, decision: str
) -> None:
    with sessions() as s:
        p = Participant(
            study_id=study.id,
            platform="mturk",
            worker_id="W1",
            assignment_id="A1",
            hit_id=HIT,
            condition="direct",
            status=status,
        )
        s.add(p)
        s.flush()
        moved = review_rules.record_decision(s, p, decision)
        reachable = status in ("completed", "submitted")
        assert moved == reachable
        assert p.status == (decision if reachable else status)
        if status == "completed":
            assert p.submitted_at is not None  # through submitted
        s.rollback()


def test_a_decision_is_only_approved_or_rejected(
    sessions: sessionmaker[Session], study: StudyConfig
) -> None:
    with sessions() as s:
        p = Participant(
            study_id=study.id,
            platform="mturk",
            worker_id="W1",
            assignment_id="A1",
            hit_id=HIT,
            condition="direct",
            status="submitted",
        )
        with pytest.raises(ValueError, match="a decision is one of"):
            review_rules.record_decision(s, p, "bonused")
