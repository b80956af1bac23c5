"""The live study's results on a hand-built database with known numbers: which episodes
count, the round each falls in, means, t intervals and the within-subject pairing."""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from scipy import stats
from sqlalchemy.orm import Session

from server.admin.results import format_results, study_results
from server.admin.timing import participant_timing
from server.admin.tokens import create_token
from server.app import create_app
from server.cli import main
from server.config import Settings
from server.study.config import StudyConfig, demo_study
from server.study.models.study import Episode, Participant, Step
from server.study.models.training import ModelVersion
from server.training.hotswap import ActiveModels

T0 = datetime(2025, 3, 1, 12, 0, tzinfo=UTC)
T1 = T0 + timedelta(hours=1)  # v1 (learned, round 1) activated
T2 = T0 + timedelta(hours=2)  # v3 (learned, round 2) activated


@pytest.fixture
def study() -> StudyConfig:
    return demo_study().model_copy(
        update={
            "id": "results-test",
            "maps": ["open"],
            "conditions": ["direct", "learned"],
            "design": "within",
            "trials_per_participant": 2,
        }
    )


def _ci(values: list[float]) -> list[float]:
    """95% t interval, computed here independently of the code under test."""
    n = len(values)
    m = sum(values) / n
    sd = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1))
    half = stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)
    return [m - half, m + half]


def _version(study_id: str, version: int, **kw: Any) -> ModelVersion:
    base: dict[str, Any] = {
        "study_id": study_id,
        "version": version,
        "kind": "learned",
        "features": ["a"],
        "memory": 2,
        "theta": [0.5],
        "lambda_": 0.01,
        "prior": {"beta": 1.0, "w_time": 1.0, "w_input": 0.0},
        "n_steps": 100 * version,
        "n_episodes": 10 * version,
        "created_at": T0,
    }
    base.update(kw)
    return ModelVersion(**base)


class Builder:
    def __init__(self, session: Session, study: StudyConfig) -> None:
        self.session, self.study = session, study
        self.n = 0

    def participant(self, name: str, platform: str = "mturk") -> str:
        p = Participant(
            id=f"p-{name}",
            study_id=self.study.id,
            platform=platform,
            worker_id=f"W-{name}",
            assignment_id=f"A-{name}",
            status="completed",
        )
        self.session.add(p)
        self.session.flush()
        return p.id

    def episode(
        self,
        pid: str,
        trial: int,
        condition: str,
        cost: float,
        *,
        at: datetime,
        attempt: int = 0,
        outcome: str = "reached",
        practice: bool = False,
        fights: int = 0,
        inputs: int = 10,
        time: float = 12.0,
        version: int | None = None,
    ) -> None:
        self.n += 1
        self.session.add(
            Episode(
                id=f"e{self.n}",
                participant_id=pid,
                study_id=self.study.id,
                trial_index=trial,
                attempt=attempt,
                practice=practice,
                condition=condition,
                map_name="open",
                map_digest="d" * 64,
                goal=0,
                model_version=version,
                started_at=at,
                ended_at=at + timedelta(minutes=1),
                outcome=outcome,
                n_steps=inputs,
                user_cost=cost,
                total_time=time,
                n_inputs=inputs,
                n_fights=fights,
            )
        )


