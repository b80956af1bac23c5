"""``GET /admin/api/payments``: the payment ledger, read only, with its totals; worker
ids pseudonymised unless the credential has write scope (docs/api.md)."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from fastapi import FastAPI
from fastapi.testclient import TestClient

from server.admin.pseudonym import pseudonymise
from server.requester.ledger import request_token
from server.study.models.base import utcnow
from server.study.models.payment import Payment
from tests.admin.conftest import SECRET, STUDY_ID, join


def _pay(app: FastAPI, participant: str, worker: str, **kw: Any) -> int:
    now = utcnow()
    fields: dict[str, Any] = {
        "study_id": STUDY_ID,
        "participant_id": participant,
        "platform": "prolific",
        "environment": "live",
        "kind": "bonus",
        "worker_id": worker,
        "assignment_id": f"A-{worker}",
        "amount_cents": 100,
        "fee_cents": 33,
        "token": request_token(STUDY_ID, participant, "bonus", kw.get("environment", "live")),
        "status": "pending",
        "attempts": 0,
        "reason": "thanks",
        "rule": {"bonus_usd": 1.0},
        "created_at": now - timedelta(minutes=5),
    }
    fields.update(kw)
    with app.state.runtime.db.sessions.begin() as s:
        row = Payment(**fields)
        s.add(row)
        s.flush()
        return int(row.id)


def _ledger(app: FastAPI, client: TestClient) -> dict[str, str]:
    """Three participants' bonuses: paid on Prolific, uncertain on Prolific, pending in
    MTurk's sandbox."""
    a, _ = join(client, "5f00aa", platform="prolific")
    b, _ = join(client, "5f00bb", platform="prolific")
    c, _ = join(client, "WORKERC")
    now = utcnow()
    _pay(app, a, "5f00aa", status="paid", attempts=1, sent_at=now, paid_at=now, external_id="bb1")
    _pay(app, b, "5f00bb", attempts=1, sent_at=now, external_id="bb2", error="ReadTimeout")
    _pay(
        app,
        c,
        "WORKERC",
        platform="mturk",
        environment="sandbox",
        amount_cents=50,
        fee_cents=10,
        attempts=1,
        sent_at=now,
    )
    return {"a": a, "b": b, "c": c}


def test_read_scope_sees_the_ledger_with_pseudonyms_and_totals(
    app: FastAPI, client: TestClient, read_headers: dict[str, str]
) -> None:
    ids = _ledger(app, client)
    r = client.get("/admin/api/payments", headers=read_headers)
    assert r.status_code == 200, r.text
    data = r.json()
    items = data["items"]
    assert [i["participant_id"] for i in items] == [ids["a"], ids["b"], ids["c"]]
    first = items[0]
    assert first["worker_pseudonym"] == pseudonymise(SECRET, STUDY_ID, "5f00aa")
    assert "worker_id" not in first
    assert "assignment_id" not in first
    assert (first["status"], first["attempts"], first["external_id"]) == ("paid", 1, "bb1")
    assert first["uncertain"] is False
    assert items[1]["uncertain"] is True
    assert items[1]["error"] == "ReadTimeout"
    # sent and unconfirmed too, but on MTurk: the next run resends it under its token
    assert items[2]["uncertain"] is False
    assert data["summary"] == {
        "prolific/live": {
            "paid": {"rows": 1, "amount_cents": 100, "fee_cents": 33},
            "pending": {"rows": 1, "amount_cents": 100, "fee_cents": 33},
        },
        "mturk/sandbox": {"pending": {"rows": 1, "amount_cents": 50, "fee_cents": 10}},
    }
    assert data["totals"] == {
        "paid": {"rows": 1, "amount_cents": 100, "fee_cents": 33},
        "pending": {"rows": 2, "amount_cents": 150, "fee_cents": 43},
    }


def test_write_scope_sees_the_raw_ids(
    app: FastAPI, client: TestClient, write_headers: dict[str, str]
) -> None:
    _ledger(app, client)
    items = client.get("/admin/api/payments", headers=write_headers).json()["items"]
    assert [(i["worker_id"], i["assignment_id"]) for i in items] == [
        ("5f00aa", "A-5f00aa"),
        ("5f00bb", "A-5f00bb"),
        ("WORKERC", "A-WORKERC"),
    ]


def test_the_filters(app: FastAPI, client: TestClient, read_headers: dict[str, str]) -> None:
    ids = _ledger(app, client)

    def who(**params: str) -> list[str]:
        r = client.get("/admin/api/payments", params=params, headers=read_headers)
        assert r.status_code == 200, r.text
        return [i["participant_id"] for i in r.json()["items"]]

    assert who(platform="prolific") == [ids["a"], ids["b"]]
    assert who(environment="sandbox") == [ids["c"]]
    assert who(status="pending") == [ids["b"], ids["c"]]
    assert who(platform="prolific", status="paid") == [ids["a"]]
    assert who(platform="") == [ids["a"], ids["b"], ids["c"]]  # empty: unset
    r = client.get("/admin/api/payments", params={"status": "lost"}, headers=read_headers)
    assert r.status_code == 422
    assert "status must be one of pending, paid, cancelled" in r.json()["detail"]
    totals = client.get(
        "/admin/api/payments", params={"status": "paid"}, headers=read_headers
    ).json()["totals"]
    assert totals == {"paid": {"rows": 1, "amount_cents": 100, "fee_cents": 33}}


def test_an_empty_ledger_and_no_credential(
    client: TestClient, read_headers: dict[str, str]
) -> None:
    assert client.get("/admin/api/payments", headers=read_headers).json() == {
        "items": [],
        "summary": {},
        "totals": {},
    }
    assert client.get("/admin/api/payments").status_code == 401


def test_the_route_is_in_the_openapi_schema_with_its_model(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    op = schema["paths"]["/admin/api/payments"]["get"]
    ref = op["responses"]["200"]["content"]["application/json"]["schema"]["$ref"]
    assert ref.endswith("/PaymentPage")
    assert {p["name"] for p in op["parameters"]} >= {"platform", "environment", "status"}
    fields = schema["components"]["schemas"]["PaymentOut"]["properties"]
    assert {"worker_pseudonym", "uncertain", "sent_at", "token"} <= set(fields)
