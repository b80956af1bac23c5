"""Who may join as whom (docs/participants.md, "Identity"), on both backends.

Each finding of issue 10 as an attack: a re-join with someone's two URL ids (hijack), a
made-up assignment under a known worker id (squat), the refusal as an oracle of who took
part (membership), ``repeater1`` / ``"REPEATER1 "`` past the repeat check (case, space),
and ``local`` / ``bot`` links in production (platform).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.app import create_app
from server.config import Settings
from server.db import Database, upgrade
from server.study.models.study import Participant

STUDY = """
id = "identity"
name = "identity"
maps = ["tiny"]
conditions = ["direct", "timeopt"]
trials_per_participant = 1
practice_trials = 0
excluded_studies = ["older"]
{extra}
"""
SECRET = "identity-test-secret-0123456789-abcdefghij"


def _client(db_url: str, tmp_path: Path, *, env: str = "test", extra: str = "") -> TestClient:
    upgrade(db_url)
    (tmp_path / "study.toml").write_text(STUDY.format(extra=extra))
    settings = Settings(
        env=env,  # type: ignore[arg-type]
        database_url=db_url,
        study_file=tmp_path / "study.toml",
        secret_key=SECRET,
        join_rate_limit="off",
    )
    return TestClient(create_app(settings))


@pytest.fixture
def client(db_url: str, tmp_path: Path) -> Iterator[TestClient]:
    with _client(db_url, tmp_path) as c:
        yield c


def _join(
    client: TestClient,
    worker: str = "A1WORKER",
    assignment: str = "ASSIGN1",
    *,
    keys: list[str] | None = None,
    platform: str = "mturk",
) -> Any:
    body: dict[str, Any] = {
        "platform": platform,
        "worker_id": worker,
        "assignment_id": assignment,
        "hit_id": "HIT1",
    }
    if keys is not None:
        body["resume_keys"] = keys
    return client.post("/api/join", json=body)


def _me(client: TestClient, token: str) -> int:
    return client.get("/api/me", headers={"Authorization": f"Bearer {token}"}).status_code


def _participants(client: TestClient) -> list[Participant]:
    with client.app.state.runtime.db.sessions() as s:  # type: ignore[attr-defined]
        rows = s.scalars(sa.select(Participant).order_by(Participant.created_at)).all()
        s.expunge_all()
        return list(rows)


def test_a_rejoin_with_the_two_url_ids_alone_takes_nothing(client: TestClient) -> None:
    """Hijack: someone who knows the worker's two ids cannot take over the attempt."""
    first = _join(client)
    assert first.status_code == 201
    victim = first.json()
    assert victim["resume_key"]
    assert victim["resumed"] is False
    attack = _join(client)
    assert attack.status_code == 409
    assert "recovery code" in attack.json()["detail"]
    assert "token" not in attack.json()
    assert _me(client, victim["token"]) == 200  # the worker's session is untouched
    wrong = _join(client, keys=["x" * 43])
    assert wrong.status_code == 409
    # the browser that holds the key resumes it (and only then is the old token retired)
    back = _join(client, keys=["y" * 43, victim["resume_key"]])
    assert back.status_code == 201, back.text
    assert back.json()["resumed"] is True
    assert back.json()["participant"] == victim["participant"]
    assert back.json()["resume_key"] is None  # given once
    assert _me(client, victim["token"]) == 401
    assert _me(client, back.json()["token"]) == 200


def test_a_made_up_assignment_does_not_lock_the_real_worker_out(client: TestClient) -> None:
    """Squat: a join as a known worker id under a made-up assignment comes first; the
    real worker still gets a place, marked as a possible repeat of the squatter's."""
    squat = _join(client, assignment="MADEUP")
    assert squat.status_code == 201
    real = _join(client, assignment="REALASSIGNMENT")
    assert real.status_code == 201, real.text
    assert real.json()["resumed"] is False
    assert real.json()["participant"] != squat.json()["participant"]
    rows = {p.id: p for p in _participants(client)}
    assert rows[real.json()["participant"]].repeat_of == squat.json()["participant"]
    assert rows[squat.json()["participant"]].repeat_of is None