@pytest.fixture
def built(session: Session, study: StudyConfig) -> Session:
    """Three participants, a bot and four versions; the numbers the tests expect."""
    sid = study.id
    session.add_all(
        [
            _version(
                sid,
                1,
                status="accepted",
                dagger_round=1,
                activated_at=T1,
                heldout_nll=1.25,
                heldout_nll_active=1.5,
                train_nll=1.2,
                reason="better",
            ),
            _version(sid, 2, status="rejected", reason="worse", heldout_nll=2.0),
            _version(
                sid,
                3,
                status="accepted",
                dagger_round=2,
                activated_at=T2,
                heldout_nll=1.0,
                heldout_nll_active=1.25,
            ),
            # a prior refit after the rounds began: it does not start a round
            _version(sid, 4, kind="prior", status="accepted", dagger_round=0, activated_at=T1),
        ]
    )
    session.flush()
    b = Builder(session, study)
    a, c, d = b.participant("a"), b.participant("c"), b.participant("d")
    bot = b.participant("bot", platform="bot")
    early = T0 + timedelta(minutes=10)  # round 0
    mid = T1 + timedelta(minutes=10)  # round 1
    # practice rounds never count
    for pid in (a, c, d):
        b.episode(pid, 0, "direct", 999.0, at=early, practice=True)
    # round 0: a and c play both conditions (within), d only direct
    b.episode(a, 1, "direct", 30.0, at=early, fights=0)
    b.episode(a, 2, "learned", 24.0, at=early, fights=2, version=0)
    b.episode(c, 1, "direct", 40.0, at=early, outcome="step_limit", inputs=20, time=30.0)
    # c's learned trial: attempt 0 restarted (left out), attempt 1 counts
    b.episode(c, 2, "learned", 500.0, at=early, attempt=0, outcome="restarted", version=0)
    b.episode(c, 2, "learned", 38.0, at=early, attempt=1, fights=1, version=0)
    b.episode(d, 1, "direct", 50.0, at=early)
    # d's learned trial: the latest attempt is still running, so the trial does not count
    b.episode(d, 2, "learned", 7.0, at=early, attempt=0, outcome="restarted", version=0)
    b.episode(d, 2, "learned", 8.0, at=early, attempt=1, outcome="running", version=0)
    # round 1: started at or after v1's activation (exactly at T1 counts)
    b.episode(a, 3, "learned", 20.0, at=T1, version=1)
    b.episode(c, 3, "learned", 22.0, at=mid, version=1)
    b.episode(a, 4, "direct", 31.0, at=mid)
    # abandoned and excluded attempts never count
    b.episode(c, 4, "direct", 60.0, at=mid, outcome="abandoned")
    b.episode(d, 3, "direct", 70.0, at=mid, outcome="excluded")
    # round 2
    b.episode(d, 4, "learned", 15.0, at=T2 + timedelta(seconds=1), version=3)
    # the bot: round 0, both conditions
    b.episode(bot, 1, "direct", 100.0, at=early)
    b.episode(bot, 2, "learned", 90.0, at=early, version=0)
    session.commit()
    return session


def _rows(results: dict[str, Any]) -> dict[tuple[int, str], dict[str, Any]]:
    return {(r["round"], r["condition"]): r for r in results["rows"]}


def test_rounds_means_intervals_and_pairing(built: Session, study: StudyConfig) -> None:
    res = study_results(built, study)
    assert res["study"] == study.id
    assert res["design"] == "within"
    assert res["include_bots"] is False
    rows = _rows(res)
    assert list(rows) == [
        (0, "direct"),
        (0, "learned"),
        (1, "direct"),
        (1, "learned"),
        (2, "learned"),
    ]

    r = rows[(0, "direct")]
    assert (r["episodes"], r["participants"], r["model_versions"]) == (3, 3, [])
    assert r["user_cost_mean"] == pytest.approx(40.0)
    assert r["user_cost_ci95"] == pytest.approx(_ci([30.0, 40.0, 50.0]))
    assert r["success_rate"] == pytest.approx(2 / 3)  # c's step_limit
    assert r["inputs_mean"] == pytest.approx((10 + 20 + 10) / 3)
    assert r["time_mean"] == pytest.approx((12 + 30 + 12) / 3)
    assert r["heldout_nll"] is None  # only learned rows carry the version's NLL
    assert r["paired_vs_direct"]["mean"] == 0.0
    assert r["paired_vs_direct"]["pairs"] == 3

    r = rows[(0, "learned")]
    assert (r["episodes"], r["participants"], r["model_versions"]) == (2, 2, [0])
    assert r["user_cost_mean"] == pytest.approx(31.0)  # a 24, c's attempt 1 38
    assert r["fights_mean"] == pytest.approx(1.5)
    assert r["fights_ci95"] == pytest.approx(_ci([2.0, 1.0]))
    # pairs: a 24 - 30 = -6, c 38 - 40 = -2 (d has no learned trial that counts)
    paired = r["paired_vs_direct"]
    assert paired["pairs"] == 2
    assert paired["mean"] == pytest.approx(-4.0)
    assert paired["ci95"] == pytest.approx(_ci([-6.0, -2.0]))
    assert (r["heldout_nll"], r["heldout_nll_active"]) == (None, None)  # no version starts 0

    r = rows[(1, "learned")]
    assert (r["episodes"], r["model_versions"]) == (2, [1])
    assert r["user_cost_mean"] == pytest.approx(21.0)
    assert (r["heldout_nll"], r["heldout_nll_active"]) == (1.25, 1.5)  # v1 starts round 1
    assert r["paired_vs_direct"] == {
        "mean": pytest.approx(20.0 - 31.0),
        "ci95": [-11.0, -11.0],
        "pairs": 1,
    }

    r = rows[(1, "direct")]
    assert (r["episodes"], r["user_cost_mean"]) == (1, 31.0)
    assert r["user_cost_ci95"] == [31.0, 31.0]  # one episode: no interval

    r = rows[(2, "learned")]
    assert (r["episodes"], r["model_versions"], r["heldout_nll"]) == (1, [3], 1.0)
    assert r["paired_vs_direct"] == {"mean": None, "ci95": None, "pairs": 0}

    versions = res["versions"]
    assert [v["version"] for v in versions] == [0, 1, 2, 3, 4]
    assert versions[2]["status"] == "rejected"
    assert versions[2]["reason"] == "worse"
    assert versions[1]["activated_at"] == T1.isoformat().replace("+00:00", "Z")  # as the API
    assert versions[1]["train_nll"] == 1.2
    json.dumps(res, allow_nan=False)


