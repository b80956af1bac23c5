"""``assistlab prolific``: against a fake Prolific on an ``httpx2.MockTransport``.

The fake records every request and checks its method, path and JSON body (field names
and types) against Prolific's API reference (the pages cited in
server/requester/prolific/client.py): a body the real API would refuse is answered 400 here
too, and the test fails on the recorded mismatch. Each test has a fresh database (the
study tests' ``db_url``: SQLite, and PostgreSQL when ``ASSISTLAB_TEST_POSTGRES_URL`` is
set).
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import httpx2
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.cli import main
from server.db import make_engine, session_factory, upgrade
from server.requester import ledger, prolific_cli
from server.requester.prolific.bonus import bonus, plan_bonus
from server.requester.prolific.client import TOKEN_ENV, ProlificClient
from server.requester.prolific.posting import external_url
from server.requester.prolific.review import MIN_REJECT_MESSAGE
from server.study.config import StudyConfig, load_study
from server.study.models.base import utcnow
from server.study.models.payment import Payment, Posting
from server.study.models.study import Participant
from server.study.pages import launch_params
from server.study.service import ensure_study
from tests.study.conftest import db_url  # noqa: F401  (fixture)

TOKEN = "test-prolific-token"
API = "https://prolific.test/api/v1/"
REASON = (
    "Your submission could not be accepted: the study's records show that the task was not "
    "completed as the instructions asked."
)
assert len(REASON) >= MIN_REJECT_MESSAGE

STUDY = """
id = "prolific-test"
name = "Robot game"
maps = ["tiny"]
conditions = ["timeopt"]
trials_per_participant = 2
practice_trials = 1
{extra}

[payment]
base_usd = 2.0
bonus_per_point_usd = 0.01
bonus_cap_usd = 1.0
reference_cost = 100
spend_cap_usd = {cap}

[prolific]
places = 10
devices = ["desktop"]

[consent]
minutes = 12

