"""``assistlab rehearse`` (docs/rehearse.md).

The slow test is the issue's "must show": the real command, as a subprocess, on a study
with the ``learned`` condition and ``[training]``: 40 stubborn bots make the learned
fights fall from the first round to the last, and the cost estimate's arithmetic is
redone here from the documented rules (not by calling server/requester/cost.py). The
fast tests check the wall-time and cost assembly on made-up figures and the command's
refusals.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path
from typing import Any

import pytest

from server.bots.config import BotResult
from server.bots.local import ROOT
from server.cli import main
from server.requester import rehearse as rh
from server.requester import rehearse_options, rehearse_report
from server.requester.rehearse import rehearsal_study
from server.requester.rehearse_options import RehearsalOptions
from server.requester.rehearse_report import assemble, format_rehearsal, per_round, wall_time
from server.study.config import StudyConfig, load_study, parse_study

STUDY = """
id = "rehearse-test"
name = "A rehearsal"
maps = ["open"]
conditions = ["learned"]
trials_per_participant = 3
practice_trials = 1
horizon = 2
feature_memory = 2

[payment]
base_usd = 1.5
bonus_per_point_usd = 0.02
bonus_cap_usd = 1.0
reference_cost = 100.0

[mturk]
assignments = 12

[prolific]
fee_rate = 0.25

