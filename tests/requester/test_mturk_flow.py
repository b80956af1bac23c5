"""The whole MTurk flow on real play: bots join a real server as MTurk workers through a
HIT's link, play and submit; then reconcile, approve and bonus run against a stubbed
MTurk client (botocore's Stubber, so every request is checked against MTurk's API model)
whose answers are what MTurk would say about those assignments. The bonuses paid are the
study's rule over the trials the server stored.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import boto3
import pytest
import sqlalchemy as sa
from botocore.stub import Stubber

from server.bots.local import ROOT, local_server
from server.db import make_engine, session_factory
from server.requester import ledger
from server.requester.cost import cents, dollars
from server.requester.mturk.client import ENDPOINTS
from server.requester.mturk.operations import Mturk
from server.study.config import parse_study
from server.study.models.payment import Payment, Posting
from server.study.models.study import Participant
from server.study.repository import Repository

pytestmark = pytest.mark.slow

STUDY = """
id = "flow"
name = "The MTurk flow"
maps = ["open"]
conditions = ["direct", "timeopt"]
trials_per_participant = 2
practice_trials = 1

[payment]
base_usd = 1.0
bonus_per_point_usd = 0.02
bonus_cap_usd = 0.75
reference_cost = 90.0
spend_cap_usd = 100.0

[training]
enabled = false
"""


def test_bots_through_a_hit_are_reconciled_approved_and_paid_their_stored_bonus(
    tmp_path: Path,
) -> None:
    study_file = tmp_path / "flow.toml"
    study_file.write_text(STUDY)
    url = f"sqlite:///{tmp_path / 'flow.db'}"
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_MAX_FRAMES_PER_SECOND": "1000"}
    with local_server(study_file, url, tmp_path / "server.log", settings=settings) as base:
        bots = subprocess.run(
            [
                sys.executable,
                "-m",
                "server.cli",
                "bots",
                "--url",
                base,
                "--n",
                "6",
                "--population",
                "boltzmann",
                "--platform",
                "mturk",
                "--seed",
                "5",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
    assert bots.returncode == 0, bots.stdout + bots.stderr
    assert json.loads(bots.stdout)["completed"] == 6

    study = parse_study(STUDY, source="flow.toml")
    engine = make_engine(url)
    sessions = session_factory(engine)
    try:
        with sessions.begin() as s:
            people = s.scalars(sa.select(Participant).order_by(Participant.id)).all()
            assert {p.status for p in people} == {"submitted"}
            hits = {p.hit_id for p in people}
            assert len(hits) == 1
            (hit,) = hits
            assert hit is not None
            # the HIT as `create-hit` records it (its own test checks that request)
            s.add(
                Posting(
                    study_id="flow",
                    platform="mturk",
                    environment="sandbox",
                    kind="hit",
                    external_id=hit,
                    token="t",
                    status="created",
                    committed_cents=6 * 120,
                    details={"reward_cents": 100, "assignments": 6, "duration_s": 3600},
                )
            )
            expected = {
                p.assignment_id: study.payment.bonus_usd(Repository(s).scored_cost(p.id))
                for p in people
            }
            workers = {p.assignment_id: p.worker_id for p in people}
        assert any(v > 0 for v in expected.values())

        client = boto3.client(
            "mturk",
            region_name="us-east-1",
            endpoint_url=ENDPOINTS["sandbox"],
            aws_access_key_id="testing",
            aws_secret_access_key="testing",
        )
        listing = {
            "Assignments": [
                {"AssignmentId": a, "WorkerId": w, "HITId": hit, "AssignmentStatus": "Submitted"}
                for a, w in sorted(workers.items())
            ]
        }
        list_params = {
            "HITId": hit,
            "MaxResults": 100,
            "AssignmentStatuses": ["Submitted", "Approved", "Rejected"],
        }
        with Stubber(client) as stubber:
            turk = Mturk(client, sessions, study, "sandbox")
            stubber.add_response("list_assignments_for_hit", listing, list_params)
            rec = turk.reconcile(apply=False)
            assert rec["counts"] == {"matched": 6}
            stubber.add_response("list_assignments_for_hit", listing, list_params)
            for a in sorted(workers):
                stubber.add_response("approve_assignment", {}, {"AssignmentId": a})
            assert len(turk.approve(dry_run=False).done) == 6
            owed = {a: v for a, v in expected.items() if v > 0}
            with sessions() as s:
                joined = s.scalars(
                    sa.select(Participant).order_by(Participant.created_at, Participant.id)
                ).all()
                ids = {p.assignment_id: p.id for p in joined}
                order = [p.assignment_id for p in joined]
            for a in sorted(owed, key=order.index):  # the ledger pays in joining order
                stubber.add_response(
                    "list_bonus_payments",
                    {"BonusPayments": []},
                    {"AssignmentId": a, "MaxResults": 100},
                )
                stubber.add_response(
                    "send_bonus",
                    {},
                    {
                        "WorkerId": workers[a],
                        "BonusAmount": dollars(cents(owed[a])),
                        "AssignmentId": a,
                        "Reason": study.review.bonus_reason,
                        "UniqueRequestToken": ledger.request_token(
                            "flow", ids[a], "bonus", "sandbox"
                        ),
                    },
                )
            plan = turk.bonus(dry_run=False)
            assert [d["outcome"] for d in plan.done] == ["paid"] * len(owed)
            stubber.assert_no_pending_responses()
        with sessions() as s:
            rows = s.scalars(sa.select(Payment)).all()
            assert {r.assignment_id: r.amount_cents for r in rows} == {
                a: cents(v) for a, v in owed.items()
            }
            status = {p.assignment_id: p.status for p in s.scalars(sa.select(Participant))}
            assert status == {a: "bonused" if a in owed else "approved" for a in workers}
    finally:
        engine.dispose()