[review]
{review}
"""
CODE = "C0DE1234"
CODE_LINES = (
    f'completion_code = "{CODE}"\n'
    f'prolific_completion_url = "https://app.prolific.com/submissions/complete?cc={CODE}"'
)

# --- the fake Prolific --------------------------------------------------------------------

SUBMISSION_STATUSES = {
    "RESERVED",
    "ACTIVE",
    "TIMED-OUT",
    "AWAITING REVIEW",
    "APPROVED",
    "RETURNED",
    "REJECTED",
    "SCREENED OUT",
}
REJECTION_CATEGORIES = {
    "TOO_QUICKLY",
    "TOO_SLOWLY",
    "FAILED_INSTRUCTIONS",
    "INCOMP_LONGITUDINAL",
    "FAILED_CHECK",
    "LOW_EFFORT",
    "MALINGERING",
    "NO_CODE",
    "BAD_CODE",
    "NO_DATA",
    "UNSUPP_DEVICE",
    "OTHER",
}
# POST /api/v1/studies/: each field we send and its type
# (https://docs.prolific.com/api-reference/studies/get-study lists them; Prolific's CLI,
# github.com/prolific-oss/cli model/study.go, sends the same)
STUDY_FIELDS: dict[str, type | tuple[type, ...]] = {
    "name": str,
    "internal_name": str,
    "description": str,
    "external_study_url": str,
    "prolific_id_option": str,
    "completion_codes": list,
    "total_available_places": int,
    "estimated_completion_time": int,
    "reward": int,
    "device_compatibility": list,
}


@dataclass
class Call:
    method: str
    path: str
    query: dict[str, str]
    body: Any


class BadRequest(AssertionError):
    pass


@dataclass
class FakeProlific:
    """Prolific's studies, submissions and bulk bonuses, in memory."""

    studies: dict[str, dict[str, Any]] = field(default_factory=dict)
    submissions: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    bonuses: dict[str, dict[str, Any]] = field(default_factory=dict)
    paid: dict[str, int] = field(default_factory=dict)  # bulk bonus id -> pay calls
    calls: list[Call] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    # path suffix -> what happens after the call was recorded and processed
    after: dict[str, Callable[[], None]] = field(default_factory=dict)
    refuse: dict[str, tuple[int, Any]] = field(default_factory=dict)

    def transport(self) -> httpx2.MockTransport:
        return httpx2.MockTransport(self.handle)

    def writes(self) -> list[Call]:
        return [c for c in self.calls if c.method != "GET"]

    def handle(self, request: httpx2.Request) -> httpx2.Response:
        url = urlsplit(str(request.url))
        body = json.loads(request.content) if request.content else None
        call = Call(request.method, url.path, dict(parse_qsl(url.query)), body)
        self.calls.append(call)
        if request.headers.get("authorization") != f"Token {TOKEN}":
            return httpx2.Response(401, json={"error": {"detail": "bad token"}})
        if not url.path.startswith("/api/v1/"):
            self.problems.append(f"path outside /api/v1/: {url.path}")
            return httpx2.Response(404, json={"detail": "Not found."})
        path = url.path.removeprefix("/api/v1/")
        for suffix, (status, answer) in self.refuse.items():
            if path.endswith(suffix):
                return httpx2.Response(status, json=answer)
        try:
            response = self.route(request.method, path, call)
        except BadRequest as exc:
            self.problems.append(f"{request.method} {url.path}: {exc}")
            return httpx2.Response(400, json={"error": {"detail": str(exc)}})
        for suffix, hook in self.after.items():
            if path.endswith(suffix):
                hook()
        return response

    def route(self, method: str, path: str, call: Call) -> httpx2.Response:
        body = call.body
        if method == "POST" and path == "studies/":
            self.check_study(body)
            sid = f"st{len(self.studies) + 1:022d}"
            study = {**body, "id": sid, "status": "UNPUBLISHED", "places_taken": 0}
            self.studies[sid] = study
            self.submissions.setdefault(sid, [])
            return httpx2.Response(201, json=study)
        if method == "GET" and path == "studies/":
            return httpx2.Response(200, json={"results": list(self.studies.values())})
        m = re.fullmatch(r"studies/(\w+)/", path)
        if method == "GET" and m:
            if m[1] not in self.studies:
                return httpx2.Response(404, json={"error": {"detail": "Not found."}})
            return httpx2.Response(200, json=self.studies[m[1]])
        m = re.fullmatch(r"studies/(\w+)/transition/", path)
        if method == "POST" and m:
            if body != {"action": "PUBLISH"}:
                raise BadRequest(f"study transition body {body!r}")
            self.studies[m[1]]["status"] = "ACTIVE"
            return httpx2.Response(200, json=self.studies[m[1]])
        m = re.fullmatch(r"studies/(\w+)/submissions/", path)
        if method == "GET" and m:
            limit = int(call.query.get("limit", 20))
            offset = int(call.query.get("offset", 0))
            subs = self.submissions.get(m[1], [])
            return httpx2.Response(200, json={"results": subs[offset : offset + limit]})
        m = re.fullmatch(r"submissions/(\w+)/transition/", path)
        if method == "POST" and m:
            return self.transition(m[1], body)
        if method == "POST" and path == "submissions/bonus-payments/":
            return self.create_bonus(body)
        m = re.fullmatch(r"bulk-bonus-payments/(\w+)/pay/", path)
        if method == "POST" and m:
            if body is not None:
                raise BadRequest("the pay call takes no body")
            if m[1] not in self.bonuses:
                return httpx2.Response(404, json={"error": {"detail": "No such bulk bonus"}})
            self.paid[m[1]] = self.paid.get(m[1], 0) + 1
            return httpx2.Response(202, json={})
        raise BadRequest(f"no such route {method} {path}")

    def check_study(self, body: Any) -> None:
        if not isinstance(body, dict):
            raise BadRequest("the body is not an object")
        for name, kind in STUDY_FIELDS.items():
            if not isinstance(body.get(name), kind) or isinstance(body.get(name), bool):
                raise BadRequest(f"{name} must be {kind}, got {body.get(name)!r}")
        extra = set(body) - set(STUDY_FIELDS)
        if extra:
            raise BadRequest(f"fields the test does not know: {sorted(extra)}")
        if body["prolific_id_option"] not in ("question", "url_parameters", "not_required"):
            raise BadRequest("prolific_id_option")
        if not set(body["device_compatibility"]) <= {"desktop", "tablet", "mobile"}:
            raise BadRequest("device_compatibility")
        for code in body["completion_codes"]:
            if set(code) - {"code", "code_type", "actions", "actor"}:
                raise BadRequest(f"completion code fields {sorted(code)}")
            if not isinstance(code.get("code"), str) or code.get("code_type") not in (
                "COMPLETED",
                "FAILED_ATTENTION_CHECK",
                "FOLLOW_UP_STUDY",
                "GIVE_BONUS",
                "INCOMPATIBLE_DEVICE",
                "NO_CONSENT",
                "OTHER",
            ):
                raise BadRequest(f"completion code {code!r}")
            for a in code.get("actions", []):
                if a.get("action") not in ("MANUALLY_REVIEW", "AUTOMATICALLY_APPROVE"):
                    raise BadRequest(f"completion code action {a!r}")
        for placeholder in ("{{%PROLIFIC_PID%}}", "{{%STUDY_ID%}}", "{{%SESSION_ID%}}"):
            if placeholder not in body["external_study_url"]:
                raise BadRequest(f"external_study_url has no {placeholder}")

    def transition(self, sub_id: str, body: Any) -> httpx2.Response:
        if not isinstance(body, dict) or body.get("action") not in ("APPROVE", "REJECT"):
            raise BadRequest(f"submission transition body {body!r}")
        if body["action"] == "REJECT":
            if not isinstance(body.get("message"), str) or len(body["message"]) < 100:
                raise BadRequest("a rejection's message must be at least 100 characters")
            if body.get("rejection_category") not in REJECTION_CATEGORIES:
                raise BadRequest(f"rejection_category {body.get('rejection_category')!r}")
        elif set(body) != {"action"}:
            raise BadRequest(f"an approval carries only the action: {body!r}")
        for subs in self.submissions.values():
            for s in subs:
                if s["id"] == sub_id:
                    if s["status"] != "AWAITING REVIEW":
                        return httpx2.Response(400, json={"error": {"detail": "not awaiting"}})
                    s["status"] = "APPROVED" if body["action"] == "APPROVE" else "REJECTED"
                    return httpx2.Response(200, json=s)
        return httpx2.Response(404, json={"error": {"detail": "Not found."}})

    def create_bonus(self, body: Any) -> httpx2.Response:
        if not isinstance(body, dict) or set(body) != {"study_id", "csv_bonuses"}:
            raise BadRequest(f"bonus body {body!r}")
        if not isinstance(body["study_id"], str) or body["study_id"] not in self.studies:
            raise BadRequest(f"study_id {body['study_id']!r}")
        rows = body["csv_bonuses"]
        if not isinstance(rows, str) or not re.fullmatch(r"(\w+,\d+\.\d{2}\n)+", rows):
            raise BadRequest(f"csv_bonuses {rows!r}")
        known = {s["id"] for s in self.submissions[body["study_id"]]}
        known |= {s["participant_id"] for s in self.submissions[body["study_id"]]}
        amount = 0
        for line in rows.splitlines():
            who, value = line.split(",")
            if who not in known:
                return httpx2.Response(400, json={"error": {"detail": f"{who} not in study"}})
            amount += round(float(value) * 100)
        bid = f"bb{len(self.bonuses) + 1:022d}"
        fees = round(amount / 3)
        answer = {
            "id": bid,
            "study": body["study_id"],
            "amount": amount,
            "fees": fees,
            "total_amount": amount + fees,
        }
        self.bonuses[bid] = answer
        return httpx2.Response(201, json=answer)

    def submission(self, study_id: str, sid: str, worker: str, status: str) -> None:
        assert status in SUBMISSION_STATUSES
        self.submissions.setdefault(study_id, []).append(
            {"id": sid, "participant_id": worker, "status": status, "study_code": CODE}
        )


