"""The participant API: join, consent, survey, submit (the pages and the bots use it)."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.config import Settings
from server.db import upgrade

STUDY = """
id = "api-test"
name = "api test"
maps = ["tiny"]
conditions = ["direct", "timeopt"]
trials_per_participant = 1
practice_trials = 0
completion_code = "C0DE"
excluded_studies = ["older-study"]
"""


@pytest.fixture
def client(tmp_path: Path) -> Any:
    url = f"sqlite:///{tmp_path / 'api.db'}"
    upgrade(url)
    (tmp_path / "study.toml").write_text(STUDY)
    settings = Settings(
        env="test",
        database_url=url,
        study_file=tmp_path / "study.toml",
        min_key_interval_ms=0,
        max_frames_per_second=1000.0,
    )
    with TestClient(create_app(settings)) as c:
        yield c


def _join(
    client: TestClient, worker: str = "W1", assignment: str = "A1", platform: str = "mturk"
) -> Any:
    return client.post(
        "/api/join",
        json={
            "platform": platform,
            "worker_id": worker,
            "assignment_id": assignment,
            "hit_id": "H1",
        },
    )


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _play_to_the_end(client: TestClient, token: str) -> None:
    """tiny: S..1 / .#.. / ...2 - either goal by a short walk; try both."""
    with client.websocket_connect("/ws") as ws:
        ws.send_text(json.dumps({"type": "hello", "token": token, "last_ack": -1}))
        state = json.loads(ws.receive_text())
        seq = 0
        path = (
            ["right", "right", "right"]
            if state["goal"] == 0
            else ["rotate", "down", "down", "rotate", "right", "right", "right"]
        )
        while not state.get("finished"):
            for key in path:
                frame = {"type": "key", "episode": state["episode"], "seq": seq, "key": key}
                ws.send_text(json.dumps(frame))
                seq += 1
                frames = [json.loads(ws.receive_text()) for _ in range(2)]  # step, ack
                if frames[0]["done"]:
                    state = json.loads(ws.receive_text())
                    seq = 0
                    break
                if frames[0]["action"] == "switch":  # the assistant rotated for us
                    path = [k for k in path if k != "rotate"]
            else:
                raise AssertionError("did not reach the goal")


def test_a_preview_cannot_start(client: TestClient) -> None:
    r = _join(client, assignment="ASSIGNMENT_ID_NOT_AVAILABLE")
    assert r.status_code == 409
    assert "preview" in r.json()["detail"]


def test_repeat_worker_is_refused_and_a_returning_one_resumes(client: TestClient) -> None:
    first = _join(client)
    assert first.status_code == 201
    assert _join(client).status_code == 409  # the two ids alone do not resume it
    key = first.json()["resume_key"]
    again = client.post(
        "/api/join",
        json={"platform": "mturk", "worker_id": "W1", "assignment_id": "A1", "resume_keys": [key]},
    )
    assert again.status_code == 201
    assert again.json()["resumed"] is True
    assert again.json()["participant"] == first.json()["participant"]
    other = client.post(
        "/api/join",
        json={"platform": "mturk", "worker_id": "W1", "assignment_id": "A2", "resume_keys": [key]},
    )
    assert other.status_code == 403
    assert "already took part in this study" in other.json()["detail"]


def test_the_whole_flow_ends_in_a_post_to_the_sandbox(client: TestClient) -> None:
    token = _join(client).json()["token"]
    assert client.post("/api/consent", headers=_auth(token)).json()["status"] == "consented"
    _play_to_the_end(client, token)
    assert client.get("/api/me", headers=_auth(token)).json()["status"] == "completed"
    bad = client.post("/api/survey", headers=_auth(token), json={"answers": {"control": 9}})
    assert bad.status_code == 422
    assert "1 to 7" in bad.json()["detail"]
    early = client.post(
        "/api/submit",
        headers=_auth(token),
        json={"turk_submit_to": "https://workersandbox.mturk.com"},
    )
    assert early.status_code == 409
    ok = client.post("/api/survey", headers=_auth(token), json={"answers": _answers(client, token)})
    assert ok.status_code == 200
    evil = client.post(
        "/api/submit", headers=_auth(token), json={"turk_submit_to": "https://evil.example.com"}
    )
    assert evil.status_code == 422
    done = client.post(
        "/api/submit",
        headers=_auth(token),
        json={"turk_submit_to": "https://workersandbox.mturk.com"},
    )
    assert done.status_code == 200
    assert done.json() == {
        "status": "submitted",
        "mturk_action": "https://workersandbox.mturk.com/mturk/externalSubmit",
        "assignment_id": "A1",
        "completion_code": None,
        "redirect": None,
    }


