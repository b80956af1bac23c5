"""The participant API: join, consent, survey, submit (the pages and the bots use it)."""

from __future__ import annotations

import json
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
    again = _join(client)
    assert again.status_code == 201
    assert again.json()["resumed"] is True
    assert again.json()["participant"] == first.json()["participant"]
    other = _join(client, assignment="A2")
    assert other.status_code == 403
    assert "api-test" in other.json()["detail"]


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
    ok = client.post(
        "/api/survey",
        headers=_auth(token),
        json={"answers": {"control": 5, "helpfulness": 6, "frustration": 2, "comments": "fine"}},
    )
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


def test_prolific_gets_the_completion_code(client: TestClient) -> None:
    token = _join(client, worker="P1", assignment="S1", platform="prolific").json()["token"]
    client.post("/api/consent", headers=_auth(token))
    _play_to_the_end(client, token)
    client.post(
        "/api/survey",
        headers=_auth(token),
        json={"answers": {"control": 1, "helpfulness": 1, "frustration": 1}},
    )
    done = client.post("/api/submit", headers=_auth(token), json={})
    assert done.json()["completion_code"] == "C0DE"


def test_a_missing_or_bad_token_is_401(client: TestClient) -> None:
    assert client.get("/api/me").status_code == 401
    assert client.get("/api/me", headers=_auth("nonsense.token")).status_code == 401