def test_the_answer_tells_nobody_else_whether_a_worker_took_part(client: TestClient) -> None:
    """Membership: without a key, a known worker id and an unknown one get answers of the
    same status and shape; only the browser holding the earlier attempt's key is told."""
    first = _join(client, worker="A1KNOWN").json()
    known = _join(client, worker="A1KNOWN", assignment="OTHER")
    unknown = _join(client, worker="A1NEVERSEEN", assignment="OTHER")
    assert known.status_code == unknown.status_code == 201
    assert set(known.json()) == set(unknown.json())
    assert known.json()["resumed"] is unknown.json()["resumed"] is False
    proven = _join(client, worker="A1KNOWN", assignment="THIRD", keys=[first["resume_key"]])
    assert proven.status_code == 403
    assert "already took part in this study" in proven.json()["detail"]


@pytest.mark.parametrize("spelling", ["repeater1", "REPEATER1 ", " Repeater1"])
def test_case_and_spaces_name_the_same_mturk_worker(client: TestClient, spelling: str) -> None:
    first = _join(client, worker="REPEATER1", assignment="ASG1").json()
    assert first["worker_id"] == "REPEATER1"
    again = _join(client, worker=spelling, assignment="ASG2", keys=[first["resume_key"]])
    assert again.status_code == 403, again.text
    # without the key it is a second attempt of the same worker, marked as such
    blind = _join(client, worker=spelling, assignment="asg3")
    assert blind.status_code == 201
    assert blind.json()["worker_id"] == "REPEATER1"
    assert blind.json()["assignment_id"] == "ASG3"
    rows = {p.id: p for p in _participants(client)}
    assert rows[blind.json()["participant"]].repeat_of == first["participant"]
    # the same assignment in other letters is the same attempt: proof needed
    assert _join(client, worker=spelling, assignment="asg1").status_code == 409


def test_ids_outside_printable_ascii_are_refused(client: TestClient) -> None:
    for bad, why in (("A1\x00B", "NUL"), ("A1 B", "printable ASCII"), ("A1\tB", "ASCII")):
        r = _join(client, worker=bad)
        assert r.status_code == 422, (bad, r.text)
        assert why in r.text
    assert "printable ASCII" in _join(client, worker="é").text


def test_a_repeat_in_an_excluded_study_is_refused_with_proof(db_url: str, tmp_path: Path) -> None:
    older = tmp_path / "older"
    older.mkdir()
    (older / "study.toml").write_text(
        STUDY.replace('id = "identity"', 'id = "older"').format(extra="")
    )
    upgrade(db_url)
    settings = Settings(
        env="test",
        database_url=db_url,
        study_file=older / "study.toml",
        secret_key=SECRET,
        join_rate_limit="off",
    )
    with TestClient(create_app(settings)) as c:
        key = _join(c, worker="A1OLD").json()["resume_key"]
    with _client(db_url, tmp_path) as c:
        refused = _join(c, worker="a1old", assignment="NEW", keys=[key])
        assert refused.status_code == 403
        assert "'older', which it excludes" in refused.json()["detail"]
        assert _join(c, worker="a1old", assignment="NEW").status_code == 201


def test_a_study_may_refuse_unproven_repeats(db_url: str, tmp_path: Path) -> None:
    with _client(db_url, tmp_path, extra='repeat_workers = "refuse"') as c:
        assert _join(c).status_code == 201
        r = _join(c, assignment="SECOND")
        assert r.status_code == 403
        assert "already took part" in r.json()["detail"]


def test_local_and_bot_links_are_refused_in_production(db_url: str, tmp_path: Path) -> None:
    with _client(db_url, tmp_path, env="production") as c:
        for platform in ("local", "bot"):
            r = _join(c, platform=platform)
            assert r.status_code == 403
            assert "mturk and prolific" in r.json()["detail"]
        assert _join(c, platform="mturk").status_code == 201
        assert _participants(c)[0].platform == "mturk"
    with _client(db_url, tmp_path, env="development") as c:
        assert _join(c, worker="LOCAL1", platform="local").status_code == 201


def test_each_participant_gets_a_completion_code_of_its_own(client: TestClient) -> None:
    codes = []
    for worker in ("L1", "L2"):
        token = _join(client, worker=worker, platform="local").json()["token"]
        auth = {"Authorization": f"Bearer {token}"}
        with client.app.state.runtime.db.sessions() as s:  # type: ignore[attr-defined]
            s.execute(
                sa.update(Participant)
                .where(Participant.worker_id == worker)
                .values(status="completed")
            )
            s.commit()
        items = client.get("/api/me", headers=auth).json()["survey"]
        answers = {i["id"]: 4 for i in items if i["kind"] == "likert"}
        assert (
            client.post("/api/survey", headers=auth, json={"answers": answers}).status_code == 200
        )
        done = client.post("/api/submit", headers=auth, json={}).json()
        again = client.post("/api/submit", headers=auth, json={}).json()
        assert done["completion_code"] == again["completion_code"]
        codes.append(done["completion_code"])
    assert codes[0] != codes[1]
    assert all(len(c) == 12 for c in codes)
    stored = {p.worker_id: p.completion_code for p in _participants(client)}
    assert stored == {"L1": codes[0], "L2": codes[1]}