def _answers(client: TestClient, token: str) -> dict[str, Any]:
    """An answer to every item ``GET /api/me`` says this participant is asked."""
    me = client.get("/api/me", headers=_auth(token)).json()
    return {i["id"]: 5 if i["kind"] == "likert" else "fine" for i in me["survey"]}


def _condition_and_items(client: TestClient, participant: str) -> tuple[str, Any]:
    url = client.app.state.runtime.settings.database_url  # type: ignore[attr-defined]
    with sqlite3.connect(url.removeprefix("sqlite:///")) as db:
        condition, items = db.execute(
            "SELECT condition, survey_items FROM participant WHERE id = ?", (participant,)
        ).fetchone()
    return condition, None if items is None else json.loads(items)


def test_an_item_with_conditions_is_asked_only_under_them(client: TestClient) -> None:
    """The default survey asks "the automatic mode switches helped me" only under the
    conditions that can switch: a `direct` participant is not asked it and cannot
    answer it, a `timeopt` participant must; what was asked is stored."""
    by_condition = {}
    for worker in ("C1", "C2"):  # least_filled: one of each condition
        joined = _join(client, worker=worker, assignment=f"{worker}A").json()
        client.post("/api/consent", headers=_auth(joined["token"]))
        _play_to_the_end(client, joined["token"])
        condition, items = _condition_and_items(client, joined["participant"])
        assert items is None  # nothing asked yet
        by_condition[condition] = (joined["token"], joined["participant"])
    assert set(by_condition) == {"direct", "timeopt"}
    likert = {"control": 4, "frustration": 3}
    submit = {"turk_submit_to": "https://workersandbox.mturk.com"}

    token, participant = by_condition["direct"]
    me = client.get("/api/me", headers=_auth(token)).json()
    assert [i["id"] for i in me["survey"]] == ["control", "frustration", "comments"]
    refused = client.post(
        "/api/survey", headers=_auth(token), json={"answers": {**likert, "helpfulness": 7}}
    )
    assert refused.status_code == 422
    assert refused.json()["detail"] == (
        "survey items ['helpfulness'] are not asked under this participant's condition "
        "(direct); asked: ['comments', 'control', 'frustration']"
    )
    assert client.post("/api/survey", headers=_auth(token), json={"answers": likert}).is_success
    assert client.post("/api/submit", headers=_auth(token), json=submit).is_success
    assert _condition_and_items(client, participant) == (
        "direct",
        ["control", "frustration", "comments"],
    )

    token, participant = by_condition["timeopt"]
    me = client.get("/api/me", headers=_auth(token)).json()
    assert [i["id"] for i in me["survey"]] == ["control", "helpfulness", "frustration", "comments"]
    assert me["survey"][1]["conditions"] == ["timeopt", "prior", "learned"]
    missing = client.post("/api/survey", headers=_auth(token), json={"answers": likert})
    assert missing.status_code == 422
    assert missing.json()["detail"] == "please answer ['helpfulness']"
    early = client.post("/api/submit", headers=_auth(token), json=submit)
    assert early.status_code == 409
    answers = {**likert, "helpfulness": 6}
    assert client.post("/api/survey", headers=_auth(token), json={"answers": answers}).is_success
    assert client.post("/api/submit", headers=_auth(token), json=submit).is_success
    assert _condition_and_items(client, participant) == (
        "timeopt",
        ["control", "helpfulness", "frustration", "comments"],
    )


def test_prolific_gets_the_completion_code(client: TestClient) -> None:
    token = _join(client, worker="P1", assignment="S1", platform="prolific").json()["token"]
    client.post("/api/consent", headers=_auth(token))
    _play_to_the_end(client, token)
    answers = {k: v for k, v in _answers(client, token).items() if k != "comments"}
    assert client.post("/api/survey", headers=_auth(token), json={"answers": answers}).is_success
    done = client.post("/api/submit", headers=_auth(token), json={})
    assert done.json()["completion_code"] == "C0DE"


def test_a_missing_or_bad_token_is_401(client: TestClient) -> None:
    assert client.get("/api/me").status_code == 401
    assert client.get("/api/me", headers=_auth("nonsense.token")).status_code == 401