# --- fixtures --------------------------------------------------------------------------------


@dataclass
class Env:
    url: str
    study_file: Path
    study: StudyConfig
    fake: FakeProlific
    engine: sa.Engine

    def argv(self, verb: str, *extra: str) -> list[str]:
        base = ["prolific", verb, "--database-url", self.url, "--study", str(self.study_file)]
        if verb != "ledger":
            base += ["--api-url", API]
        return [*base, *extra]

    def session(self) -> Session:
        return session_factory(self.engine)()

    def rows(self, model: Any) -> list[Any]:
        with self.session() as s:
            return list(s.scalars(sa.select(model).order_by(model.id)))

    def participant(self, pid: str) -> Participant:
        with self.session() as s:
            p = s.get(Participant, pid)
            assert p is not None
            return p


def write_study(path: Path, *, extra: str = CODE_LINES, cap: float = 200, review: str = "") -> Path:
    path.write_text(STUDY.format(extra=extra, cap=cap, review=review))
    return path


@pytest.fixture
def make_env(
    tmp_path: Path,
    db_url: str,  # noqa: F811  (the fixture imported above)
    monkeypatch: pytest.MonkeyPatch,
) -> Iterator[Callable[..., Env]]:
    engines: list[sa.Engine] = []
    upgrade(db_url)

    def make(**study_kw: Any) -> Env:
        study_file = write_study(tmp_path / "study.toml", **study_kw)
        study = load_study(study_file)
        engine = make_engine(db_url)
        engines.append(engine)
        with session_factory(engine)() as s:
            ensure_study(s, study)
            s.commit()
        fake = FakeProlific()
        monkeypatch.setattr(
            prolific_cli, "http_client", lambda: httpx2.Client(transport=fake.transport())
        )
        return Env(db_url, study_file, study, fake, engine)

    monkeypatch.setenv(TOKEN_ENV, TOKEN)
    monkeypatch.setattr("sys.stdin", io.StringIO(""))  # not a terminal: --yes or refuse
    yield make
    for e in engines:
        e.dispose()


@pytest.fixture
def env(make_env: Callable[..., Env]) -> Env:
    return make_env()


def seed_posting(env: Env, prolific_id: str = "st1", places: int = 10) -> None:
    """A created Prolific study of the study, as create-study leaves it."""
    env.fake.studies[prolific_id] = {
        "id": prolific_id,
        "name": "Robot game",
        "internal_name": f"seed-{prolific_id}",
        "status": "ACTIVE",
        "total_available_places": places,
        "places_taken": 0,
    }
    env.fake.submissions.setdefault(prolific_id, [])
    with env.session() as s:
        s.add(
            Posting(
                study_id=env.study.id,
                platform="prolific",
                environment="live",
                kind="study",
                external_id=prolific_id,
                token=f"seed-{prolific_id}",
                status="created",
                committed_cents=places * 267,
                details={"body": {"reward": 200, "total_available_places": places}},
            )
        )
        s.commit()


def add_participant(
    env: Env,
    worker: str,
    session_id: str,
    status: str,
    *,
    prolific_study: str = "st1",
) -> str:
    with env.session() as s:
        p = Participant(
            study_id=env.study.id,
            platform="prolific",
            worker_id=worker,
            assignment_id=session_id,
            hit_id=prolific_study,
            external_session_id=session_id,
            condition="timeopt",
            status=status,
        )
        s.add(p)
        s.commit()
        return p.id