def test_a_stale_participant_is_marked_abandoned_and_frees_its_slot(
    db_url: str, tmp_path: Path
) -> None:
    from datetime import timedelta

    from server.study.config import load_study
    from server.study.models.base import utcnow
    from server.study.models.study import Event
    from server.training.trainer import Trainer

    with _client(db_url, tmp_path, extra="stale_after_minutes = 30") as c:
        gone = _join(c, worker="GONE").json()
        assert _participants(c)[0].condition == "direct"
        fresh = _join(c, worker="FRESH").json()  # timeopt: the least filled
        with c.app.state.runtime.db.sessions() as s:  # type: ignore[attr-defined]
            old = utcnow() - timedelta(minutes=45)
            s.execute(
                sa.update(Participant)
                .where(Participant.id == gone["participant"])
                .values(updated_at=old, created_at=old)
            )
            s.commit()
        db = Database(db_url)
        trainer = Trainer(db, load_study(tmp_path / "study.toml"))
        try:
            assert trainer.sweep_stale() == [gone["participant"]]
            assert trainer.sweep_stale() == []  # once
        finally:
            trainer.stop()
            db.dispose()
        rows = {p.id: p for p in _participants(c)}
        assert rows[gone["participant"]].status == "abandoned"
        assert rows[fresh["participant"]].status == "allocated"
        with c.app.state.runtime.db.sessions() as s:  # type: ignore[attr-defined]
            event = s.scalars(sa.select(Event).where(Event.kind == "idle")).one()
            assert event.participant_id == gone["participant"]
            assert event.payload == {"phase": "stale", "after_minutes": 30.0}
        # the slot it held is free: the next worker gets its condition
        nxt = _join(c, worker="NEXT").json()
        assert {p.id: p for p in _participants(c)}[nxt["participant"]].condition == "direct"
        # and its token says so: the page shows that the part has ended
        me = c.get("/api/me", headers={"Authorization": f"Bearer {gone['token']}"})
        assert me.json()["status"] == "abandoned"


def test_a_recovery_code_moves_the_attempt_to_a_new_browser(
    client: TestClient, db_url: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.cli import main

    first = _join(client).json()
    # the researcher's command, with the ids as the worker typed them in a message
    argv = ["admin", "recovery-code", "--database-url", db_url]
    assert main([*argv, "--worker", " a1worker", "--assignment", "assign1"]) == 0
    out = capsys.readouterr()
    code = out.out.strip()
    assert first["participant"] in out.err
    back = _join(client, keys=[code])
    assert back.status_code == 201, back.text
    assert back.json()["participant"] == first["participant"]
    assert _join(client, keys=[first["resume_key"]]).status_code == 409  # the old key is gone
    with pytest.raises(SystemExit):
        main([*argv, "--worker", "NOBODY", "--assignment", "assign1"])
    assert "no participant with worker 'NOBODY'" in capsys.readouterr().err


def test_a_join_repeated_after_a_lost_answer_proves_itself_with_its_proposed_key(
    client: TestClient,
) -> None:
    """The page (and the bots) propose the new place's key before the first send: a join
    whose answer was lost, sent again, resumes the place it made."""
    key = "p" * 20 + "-proposed_key-0123456789"
    body = {"platform": "mturk", "worker_id": "A1LOST", "assignment_id": "A1", "new_key": key}
    first = client.post("/api/join", json=body)
    assert first.status_code == 201
    assert first.json()["resume_key"] == key  # the proposed one, not another
    again = client.post("/api/join", json=body)  # as if the first answer never came
    assert again.status_code == 201, again.text
    assert again.json()["resumed"] is True
    assert again.json()["participant"] == first.json()["participant"]
    # a proposal is no key to anyone else's place
    other = client.post("/api/join", json={**body, "worker_id": "A1OTHER"})
    assert other.status_code == 201
    assert other.json()["participant"] != first.json()["participant"]
    assert _join(client, worker="A1OTHER", assignment="A1", keys=[key]).status_code == 201
    bad = client.post("/api/join", json={**body, "new_key": "short"})
    assert bad.status_code == 422
    assert "new_key must be 20 to 64 characters" in bad.json()["detail"]
