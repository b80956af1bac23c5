"""The study page's server side (no browser): launch parameters, preview, missing ids."""

from __future__ import annotations

import json
import re
from html import unescape
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.config import Settings
from server.db import upgrade
from server.study.pages import launch_params


@pytest.fixture
def client(tmp_path: Path) -> Any:
    url = f"sqlite:///{tmp_path / 'pages.db'}"
    upgrade(url)
    with TestClient(create_app(Settings(env="test", database_url=url))) as c:
        yield c


def _page_data(html: str) -> Any:
    match = re.search(r'<script type="application/json" id="page-data">(.*?)</script>', html, re.S)
    assert match is not None
    return json.loads(match.group(1))


def test_an_mturk_link_renders_the_study_page(client: TestClient) -> None:
    r = client.get(
        "/?workerId=W1&assignmentId=A1&hitId=H1&turkSubmitTo=https%3A%2F%2Fworkersandbox.mturk.com"
    )
    assert r.status_code == 200
    data = _page_data(r.text)
    assert data["launch"] == {
        "platform": "mturk",
        "preview": False,
        "worker_id": "W1",
        "assignment_id": "A1",
        "hit_id": "H1",
        "external_session_id": None,
        "turk_submit_to": "https://workersandbox.mturk.com",
        "missing": [],
    }
    assert data["study"]["trials"] == 4  # the demo: 1 practice + 3 trials
    # the survey's items depend on the participant's condition: GET /api/me has them
    assert "survey" not in data["study"]
    assert not re.search(r'id="start-button"\s+disabled', r.text)
    assert "/static/study.js" in r.text


def test_a_preview_shows_the_task_with_the_start_button_disabled(client: TestClient) -> None:
    r = client.get("/?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE&hitId=H1&turkSubmitTo=x")
    assert r.status_code == 200
    assert _page_data(r.text)["launch"]["preview"] is True
    assert re.search(r'id="start-button"\s+disabled', r.text)
    assert "accept the HIT to start" in r.text


def test_missing_ids_name_the_parameters(client: TestClient) -> None:
    r = client.get("/?workerId=W1&hitId=H1&turkSubmitTo=x")
    assert r.status_code == 400
    assert "<code>assignmentId</code>" in r.text.split("Please open")[0]
    r = client.get("/")
    assert r.status_code == 400
    assert "<code>workerId</code>" in r.text
    r = client.get("/?PROLIFIC_PID=P1&STUDY_ID=S1")
    assert r.status_code == 400
    assert "<code>SESSION_ID</code>" in r.text.split("Please open")[0]


def test_values_are_escaped(client: TestClient) -> None:
    evil = "</script><script>alert(1)</script>"
    r = client.get("/", params={"workerId": evil, "assignmentId": "A1"})
    assert r.status_code == 200
    assert evil not in r.text
    assert _page_data(r.text)["launch"]["worker_id"] == evil


def test_prolific_and_local_launches() -> None:
    prolific = launch_params({"PROLIFIC_PID": "P1", "STUDY_ID": "S1", "SESSION_ID": "X1"})
    assert prolific["platform"] == "prolific"
    assert (prolific["worker_id"], prolific["assignment_id"], prolific["hit_id"]) == (
        "P1",
        "X1",
        "S1",
    )
    local = launch_params({"workerId": "W", "assignmentId": "A"})
    assert (local["platform"], local["missing"]) == ("local", [])


def _instructions_text(html: str) -> str:
    section = re.search(r'<section id="screen-instructions".*?</section>', html, re.S)
    assert section is not None
    return " ".join(re.sub(r"<[^>]+>", " ", section.group(0)).split())


def test_the_instructions_state_the_pay_and_the_bonus_rule(
    client: TestClient, tmp_path: Path
) -> None:
    """The demo pays $1.50 and up to $1.00 for efficient play: the worker reads both, and
    what the bonus counts, before starting. A study that pays nothing says nothing."""
    text = _instructions_text(client.get("/?workerId=W1&assignmentId=A1").text)
    assert "You are paid $1.50 for completing the task, plus a bonus of up to $1.00" in text
    assert "practice rounds do not count" in text
    (tmp_path / "unpaid.toml").write_text(
        'id = "unpaid"\nname = "Unpaid"\nmaps = ["tiny"]\nconditions = ["direct"]\n'
    )
    url = f"sqlite:///{tmp_path / 'unpaid.db'}"
    upgrade(url)
    settings = Settings(env="test", database_url=url, study_file=tmp_path / "unpaid.toml")
    with TestClient(create_app(settings)) as other:
        html = other.get("/?workerId=W1&assignmentId=A1").text
    assert 'id="pay-rule"' not in html
    assert "bonus" not in _instructions_text(html)


CONSENTED_STUDY = """
id = "consent-test"
name = "Consent test"
maps = ["tiny"]
conditions = ["direct"]

[payment]
base_usd = 2.0

[consent]
description = "A study of <shared> control."
minutes = 15
researcher = "A. Researcher, Robotics Lab"
institution = "Example University"
contact = "team@example.org"
ethics = "Approved by the Example IRB, protocol 2026-0123."
"""


def _consent_text(html: str) -> str:
    section = re.search(r'<section id="screen-consent".*?</section>', html, re.S)
    assert section is not None
    return " ".join(unescape(re.sub(r"<[^>]+>", " ", section.group(0))).split())


def test_the_consent_page_says_what_the_study_file_says_in_the_platform_s_words(
    client: TestClient, tmp_path: Path
) -> None:
    demo = _consent_text(client.get("/?workerId=W1&assignmentId=A1&hitId=H&turkSubmitTo=x").text)
    assert "It takes about 10 minutes and pays $1.50, plus a bonus of up to $1.00" in demo
    assert "recorded with your worker id" in demo
    assert "by returning the HIT" in demo
    assert "Researcher" not in demo  # the demo names nobody
    (tmp_path / "c.toml").write_text(CONSENTED_STUDY)
    url = f"sqlite:///{tmp_path / 'c.db'}"
    upgrade(url)
    settings = Settings(env="test", database_url=url, study_file=tmp_path / "c.toml")
    with TestClient(create_app(settings)) as other:
        html = other.get("/?PROLIFIC_PID=P1&STUDY_ID=S1&SESSION_ID=X1").text
    text = _consent_text(html)
    assert "A study of <shared> control." in text  # as text: escaped in the page
    assert "&lt;shared&gt;" in html
    assert "It takes about 15 minutes and pays $2.00." in text
    assert "recorded with your Prolific ID" in text
    assert "by returning the study on Prolific" in text
    for fact in (
        "Researcher A. Researcher, Robotics Lab",
        "Institution Example University",
        "Questions team@example.org",
        "Ethics approval Approved by the Example IRB, protocol 2026-0123.",
    ):
        assert fact in text