def run(env: Env, verb: str, *extra: str) -> int:
    return main(env.argv(verb, *extra))


# --- create-study ----------------------------------------------------------------------------


def test_create_study_sends_the_study_file_s_study_as_a_draft(
    env: Env, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run(env, "create-study", "--url", "https://study.example.org/", "--yes") == 0
    assert not env.fake.problems
    [call] = env.fake.calls
    assert (call.method, call.path) == ("POST", "/api/v1/studies/")
    [posting] = env.rows(Posting)
    assert call.body == {
        "name": "Robot game",
        "internal_name": posting.token,
        "description": env.study.consent.description,
        "external_study_url": "https://study.example.org/?PROLIFIC_PID={{%PROLIFIC_PID%}}"
        "&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}",
        "prolific_id_option": "url_parameters",
        "completion_codes": [
            {"code": CODE, "code_type": "COMPLETED", "actions": [{"action": "MANUALLY_REVIEW"}]}
        ],
        "total_available_places": 10,
        "estimated_completion_time": 12,
        "reward": 200,
        "device_compatibility": ["desktop"],
    }
    assert posting.status == "created"
    assert posting.external_id == next(iter(env.fake.studies))
    assert (posting.platform, posting.environment, posting.kind) == ("prolific", "live", "study")
    assert posting.committed_cents == 10 * (200 + 67)  # rewards and Prolific's third
    assert env.fake.studies[posting.external_id]["status"] == "UNPUBLISHED"
    out = capsys.readouterr().out
    assert "a draft" in out
    assert "$26.70" in out


def test_the_study_link_is_what_the_join_page_reads(env: Env) -> None:
    link = external_url("https://study.example.org/?lang=en")
    filled = (
        link.replace("{{%PROLIFIC_PID%}}", "5F00AA")
        .replace("{{%STUDY_ID%}}", "st1")
        .replace("{{%SESSION_ID%}}", "se1")
    )
    launch = launch_params(dict(parse_qsl(urlsplit(filled).query)))
    assert launch["platform"] == "prolific"
    assert launch["missing"] == []
    assert (launch["worker_id"], launch["hit_id"], launch["external_session_id"]) == (
        "5F00AA",
        "st1",
        "se1",
    )
    assert urlsplit(filled).query.startswith("lang=en&")
    with pytest.raises(ledger.Refused, match="already has"):
        external_url("https://x.org/?PROLIFIC_PID=1")


def test_publish_publishes_the_draft(env: Env) -> None:
    assert run(env, "create-study", "--url", "https://s.example.org/", "--publish", "--yes") == 0
    create, publish = env.fake.writes()
    sid = next(iter(env.fake.studies))
    assert (publish.path, publish.body) == (
        f"/api/v1/studies/{sid}/transition/",
        {"action": "PUBLISH"},
    )
    assert env.fake.studies[sid]["status"] == "ACTIVE"
    assert "published_at" in env.rows(Posting)[0].details


def test_dry_run_sends_no_request_and_writes_nothing(
    env: Env, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv(TOKEN_ENV)  # not even the token is needed
    assert run(env, "create-study", "--url", "https://s.example.org/", "--dry-run") == 0
    assert env.fake.calls == []
    assert env.rows(Posting) == []
    out = capsys.readouterr().out
    assert "dry run: nothing sent" in out
    assert "$26.70" in out


def test_a_study_file_without_a_completion_code_is_refused(
    make_env: Callable[..., Env], capsys: pytest.CaptureFixture[str]
) -> None:
    env = make_env(extra="")
    with pytest.raises(SystemExit) as exit_:
        run(env, "create-study", "--url", "https://s.example.org/", "--yes")
    assert exit_.value.code == 2
    assert "no completion_code" in capsys.readouterr().err
    assert env.fake.calls == []
    assert env.rows(Posting) == []


def test_the_spend_cap_refuses_and_nothing_is_sent(
    make_env: Callable[..., Env], capsys: pytest.CaptureFixture[str]
) -> None:
    env = make_env(cap=20)  # 10 places cost $26.70
    with pytest.raises(SystemExit) as exit_:
        run(env, "create-study", "--url", "https://s.example.org/", "--yes")
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "spend cap is $20.00" in err
    assert "Nothing was sent" in err
    assert env.fake.calls == []
    assert env.rows(Posting) == []
    # fewer places fit
    assert (
        run(env, "create-study", "--url", "https://s.example.org/", "--places", "7", "--yes") == 0
    )
    assert env.fake.writes()[0].body["total_available_places"] == 7


def test_no_yes_in_a_non_interactive_shell_refuses(
    env: Env, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        run(env, "create-study", "--url", "https://s.example.org/")
    assert exit_.value.code == 2
    assert "add --yes" in capsys.readouterr().err
    assert env.fake.calls == []
    assert env.rows(Posting) == []


def test_an_interactive_no_does_nothing(env: Env, monkeypatch: pytest.MonkeyPatch) -> None:
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.setattr("sys.stdin", Terminal("y\n"))  # only the study id goes on
    assert run(env, "create-study", "--url", "https://s.example.org/") == 1
    assert env.fake.calls == []
    assert env.rows(Posting) == []
    monkeypatch.setattr("sys.stdin", Terminal(f"{env.study.id}\n"))
    assert run(env, "create-study", "--url", "https://s.example.org/") == 0
    assert len(env.fake.writes()) == 1


def test_a_rerun_after_a_lost_answer_finds_the_draft_instead_of_creating_another(
    env: Env, capsys: pytest.CaptureFixture[str]
) -> None:
    def lose_answer() -> None:
        raise httpx2.ReadTimeout("the answer was lost")

    env.fake.after["studies/"] = lose_answer
    assert run(env, "create-study", "--url", "https://s.example.org/", "--yes") == 1
    assert "no answer from Prolific" in capsys.readouterr().err
    [posting] = env.rows(Posting)
    assert posting.status == "pending"
    assert len(env.fake.studies) == 1
    del env.fake.after["studies/"]
    assert run(env, "create-study", "--url", "https://other.example.org/", "--yes") == 0
    assert "found the draft an earlier run created" in capsys.readouterr().out
    assert [c.method for c in env.fake.calls if c.path == "/api/v1/studies/"] == ["POST", "GET"]
    assert len(env.fake.studies) == 1
    [posting] = env.rows(Posting)
    assert posting.status == "created"
    assert posting.external_id == next(iter(env.fake.studies))


def test_a_refused_creation_is_reported_and_leaves_no_posting(
    env: Env, capsys: pytest.CaptureFixture[str]
) -> None:
    env.fake.refuse["studies/"] = (400, {"error": {"detail": {"reward": ["Too low."]}}})
    assert run(env, "create-study", "--url", "https://s.example.org/", "--yes") == 1
    err = capsys.readouterr().err
    assert "Prolific refused POST /api/v1/studies/ (HTTP 400): reward: Too low." in err
    assert "Traceback" not in err
    assert env.rows(Posting) == []


def test_a_network_error_is_one_line(
    env: Env, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def down(request: httpx2.Request) -> httpx2.Response:
        raise httpx2.ConnectError("connection refused")

    monkeypatch.setattr(
        prolific_cli, "http_client", lambda: httpx2.Client(transport=httpx2.MockTransport(down))
    )
    assert run(env, "create-study", "--url", "https://s.example.org/", "--yes") == 1
    err = capsys.readouterr().err
    assert "cannot reach Prolific" in err
    assert "Traceback" not in err
    assert env.rows(Posting) == []  # certainly not created: nothing to resume


def test_list_shows_prolific_s_status_and_places(
    env: Env, capsys: pytest.CaptureFixture[str]
) -> None:
    seed_posting(env)
    env.fake.studies["st1"]["places_taken"] = 3
    assert run(env, "list") == 0
    out = capsys.readouterr().out
    assert "st1" in out
    assert "ACTIVE" in out
    assert "3/10" in out


# --- reconcile, approve, reject ------------------------------------------------------------


@pytest.fixture
def reviewed(make_env: Callable[..., Env]) -> tuple[Env, dict[str, str]]:
    env = make_env(review=f'reject = ["unknown", "screened_out"]\nreason = "{REASON}"')
    seed_posting(env)
    f = env.fake
    ids = {
        "done": add_participant(env, "aa01", "se01", "submitted"),
        "done_no_survey": add_participant(env, "aa02", "se02", "completed"),
        "midway": add_participant(env, "aa03", "se03", "started"),
        "screened": add_participant(env, "aa04", "se04", "screened_out"),
        "left": add_participant(env, "aa05", "se05", "started"),
        "slow": add_participant(env, "aa06", "se06", "consented"),
        "lost": add_participant(env, "aa07", "se07", "submitted"),
    }
    f.submission("st1", "se01", "aa01", "AWAITING REVIEW")
    f.submission("st1", "se02", "aa02", "AWAITING REVIEW")
    f.submission("st1", "se03", "aa03", "AWAITING REVIEW")
    f.submission("st1", "se04", "aa04", "AWAITING REVIEW")
    f.submission("st1", "se05", "aa05", "RETURNED")
    f.submission("st1", "se06", "aa06", "TIMED-OUT")
    f.submission("st1", "se09", "aa09", "AWAITING REVIEW")  # nobody here
    f.submission("st1", "se10", "aa10", "ACTIVE")  # has not reached the join page
    return env, ids


def test_reconcile_sorts_every_submission_and_participant(
    reviewed: tuple[Env, dict[str, str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    env, ids = reviewed
    out_json = tmp_path / "rec.json"
    assert run(env, "reconcile", "--json", str(out_json)) == 0
    assert env.fake.writes() == []
    data = json.loads(out_json.read_text())
    by = {(r["submission"] or r["participant"]): r["category"] for r in data["rows"]}
    assert by == {
        "se01": "matched",
        "se02": "matched",
        "se03": "not_completed",
        "se04": "screened_out",
        "se05": "returned",
        "se06": "timed_out",
        "se09": "unknown",
        "se10": "not_joined",
        ids["lost"]: "not_submitted",
    }
    assert data["counts"]["matched"] == 2
    assert data["counts"]["unknown"] == 1
    assert "not_submitted 1" in capsys.readouterr().out
    assert env.participant(ids["left"]).status == "started"  # not without --apply
    assert run(env, "reconcile", "--apply") == 0
    assert env.participant(ids["left"]).status == "returned"
    assert env.participant(ids["slow"]).status == "abandoned"
    assert env.participant(ids["done"]).status == "submitted"


def test_reconcile_apply_records_what_prolific_decided(env: Env) -> None:
    # as MTurk's reconcile does: an auto-approval or a decision on Prolific's dashboard
    # becomes the status here, so that bonus pays whom Prolific approved
    seed_posting(env)
    done = add_participant(env, "aa01", "se01", "completed")
    refused = add_participant(env, "aa02", "se02", "submitted")
    midway = add_participant(env, "aa03", "se03", "started")
    env.fake.submission("st1", "se01", "aa01", "APPROVED")
    env.fake.submission("st1", "se02", "aa02", "REJECTED")
    env.fake.submission("st1", "se03", "aa03", "APPROVED")
    assert run(env, "reconcile") == 0
    assert env.participant(done).status == "completed"  # not without --apply
    assert run(env, "reconcile", "--apply") == 0
    assert env.fake.writes() == []  # nothing is sent to Prolific
    approved = env.participant(done)
    assert (approved.status, approved.submitted_at is not None) == ("approved", True)
    assert env.participant(refused).status == "rejected"
    assert env.participant(midway).status == "started"  # never finished here: stays
    with env.session() as s:
        assert [d.participant.id for d in plan_bonus(s, env.study).new] == [done]


def test_approve_approves_those_who_finished(
    reviewed: tuple[Env, dict[str, str]], capsys: pytest.CaptureFixture[str]
) -> None:
    env, ids = reviewed
    # a dry run sends no request at all: before any read it has nothing to plan from
    assert run(env, "approve", "--dry-run") == 0
    assert env.fake.calls == []
    assert "run `assistlab prolific reconcile` first" in capsys.readouterr().out
    # reconcile reads Prolific's submissions and keeps them: the dry run plans from that
    assert run(env, "reconcile") == 0
    reads = len(env.fake.calls)
    capsys.readouterr()
    assert run(env, "approve", "--dry-run") == 0
    assert len(env.fake.calls) == reads
    out = capsys.readouterr().out
    assert "$4.00 in rewards" in out
    assert "submissions as read at" in out
    assert run(env, "approve", "--yes") == 0
    writes = env.fake.writes()
    assert [(c.path, c.body) for c in writes] == [
        ("/api/v1/submissions/se01/transition/", {"action": "APPROVE"}),
        ("/api/v1/submissions/se02/transition/", {"action": "APPROVE"}),
    ]
    assert not env.fake.problems
    assert env.participant(ids["done"]).status == "approved"
    done_no_survey = env.participant(ids["done_no_survey"])
    assert done_no_survey.status == "approved"
    assert done_no_survey.submitted_at is not None
    assert env.participant(ids["midway"]).status == "started"
    assert run(env, "approve", "--yes") == 0  # nothing left awaiting review
    assert len(env.fake.writes()) == 2


def test_reject_refuses_without_review_rules(env: Env, capsys: pytest.CaptureFixture[str]) -> None:
    seed_posting(env)
    env.fake.submission("st1", "se09", "aa09", "AWAITING REVIEW")
    with pytest.raises(SystemExit) as exit_:
        run(env, "reject", "--reason", REASON, "--yes")
    assert exit_.value.code == 2
    assert "[review] reject names no rule" in capsys.readouterr().err
    assert env.fake.calls == []


def test_reject_rejects_only_what_the_rules_mark(
    reviewed: tuple[Env, dict[str, str]], capsys: pytest.CaptureFixture[str]
) -> None:
    env, ids = reviewed
    assert run(env, "reject", "--yes") == 0
    writes = env.fake.writes()
    assert [(c.path, c.body["rejection_category"]) for c in writes] == [
        ("/api/v1/submissions/se04/transition/", "FAILED_CHECK"),
        ("/api/v1/submissions/se09/transition/", "NO_DATA"),
    ]
    assert all(c.body["action"] == "REJECT" and c.body["message"] == REASON for c in writes)
    assert not env.fake.problems
    assert env.participant(ids["screened"]).status == "screened_out"  # final here
    assert env.participant(ids["midway"]).status == "started"  # not_completed: no rule
    assert "stays screened_out" in capsys.readouterr().out


def test_reject_refuses_a_message_prolific_would_refuse(
    reviewed: tuple[Env, dict[str, str]], capsys: pytest.CaptureFixture[str]
) -> None:
    env, _ = reviewed
    with pytest.raises(SystemExit) as exit_:
        run(env, "reject", "--reason", "Not completed.", "--yes")
    assert exit_.value.code == 2
    assert "at least 100 characters" in capsys.readouterr().err
    assert env.fake.calls == []


# --- bonuses ---------------------------------------------------------------------------------


@pytest.fixture
def approved(env: Env) -> tuple[Env, str]:
    seed_posting(env)
    env.fake.submission("st1", "se01", "aa01", "APPROVED")
    return env, add_participant(env, "aa01", "se01", "approved")


def payment(env: Env) -> Payment:
    [row] = env.rows(Payment)
    return row


def test_bonus_sets_up_and_pays_one_bulk_bonus_per_participant(
    approved: tuple[Env, str], capsys: pytest.CaptureFixture[str]
) -> None:
    env, pid = approved
    env.fake.submission("st1", "se02", "aa02", "APPROVED")
    pid2 = add_participant(env, "aa02", "se02", "approved")
    assert run(env, "bonus", "--yes") == 0
    calls = [(c.path, c.body) for c in env.fake.calls]
    bb1, bb2 = sorted(env.fake.bonuses)
    assert calls == [
        ("/api/v1/submissions/bonus-payments/", {"study_id": "st1", "csv_bonuses": "se01,1.00\n"}),
        (f"/api/v1/bulk-bonus-payments/{bb1}/pay/", None),
        ("/api/v1/submissions/bonus-payments/", {"study_id": "st1", "csv_bonuses": "se02,1.00\n"}),
        (f"/api/v1/bulk-bonus-payments/{bb2}/pay/", None),
    ]
    assert not env.fake.problems
    rows = env.rows(Payment)
    assert [(r.status, r.external_id, r.attempts) for r in rows] == [
        ("paid", bb1, 1),
        ("paid", bb2, 1),
    ]
    assert rows[0].amount_cents == 100
    assert rows[0].fee_cents == 33
    assert rows[0].sent_at is not None
    assert rows[0].paid_at is not None
    assert env.participant(pid).status == "bonused"
    assert env.participant(pid2).status == "bonused"
    assert run(env, "bonus", "--yes") == 0
    assert len(env.fake.calls) == 4  # nothing left to pay
    assert "no bonus to pay" in capsys.readouterr().out


def test_bonus_dry_run_sends_nothing(
    approved: tuple[Env, str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    env, pid = approved
    monkeypatch.delenv(TOKEN_ENV)
    assert run(env, "bonus", "--dry-run") == 0
    assert env.fake.calls == []
    assert env.rows(Payment) == []
    assert "total $1.33" in capsys.readouterr().out
    assert env.participant(pid).status == "approved"


def test_bonus_past_the_spend_cap_is_refused(
    make_env: Callable[..., Env], capsys: pytest.CaptureFixture[str]
) -> None:
    env = make_env(cap=27)  # the posting committed $26.70; a bonus is $1.33
    seed_posting(env)
    add_participant(env, "aa01", "se01", "approved")
    with pytest.raises(SystemExit) as exit_:
        run(env, "bonus", "--yes")
    assert exit_.value.code == 2
    assert "$0.30 is left" in capsys.readouterr().err
    assert env.fake.calls == []
    assert env.rows(Payment) == []


def test_a_lost_pay_answer_is_never_paid_again_until_the_researcher_says(
    approved: tuple[Env, str], capsys: pytest.CaptureFixture[str]
) -> None:
    env, pid = approved

    def lose_answer() -> None:
        raise httpx2.ReadTimeout("the answer was lost")

    env.fake.after["/pay/"] = lose_answer  # Prolific paid; the answer never came
    assert run(env, "bonus", "--yes") == 1
    assert "no answer from Prolific" in capsys.readouterr().err
    row = payment(env)
    assert (row.status, row.attempts, row.paid_at) == ("pending", 1, None)
    assert row.sent_at is not None
    assert row.external_id in env.fake.bonuses
    assert sum(env.fake.paid.values()) == 1
    del env.fake.after["/pay/"]
    before = len(env.fake.calls)
    assert run(env, "bonus", "--yes") == 1  # exit 1: a payment needs the researcher
    out = capsys.readouterr().out
    assert "uncertain: payment" in out
    assert "check Prolific's dashboard" in out
    assert f"--confirm-paid {row.id}" in out
    assert len(env.fake.calls) == before  # no request at all, above all no second pay
    assert payment(env).attempts == 1
    assert run(env, "bonus", "--confirm-paid", str(row.id)) == 0
    assert len(env.fake.calls) == before
    assert payment(env).status == "paid"
    assert env.participant(pid).status == "bonused"
    assert sum(env.fake.paid.values()) == 1


def test_a_crash_after_the_pay_call_is_uncertain_on_the_next_run(
    approved: tuple[Env, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    env, _ = approved

    def crash(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("the process died here")

    monkeypatch.setattr(ledger, "mark_paid", crash)
    with env.session() as s, httpx2.Client(transport=env.fake.transport()) as http:
        client = ProlificClient(http, token=TOKEN, base_url=API)
        plan = plan_bonus(s, env.study)
        with pytest.raises(RuntimeError):
            bonus(s, env.study, client, plan)
    monkeypatch.undo()
    row = payment(env)
    assert (row.status, row.attempts, row.paid_at) == ("pending", 1, None)
    with env.session() as s:
        plan = plan_bonus(s, env.study)
    assert plan.new == []
    assert plan.resume == []
    assert [r.id for r in plan.uncertain] == [row.id]
    assert sum(env.fake.paid.values()) == 1


def test_resend_pays_an_uncertain_payment_again(
    approved: tuple[Env, str], capsys: pytest.CaptureFixture[str]
) -> None:
    env, pid = approved

    def lose_answer() -> None:
        raise httpx2.ReadTimeout("the answer was lost")

    env.fake.after["/pay/"] = lose_answer
    assert run(env, "bonus", "--yes") == 1
    del env.fake.after["/pay/"]
    row = payment(env)
    with pytest.raises(SystemExit):  # asks, and this shell cannot answer
        run(env, "bonus", "--resend", str(row.id))
    assert sum(env.fake.paid.values()) == 1
    assert run(env, "bonus", "--resend", str(row.id), "--yes") == 0
    assert env.fake.paid == {row.external_id: 2}  # the researcher saw it was not paid
    row = payment(env)
    assert (row.status, row.attempts) == ("paid", 2)
    assert env.participant(pid).status == "bonused"


def test_a_set_up_bonus_that_was_never_sent_is_paid_without_a_second_set_up(
    approved: tuple[Env, str],
) -> None:
    env, pid = approved
    # what a crash between the set-up's commit and the pay leaves: an id, no sent_at
    with env.session() as s, httpx2.Client(transport=env.fake.transport()) as http:
        client = ProlificClient(http, token=TOKEN, base_url=API)
        p = s.get(Participant, pid)
        assert p is not None
        due = ledger.bonus_due(s, env.study, p, platform="prolific")
        row = ledger.pending_payment(
            s, env.study, due, platform="prolific", environment="live", reason="thanks"
        )
        bulk = client.create_bonus("st1", "se01,1.00\n")["id"]
        row.external_id = bulk
        s.commit()
    before = len(env.fake.calls)
    assert run(env, "bonus", "--yes") == 0
    assert [c.path for c in env.fake.calls[before:]] == [f"/api/v1/bulk-bonus-payments/{bulk}/pay/"]
    assert payment(env).status == "paid"
    assert env.fake.paid == {bulk: 1}


def test_a_refused_pay_is_not_uncertain(
    approved: tuple[Env, str], capsys: pytest.CaptureFixture[str]
) -> None:
    env, _ = approved
    env.fake.refuse["/pay/"] = (400, {"error": {"detail": "Insufficient balance"}})
    assert run(env, "bonus", "--yes") == 1
    assert "Insufficient balance" in capsys.readouterr().err
    row = payment(env)
    assert row.status == "pending"
    assert row.sent_at is None
    assert "Insufficient" in (row.error or "")
    del env.fake.refuse["/pay/"]
    assert run(env, "bonus", "--yes") == 0
    assert payment(env).status == "paid"
    assert payment(env).attempts == 2
    assert len(env.fake.bonuses) == 1  # the same set-up, paid on the second try


def test_ledger_prints_the_rows_and_totals(
    approved: tuple[Env, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    env, _ = approved
    assert run(env, "bonus", "--yes") == 0
    capsys.readouterr()
    path = tmp_path / "ledger.json"
    assert main(env.argv("ledger", "--json", str(path))) == 0
    out = capsys.readouterr().out
    assert "aa01" in out
    assert "$1.00" in out
    assert "$0.33" in out
    assert "prolific/live" in out
    data = json.loads(path.read_text())
    assert data["rows"][0]["status"] == "paid"
    assert data["summary"]["prolific/live"]["paid"] == {
        "rows": 1,
        "amount_cents": 100,
        "fee_cents": 33,
    }


def test_bonus_skips_a_participant_without_a_prolific_study_id(
    env: Env, capsys: pytest.CaptureFixture[str]
) -> None:
    seed_posting(env)
    with env.session() as s:
        p = Participant(
            study_id=env.study.id,
            platform="prolific",
            worker_id="aa01",
            assignment_id="se01",
            hit_id=None,
            external_session_id="se01",
            condition="timeopt",
            status="approved",
        )
        s.add(p)
        s.commit()
    assert run(env, "bonus", "--yes") == 0
    assert "has no Prolific STUDY_ID" in capsys.readouterr().out
    assert env.fake.calls == []
    assert env.rows(Payment) == []


def test_a_bonus_never_sent_can_be_cancelled_and_an_uncertain_one_cannot(
    approved: tuple[Env, str], capsys: pytest.CaptureFixture[str]
) -> None:
    env, pid = approved
    with env.session() as s:
        p = s.get(Participant, pid)
        assert p is not None
        due = ledger.bonus_due(s, env.study, p, platform="prolific")
        row = ledger.pending_payment(
            s, env.study, due, platform="prolific", environment="live", reason="thanks"
        )
        s.commit()
        payment_id = row.id
    assert run(env, "bonus", "--cancel", str(payment_id), "--dry-run") == 0
    assert payment(env).status == "pending"
    assert run(env, "bonus", "--cancel", str(payment_id)) == 0
    assert payment(env).status == "cancelled"
    assert run(env, "bonus", "--yes") == 0  # nothing owed: the cancelled row stays
    assert env.fake.paid == {}
    with env.session() as s:
        row = s.get_one(Payment, payment_id)
        row.status, row.sent_at = "pending", utcnow()  # as if its pay request went out
        s.commit()
    capsys.readouterr()
    with pytest.raises(SystemExit):
        run(env, "bonus", "--cancel", str(payment_id))
    assert "may have been paid" in capsys.readouterr().err