def test_bots_count_only_when_asked(built: Session, study: StudyConfig) -> None:
    rows = _rows(study_results(built, study, include_bots=True))
    assert rows[(0, "direct")]["episodes"] == 4
    assert rows[(0, "direct")]["user_cost_mean"] == pytest.approx(55.0)
    assert rows[(0, "learned")]["paired_vs_direct"]["pairs"] == 3
    assert rows[(0, "learned")]["paired_vs_direct"]["mean"] == pytest.approx((-6 - 2 - 10) / 3)


def test_between_design_has_no_pairing(built: Session, study: StudyConfig) -> None:
    between = study.model_copy(update={"design": "between", "trials_per_participant": 3})
    res = study_results(built, between)
    assert all(r["paired_vs_direct"] is None for r in res["rows"])
    assert res["design"] == "between"


def test_the_table_reads_like_simulates(built: Session, study: StudyConfig) -> None:
    text = format_results(study_results(built, study))
    lines = text.splitlines()
    assert lines[0].startswith(f"study {study.id} (within design); 9 scored episodes")
    header = lines[2]
    for col in ("condition", "round", "user cost", "95% CI", "vs direct (paired)", "heldout NLL"):
        assert col in header
    learned = [ln for ln in lines if ln.startswith("learned")]
    assert len(learned) == 3
    assert "31.00" in learned[0]
    assert "-4.00 [" in learned[0]
    assert "1.2500" in learned[1]
    assert lines[-1] == "round 2: learned 15.00"
    empty = format_results({**study_results(built, study), "rows": []})
    assert empty.endswith(
        "no scored episodes yet (participants of platform bot are left out: --include-bots "
        "counts them)\n"
    )
    with_bots = format_results({**study_results(built, study, include_bots=True), "rows": []})
    assert with_bots.endswith("no scored episodes yet\n")