[training]
every_episodes = 10
min_steps = 100
"""

TINY = """
id = "rehearse-tiny"
name = "A tiny rehearsal"
maps = ["tiny"]
conditions = ["direct"]
trials_per_participant = 1
practice_trials = 0
"""


def _half_up(x: Decimal) -> int:
    return int(x.quantize(Decimal(1), rounding=ROUND_HALF_UP))


def _cents(usd: float) -> int:
    return _half_up(Decimal(str(usd)) * 100)


def _expected_cost(
    platform: str, base_usd: float, bonuses_usd: list[float], assignments: int, prolific: str
) -> dict[str, int]:
    """MTurk: 20% of each reward (40% on a HIT of 10+ assignments) and 20% of each bonus,
    at least a cent each; Prolific: its rate on every reward and bonus. Rounded half up
    to a cent per payment (docs/rehearse.md)."""
    n, base = len(bonuses_usd), _cents(base_usd)
    bonuses = [_cents(b) for b in bonuses_usd]
    if platform == "mturk":
        rate = Decimal("0.40") if assignments >= 10 else Decimal("0.20")
        reward_fee = n * max(1, _half_up(base * rate))
        bonus_fee = sum(max(1, _half_up(b * Decimal("0.20"))) for b in bonuses if b > 0)
    else:
        reward_fee = n * _half_up(base * Decimal(prolific))
        bonus_fee = sum(_half_up(b * Decimal(prolific)) for b in bonuses if b > 0)
    return {
        "participants": n,
        "base_total_cents": n * base,
        "bonus_total_cents": sum(bonuses),
        "reward_fee_cents": reward_fee,
        "bonus_fee_cents": bonus_fee,
        "fee_total_cents": reward_fee + bonus_fee,
        "total_cents": n * base + sum(bonuses) + reward_fee + bonus_fee,
    }


@pytest.mark.slow
def test_stubborn_bots_rehearse_the_learned_condition(tmp_path: Path) -> None:
    study_file = tmp_path / "study.toml"
    study_file.write_text(STUDY)
    out = tmp_path / "r.json"
    t0 = time.monotonic()
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "rehearse",
            "--study",
            str(study_file),
            "--participants",
            "40",
            "--population",
            "stubborn",
            "--json",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    seconds = time.monotonic() - t0
    assert run.returncode == 0, run.stdout + run.stderr
    report = json.loads(out.read_text())
    print(f"rehearsal of 40 stubborn bots: {seconds:.1f} s")

    # fights in learned fall from the first round to the last
    learned = report["conditions"]["learned"]
    rounds = [row["round"] for row in learned]
    assert rounds == sorted(rounds), learned
    assert len(rounds) >= 2, learned
    first, last = learned[0], learned[-1]
    assert first["round"] == 0
    assert first["fights_mean"] > 1.0, learned  # p_me's assistant switches; they undo it
    assert last["fights_mean"] < first["fights_mean"], learned
    assert last["user_cost_mean"] < first["user_cost_mean"], learned
    assert sum(row["episodes"] for row in learned) == 40 * 3  # every scored trial counted
    assert report["results"]["include_bots"] is True

    # the bonuses: the study's rule on each participant's scored cost
    people = report["per_participant"]
    assert len(people) == 40
    assert all(p["paid"] for p in people)
    bonuses = report["bonuses_usd"]
    assert bonuses == [p["bonus_usd"] for p in people]
    for p in people:
        saved = max(0.0, 100.0 - p["scored_cost"])
        assert p["bonus_usd"] == pytest.approx(round(min(1.0, saved * 0.02), 2))
    assert any(b > 0 for b in bonuses)

    # the cost, redone from the documented rules
    for platform in ("mturk", "prolific"):
        got = report["cost"][platform]
        want = _expected_cost(platform, 1.5, bonuses, 12, "0.25")
        assert {k: got[k] for k in want} == want, platform
        assert got["base_cents"] == 150
        assert got["total_usd"] == round(want["total_cents"] / 100, 2)
        assert f"${want['total_cents'] // 100}.{want['total_cents'] % 100:02d}" in run.stdout
    assert report["cost"]["mturk"]["fee_rate_reward"] == 0.40  # 12 assignments a HIT
    assert report["cost"]["mturk"]["fee_rate_bonus"] == 0.20

    # the wall time: ceil(N / concurrency) x (mean keys x s per key / 60 + overhead)
    wall = report["wall_time"]
    keys = [p["inputs"] for p in people]
    assert wall["inputs_mean"] == pytest.approx(sum(keys) / 40)
    per = sum(keys) / 40 * 0.6 / 60 + 3.0
    assert wall["minutes_per_participant"] == pytest.approx(per)
    assert wall["concurrency"] == 12
    assert wall["batches"] == 4
    assert wall["minutes"] == pytest.approx(4 * per)
    assert wall["hourly_pay_usd"] == pytest.approx((1.5 + sum(bonuses) / 40) / (per / 60))
    for text in ("expected wall time", "include_bots = true", "fee on rewards", "bots included"):
        assert text in run.stdout, text


# --- fast: the assembly on made-up figures --------------------------------------------


def _study(**update: Any) -> StudyConfig:
    base = parse_study(STUDY, source="test")
    return base.model_copy(update=update)


def _row(rnd: int, condition: str, fights: float, cost: float) -> dict[str, Any]:
    return {
        "round": rnd,
        "condition": condition,
        "episodes": 6,
        "participants": 2,
        "model_versions": [rnd],
        "user_cost_mean": cost,
        "user_cost_ci95": [cost - 1, cost + 1],
        "fights_mean": fights,
        "fights_ci95": [fights, fights],
        "inputs_mean": 12.0,
        "time_mean": 13.0,
        "success_rate": 1.0,
        "paired_vs_direct": None,
        "heldout_nll": None,
        "heldout_nll_active": None,
    }


def _results(rows: list[dict[str, Any]], accepted: int = 2) -> dict[str, Any]:
    versions = [
        {
            "version": v,
            "kind": "learned",
            "status": "accepted",
            "dagger_round": v,
            "created_at": None,
            "activated_at": None,
            "n_steps": 0,
            "n_episodes": 0,
            "train_nll": None,
            "heldout_nll": None,
            "heldout_nll_active": None,
            "reason": None,
        }
        for v in range(1, accepted + 1)
    ]
    return {
        "study": "rehearse-test",
        "generated_at": "2026-01-01T00:00:00Z",
        "include_bots": True,
        "design": "between",
        "rows": rows,
        "versions": versions,
    }


def _report(study: StudyConfig, people: list[dict[str, Any]], **kw: Any) -> dict[str, Any]:
    rows = kw.pop("rows", [_row(2, "learned", 0.1, 20.0), _row(0, "learned", 3.0, 30.0)])
    accepted = kw.pop("accepted", 2)
    options = RehearsalOptions(participants=len(people), population="stubborn", **kw)
    return assemble(
        study,
        options,
        results=_results(rows, accepted),
        people=people,
        bots={"episodes": 12, "steps": 150, "seconds": 1.5, "waves": 1},
        trainer={"runs": 2, "by_status": {"accepted": 2}, "waited_s": 0.5},
        database={"url": "sqlite (a temporary file)", "fresh": True, "kept": False},
        seconds=9.0,
    )


def _person(i: int, inputs: int, bonus: float, paid: bool = True) -> dict[str, Any]:
    return {
        "participant": f"p{i}",
        "status": "submitted" if paid else "abandoned",
        "paid": paid,
        "inputs": inputs,
        "scored_cost": 50.0,
        "bonus_usd": bonus,
    }


def test_wall_time_is_batches_times_the_time_of_one_participant() -> None:
    w = wall_time(
        [100, 140, 120],
        participants=20,
        concurrency=9,
        seconds_per_key=0.5,
        overhead_minutes=3.0,
        consent_minutes=4,
        base_usd=1.0,
        bonuses_usd=[0.2, 0.4, 0.0],
    )
    assert w["inputs_mean"] == 120
    assert w["minutes_per_participant"] == pytest.approx(120 * 0.5 / 60 + 3)  # 4.0
    assert w["batches"] == 3  # ceil(20 / 9)
    assert w["minutes"] == pytest.approx(12.0)
    assert w["over_consent_minutes"] is False  # 4.0 is not over 4
    assert w["hourly_pay_usd"] == pytest.approx(1.2 / (4 / 60))  # $18 an hour
    over = wall_time(
        [100],
        participants=1,
        concurrency=1,
        seconds_per_key=1.0,
        overhead_minutes=3.0,
        consent_minutes=4,
        base_usd=0.0,
        bonuses_usd=[],
    )
    assert over["over_consent_minutes"] is True
    assert over["hourly_pay_usd"] == 0


def test_the_report_counts_paid_participants_and_costs_both_platforms() -> None:
    study = _study(mturk=_study().mturk.model_copy(update={"assignments": 9}))
    people = [_person(0, 100, 0.25), _person(1, 140, 0.0), _person(2, 30, 0.9, paid=False)]
    report = _report(study, people, concurrency=1)
    assert report["bonuses_usd"] == [0.25, 0.0]  # the unpaid participant is not counted
    assert report["paid_participants"] == 2
    mturk, prolific = report["cost"]["mturk"], report["cost"]["prolific"]
    # MTurk, 9 assignments a HIT: 20% of $1.50 = 30 cents a reward; 20% of 25 = 5 cents
    assert mturk["base_total_cents"] == 300
    assert mturk["reward_fee_cents"] == 60
    assert mturk["bonus_total_cents"] == 25
    assert mturk["bonus_fee_cents"] == 5
    assert mturk["total_cents"] == 300 + 25 + 60 + 5
    # Prolific at 25%: 37.5 cents a reward rounds half up to 38; 6.25 to 6
    assert prolific["reward_fee_cents"] == 76
    assert prolific["bonus_fee_cents"] == 6
    assert prolific["total_cents"] == 300 + 25 + 76 + 6
    for platform in ("mturk", "prolific"):
        want = _expected_cost(platform, 1.5, [0.25, 0.0], 9, "0.25")
        assert {k: report["cost"][platform][k] for k in want} == want
    w = report["wall_time"]
    assert w["inputs_mean"] == 120
    assert w["concurrency"] == 1
    assert w["batches"] == 3
    assert w["concurrency_from"] == "--concurrency"
    json.dumps(report, allow_nan=False)  # valid JSON
    text = format_rehearsal(report)
    assert "$3.90" in text
    assert "$4.07" in text
    assert "ceil(3 / 1) = 3 batch(es)" in text
    assert "include_bots = true" in text


def test_conditions_hold_rows_per_round_ascending_and_every_condition() -> None:
    study = _study(conditions=["direct", "learned"])
    rows = [
        _row(1, "learned", 0.5, 21.0),
        _row(0, "direct", 0.0, 25.0),
        _row(0, "learned", 2.0, 30),
    ]
    out = per_round(_results(rows), study.conditions)
    assert list(out) == ["direct", "learned"]
    assert [r["round"] for r in out["learned"]] == [0, 1]
    assert set(out["learned"][0]) == set(rehearse_report.ROUND_FIELDS)
    assert per_round(_results([]), ["learned"]) == {"learned": []}


def test_notes_say_what_the_rehearsal_changed_and_what_went_wrong() -> None:
    disabled = _study(training=_study().training.model_copy(update={"enabled": False}))
    people = [_person(0, 2000, 0.0)]
    report = _report(disabled, people, rows=[_row(0, "learned", 3.0, 30.0)], accepted=0)
    notes = " ".join(report["notes"])
    assert "include_bots = true" in notes
    assert "enabled = false" in notes
    assert "round 0" in notes
    # 2000 keys x 0.6 s = 20 min + 3: over [consent] minutes (10)
    assert "over [consent] minutes" in notes
    assert report["wall_time"]["over_consent_minutes"] is True
    assert "EXCEEDED" in format_rehearsal(report)
    idle = _report(_study(), people, rows=[_row(0, "learned", 3.0, 30.0)], accepted=0)
    assert "accepted no learned version" in " ".join(idle["notes"])
    assert "spend_cap_usd is unset" in " ".join(idle["notes"])


def test_a_total_over_the_spend_cap_is_flagged() -> None:
    people = [_person(i, 40, 1.0) for i in range(10)]  # MTurk: 10 x (1.50 + 0.30 + 1.20)
    study = _study()
    tight = study.model_copy(
        update={"payment": study.payment.model_copy(update={"spend_cap_usd": 29.99})}
    )
    notes = " ".join(_report(tight, people)["notes"])
    assert "mturk's estimated total $" in notes
    assert "over [payment] spend_cap_usd ($29.99)" in notes
    roomy = study.model_copy(
        update={"payment": study.payment.model_copy(update={"spend_cap_usd": 1000.0})}
    )
    assert "spend_cap" not in " ".join(_report(roomy, people)["notes"])


def test_the_rehearsal_copy_trains_on_bots_and_keeps_relative_maps(tmp_path: Path) -> None:
    folder = tmp_path / "studies"
    (folder / "maps").mkdir(parents=True)
    (folder / "maps" / "mine.txt").write_text((ROOT / "server/engine/mapdata/tiny.txt").read_text())
    (folder / "study.toml").write_text(TINY.replace('["tiny"]', '["maps/mine.txt"]'))
    study = load_study(folder / "study.toml")
    copy = rehearsal_study(study)
    assert copy.training.include_bots is True
    assert study.training.include_bots is False
    # the copy is written elsewhere: its map path still names the map file
    again = parse_study(copy.to_toml(), source="copy", base_dir=tmp_path / "elsewhere")
    assert again == copy
    assert Path(again.maps[0]) == (folder / "maps" / "mine.txt").resolve()


# --- fast: the command's refusals ----------------------------------------------------


def _cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    try:
        code = main(["rehearse", *args])
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_a_bad_study_file_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('id = "x"\nconditions = ["magic"]\n')
    code, _, err = _cli(
        capsys, "--study", str(bad), "--participants", "2", "--population", "stubborn"
    )
    assert code == 2
    assert "bad.toml" in err
    assert "magic" in err
    assert "Traceback" not in err
    code, _, err = _cli(
        capsys, "--study", str(tmp_path / "none.toml"), "--participants", "2", "--population", "x"
    )
    assert code == 2
    assert "cannot read the study file" in err


def test_bad_options_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    study = tmp_path / "study.toml"
    study.write_text(TINY)
    base = ["--study", str(study), "--participants", "2"]
    code, _, err = _cli(capsys, *base, "--population", "stubborn", "--json", "/nonexistent/r.json")
    assert code == 2
    assert "--json" in err
    assert "does not exist" in err
    code, _, err = _cli(capsys, *base, "--population", "no-such-population")
    assert code == 2
    assert "no-such-population" in err
    kept = tmp_path / "kept.db"
    kept.write_text("")
    code, _, err = _cli(capsys, *base, "--population", "stubborn", "--keep-database", str(kept))
    assert code == 2
    assert "exists" in err
    code, _, err = _cli(
        capsys,
        *base,
        "--population",
        "stubborn",
        "--keep-database",
        str(tmp_path / "new.db"),
        "--database-url",
        "sqlite:///x.db",
    )
    assert code == 2
    assert "one of them" in err
    code, _, err = _cli(capsys, *base, "--population", "stubborn", "--seconds-per-key", "0")
    assert code == 2
    assert "--seconds-per-key" in err


def _hold_study(url: str, study: StudyConfig) -> None:
    """Put one participant of ``study`` in the (migrated) database at ``url``."""
    from server.db import make_engine, session_factory
    from server.study.models.study import Participant, Study

    engine = make_engine(url)
    try:
        with session_factory(engine).begin() as s:
            s.add(Study(id=study.id, name=study.name, config=study.model_dump(mode="json")))
            s.flush()
            s.add(Participant(study_id=study.id, platform="bot", worker_id="W", assignment_id="A"))
    finally:
        engine.dispose()


def test_a_database_that_holds_the_study_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.db import upgrade

    study_file = tmp_path / "study.toml"
    study_file.write_text(TINY)
    url = f"sqlite:///{tmp_path / 'used.db'}"
    upgrade(url)
    _hold_study(url, load_study(study_file))
    args = ["--study", str(study_file), "--participants", "2", "--population", "stubborn"]
    code, out, err = _cli(capsys, *args, "--database-url", url)
    assert code == 2
    assert out == ""
    assert "already holds study 'rehearse-tiny': 1 participant(s)" in err


@pytest.mark.postgres
def test_postgres_empty_is_migrated_and_one_with_the_study_refused(
    postgres_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.db import current_revision, head_revision

    study_file = tmp_path / "study.toml"
    study_file.write_text(TINY)
    study = load_study(study_file)
    assert rh.prepare_database(postgres_url, study.id) == "migrated (it had no tables)"
    assert current_revision(postgres_url) == head_revision()
    assert rh.prepare_database(postgres_url, study.id) == "empty for this study"
    _hold_study(postgres_url, study)
    args = ["--study", str(study_file), "--participants", "2", "--population", "stubborn"]
    code, _, err = _cli(capsys, *args, "--database-url", postgres_url)
    assert code == 2
    assert "already holds study 'rehearse-tiny': 1 participant(s)" in err
    assert "Traceback" not in err


def test_a_server_that_does_not_start_shows_its_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from server.bots.local import ServerProcess

    def fail(self: ServerProcess) -> str:
        raise RuntimeError("serve exited:\nthe last words of the log")

    monkeypatch.setattr(ServerProcess, "start", fail)
    study_file = tmp_path / "study.toml"
    study_file.write_text(TINY)
    code, out, err = _cli(
        capsys, "--study", str(study_file), "--participants", "2", "--population", "stubborn"
    )
    assert code == 1
    assert out == ""
    assert "the server did not start" in err
    assert "the last words of the log" in err
    assert "Traceback" not in err


def test_bots_that_fail_end_the_run_with_their_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from server.bots.local import ServerProcess

    monkeypatch.setattr(ServerProcess, "start", lambda self: "http://127.0.0.1:9")
    monkeypatch.setattr(ServerProcess, "stop", lambda self: None)

    def wave(config: Any, indices: range, at_once: int, deadline: float) -> list[BotResult]:
        return [BotResult(f"bot-x-{i}", errors=["play: the socket closed"]) for i in indices]

    monkeypatch.setattr(rh, "_play_wave", wave)
    study_file = tmp_path / "study.toml"
    study_file.write_text(TINY)
    code, out, err = _cli(
        capsys, "--study", str(study_file), "--participants", "2", "--population", "stubborn"
    )
    assert code == 1
    assert out == ""
    assert "the bots failed: 2 of the wave's 2" in err
    assert "the socket closed" in err


def test_options_default_to_the_documented_values() -> None:
    assert math.isclose(rehearse_options.DEFAULT_SECONDS_PER_KEY, 0.6)
    assert rehearse_options.DEFAULT_OVERHEAD_MINUTES == 3.0
    assert rehearse_options.DEFAULT_BOTS_AT_ONCE == 6
    docs = (ROOT / "docs" / "rehearse.md").read_text()
    assert "| `--seconds-per-key S` | `0.6` |" in docs
    assert "| `--overhead-minutes M` | `3` |" in docs