def test_the_command_prints_the_table_and_writes_json(
    built: Session,
    study: StudyConfig,
    db_url: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    study_file = tmp_path / "study.toml"
    study_file.write_text(study.to_toml())
    out = tmp_path / "results.json"
    argv = ["results", "--database-url", db_url, "--study", str(study_file), "--json", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "round 2: learned 15.00" in printed
    data = json.loads(out.read_text())
    assert data == {**study_results(built, study), "generated_at": data["generated_at"]}
    built.rollback()  # the test's session begins IMMEDIATE on SQLite: let the command in
    assert main([*argv, "--include-bots"]) == 0
    assert json.loads(out.read_text())["include_bots"] is True


def test_the_command_refuses_a_missing_database_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "none.db"
    with pytest.raises(SystemExit) as exc:
        main(["results", "--database-url", f"sqlite:///{missing}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "no database file" in err[0]
    assert not missing.exists()


def _timed_steps(
    session: Session, episode_id: str, facts: list[tuple[int | None, float | None]]
) -> None:
    """Steps 0, 1, ... of ``episode_id`` with ``(seen, prev_rtt_ms)`` each."""
    for seq, (seen, rtt) in enumerate(facts):
        session.add(
            Step(
                episode_id=episode_id,
                seq=seq,
                t=seq,
                state_before=0,
                key=1,
                effect=0,
                state_input=0,
                action=0,
                state_after=0,
                belief=[1.0],
                cost=1.0,
                time=1.0,
                decision_us=1.0,
                seen=seen,
                prev_rtt_ms=rtt,
            )
        )


def _near_and_far(built: Session) -> None:
    """Round trips of a (near), d (far); c has none measured."""
    episodes = {
        (e.participant_id, e.trial_index, e.attempt): e for e in built.scalars(sa.select(Episode))
    }
    # a: near (round trips 100, 120, 140 and the last key's 90), one key typed ahead
    _timed_steps(built, episodes[("p-a", 1, 0)].id, [(-1, None), (0, 100.0), (0, 120.0)])
    _timed_steps(built, episodes[("p-a", 2, 0)].id, [(-1, None), (0, 140.0)])
    episodes[("p-a", 2, 0)].final_rtt_ms = 90.0
    # d: far (median 400); c: nothing measured (an old page), kept
    _timed_steps(built, episodes[("p-d", 1, 0)].id, [(None, None), (None, 390.0), (None, 410.0)])
    built.commit()


LEFT_OUT_300 = {
    "max_rtt_ms": 300,
    "participants": 1,
    "reason": "median round trip above 300 ms",
    "unmeasured_kept": 1,
}


def test_a_round_trip_limit_leaves_far_participants_out_and_says_how_many(
    built: Session,
    study: StudyConfig,
    db_url: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _near_and_far(built)
    timing = participant_timing(built, study.id)
    assert timing["p-a"].rtt_n == 4
    assert timing["p-a"].rtt_median_ms == pytest.approx(110.0)
    assert timing["p-a"].rtt_p95_ms == pytest.approx(float(np.percentile([90, 100, 120, 140], 95)))
    assert (timing["p-a"].keys_seen, timing["p-a"].typed_ahead) == (3, 1)  # seq 2 saw step 0
    assert timing["p-a"].typed_ahead_share == pytest.approx(1 / 3)
    assert timing["p-d"].rtt_median_ms == pytest.approx(400.0)
    assert timing["p-d"].typed_ahead_share is None
    assert "p-c" not in timing or timing["p-c"].rtt_median_ms is None

    res = study_results(built, study, max_rtt_ms=300)
    assert res["left_out"] == LEFT_OUT_300
    rows = _rows(res)
    assert rows[(0, "direct")]["episodes"] == 2  # a and c; d left out
    assert (2, "learned") not in rows  # d's only round-2 trial
    assert rows[(0, "learned")]["paired_vs_direct"]["pairs"] == 2
    assert study_results(built, study)["left_out"] is None
    assert _rows(study_results(built, study, max_rtt_ms=400))[(0, "direct")]["episodes"] == 3
    text = format_results(res)
    assert text.splitlines()[1] == (
        "left out 1 participant (--max-rtt-ms 300): median round trip above 300 ms; "
        "1 with no round trip measured were kept"
    )
    study_file = tmp_path / "study.toml"
    study_file.write_text(study.to_toml())
    built.rollback()
    argv = ["results", "--database-url", db_url, "--study", str(study_file)]
    assert main([*argv, "--max-rtt-ms", "300"]) == 0
    assert "left out 1 participant (--max-rtt-ms 300)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([*argv, "--max-rtt-ms", "-1"])
    assert "--max-rtt-ms must be a number > 0" in capsys.readouterr().err


def test_the_console_api_takes_the_round_trip_limit_and_refuses_a_bad_one(
    built: Session,
    study: StudyConfig,
    db_url: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``GET /admin/api/results?max_rtt_ms=R``: the rows and ``left_out`` of
    ``study_results(..., max_rtt_ms=R)``, as ``assistlab results --max-rtt-ms R --json``."""
    # the hand-built versions are rows for the table, not models the game could serve
    monkeypatch.setattr(ActiveModels, "_warm", lambda self, kind, mv: None)
    _near_and_far(built)
    study_file = tmp_path / "study.toml"
    study_file.write_text(study.to_toml())
    expected = study_results(built, study, max_rtt_ms=300)
    built.rollback()
    settings = Settings(
        env="test",
        database_url=db_url,
        study_file=study_file,
        secret_key="results-test-secret-" + "x" * 30,
        trainer="off",
    )
    app = create_app(settings)
    with TestClient(app) as client:
        with app.state.runtime.db.sessions.begin() as s:
            headers = {"Authorization": f"Bearer {create_token(s, 'reader', 'read')[1]}"}
        assert client.get("/admin/api/results?max_rtt_ms=300").status_code == 401
        got = client.get("/admin/api/results", params={"max_rtt_ms": "300"}, headers=headers)
        assert got.status_code == 200, got.text
        body = got.json()
        assert body["left_out"] == LEFT_OUT_300
        assert _rows(body) == _rows(expected)
        assert _rows(body)[(0, "direct")]["episodes"] == 2  # d left out
        whole = client.get("/admin/api/results", headers=headers).json()
        assert whole["left_out"] is None
        assert _rows(whole)[(0, "direct")]["episodes"] == 3
        assert (
            client.get("/admin/api/results", params={"max_rtt_ms": ""}, headers=headers).json()[
                "left_out"
            ]
            is None
        )  # empty: no limit, as an unset filter
        for bad in ("0", "-5", "abc", "inf", "nan", "1e999"):
            r = client.get("/admin/api/results", params={"max_rtt_ms": bad}, headers=headers)
            assert r.status_code == 422, (bad, r.text)
            assert r.json()["detail"] == (
                f"max_rtt_ms must be a number > 0 (milliseconds), got {bad!r}"
            )
