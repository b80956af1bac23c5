"""Bots in time on the predicting page (docs/bots.md, "In time"): against a study with
``planned_steps = true`` they send keys as pressed (at most ``in_flight`` unanswered) and
draw a key the plan covers at once; nothing is lost, every key is stored once, the stored
steps are those the plans said, and the keys carry the display facts a page knows when
it sends them."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import pytest
import sqlalchemy as sa

from server.bots import run_bots
from server.bots.local import local_server
from server.db import readonly_session
from server.engine.screen import PageTiming
from server.engine.timing import TimingModel
from server.engine.world import SWITCH
from server.study.models.study import Episode, Keydown, Participant, Step

ROOT = Path(__file__).resolve().parent.parent.parent
STUDY = """
id = "bots-predict-test"
name = "bots predict test"
maps = ["maze"]
conditions = ["timeopt"]
trials_per_participant = 2
practice_trials = 1
typed_ahead = "apply"

[training]
unseen = "response"
"""
PLANNED = STUDY.replace('typed_ahead = "apply"', 'typed_ahead = "apply"\nplanned_steps = true')
# a quick worker on a quick page, 40 ms away: keys come faster than their steps
PAGE = PageTiming(
    fast_ms=8.0, slow_ms=16.0, rotate_ms=8.0, switch_ms=12.0, predict=True, catch_up=True
)
QUICK = TimingModel(key_ms=15.0, decide_ms=20.0, reaction_ms=30.0, rtt_ms=40.0, page=PAGE)


class Served(NamedTuple):
    url: str
    database_url: str


def _serve(tmp: Path, study: str, *, fast: bool = True) -> Iterator[Served]:
    (tmp / "study.toml").write_text(study)
    settings = {}
    if fast:  # no floor between keys, and a frame budget no bot reaches
        settings["ASSISTLAB_MIN_KEY_INTERVAL_MS"] = "0"
        settings["ASSISTLAB_MAX_FRAMES_PER_SECOND"] = "100000"
    database_url = f"sqlite:///{tmp / 'bots.db'}"
    log = tmp / "server.log"
    with local_server(tmp / "study.toml", database_url, log, settings=settings) as url:
        yield Served(url, database_url)


@pytest.fixture(scope="module")
def planned(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    yield from _serve(tmp_path_factory.mktemp("bots-planned"), PLANNED)


def test_predicting_bots_pipeline_their_keys_and_store_what_the_plans_said(
    planned: Served,
) -> None:
    s = run_bots(
        planned.url, n=3, population="boltzmann", concurrency=3, timing=QUICK, timeout_s=120, seed=7
    )
    assert s["ok"], s["error_samples"]
    assert (s["completed"], s["episodes"], s["lost_steps"], s["acked_mismatch"]) == (3, 9, 0, 0)
    assert s["steps"] == s["keys_sent"] == s["acked_keys"] > 0
    assert s["keydowns"] == s["keydowns_logged"] == s["keys_sent"]
    assert s["shown_logged"] == s["episodes"]
    assert s["predicted"] > 0
    predicted = {
        (ep, int(seq)): tuple(v)
        for bot in s["per_bot"]
        for ep, steps in bot["predicted"].items()
        for seq, v in steps.items()
    }
    assert len(predicted) == s["predicted"]
    with readonly_session(planned.database_url) as session:
        episodes = session.scalars(
            sa.select(Episode)
            .join(Participant, Participant.id == Episode.participant_id)
            .where(Participant.worker_id.like(f"bot-{s['run_id']}-%"))
        ).all()
        assert len(episodes) == 9
        assert all(ep.planned_steps for ep in episodes)
        rows: list[Step] = []
        outcomes: set[str] = set()
        for ep in episodes:
            steps = session.scalars(
                sa.select(Step).where(Step.episode_id == ep.id).order_by(Step.seq)
            ).all()
            downs = session.scalars(
                sa.select(Keydown).where(Keydown.episode_id == ep.id).order_by(Keydown.n)
            ).all()
            # every key once, numbered in order, with its keydown
            assert [st.seq for st in steps] == list(range(len(steps)))
            assert [d.n for d in downs] == [st.press for st in steps] == list(range(len(steps)))
            assert [(d.key, d.client_time_ms, d.seen) for d in downs] == [
                (st.key, st.client_time_ms, st.seen) for st in steps
            ]
            outcomes |= {f"{d.outcome}/{d.reason}" for d in downs}
            assert ep.final_shown_ms is not None
            rows.extend(steps)
        stored = {(st.episode_id, st.seq): (st.action, st.state_after) for st in rows}
    # each step drawn from a plan is the step the server stored
    assert {k: stored[k] for k in predicted} == predicted
    assert any(action == SWITCH for action, _ in predicted.values())
    # the display facts: always the press, what was seen and the queue behind it
    assert all(st.client_time_ms is not None and st.seen is not None for st in rows)
    assert all(st.queued is not None for st in rows)
    assert all(st.seen <= st.seq - 1 for st in rows)  # type: ignore[operator]
    # pipelined: keys pressed before the step before them had been drawn, and sent
    # before the step before them came back (no round trip known then)
    assert any(st.seen < st.seq - 1 for st in rows)  # type: ignore[operator]
    later = [st for st in rows if st.seq > 0]
    assert any(st.prev_rtt_ms is None for st in later)
    assert any(st.prev_rtt_ms is not None for st in later)
    # shown_ms only where step seq - 1 had finished drawing when the key went out
    assert any(st.prev_shown_ms is None for st in later)
    for st in rows:
        if st.prev_shown_ms is not None and st.seq > 0:
            assert st.prev_rtt_ms is None or st.prev_rtt_ms >= QUICK.rtt_ms
    assert all(st.prev_shown_ms is not None for st in rows if st.seq == 0)
    assert outcomes <= {"sent/None", "queued/moving"}
    assert "sent/None" in outcomes


def test_predicting_bots_slow_down_and_send_again_in_order(tmp_path: Path) -> None:
    """The default server refuses keys closer than 30 ms (``too_fast``), and the keys
    after a refused one in flight as out of order: the bot slows down and sends them
    again in order; every key is stored once, none lost."""
    for served in _serve(tmp_path, PLANNED, fast=False):
        s = run_bots(served.url, n=2, population="boltzmann", concurrency=2, timing=QUICK, seed=7)
        rows = _rows(served.database_url, s["run_id"])
    assert s["ok"], s["error_samples"]
    assert s["too_fast"] > 0
    assert s["key_frames"] > s["keys_sent"]
    assert s["steps"] == s["keys_sent"] == s["acked_keys"] == rows
    assert s["lost_steps"] == s["acked_mismatch"] == 0


def _rows(database_url: str, run_id: str) -> int:
    """The run's step rows, checked to be one per (episode, seq)."""
    query = (
        sa.select(Step.episode_id, Step.seq)
        .join(Episode, Episode.id == Step.episode_id)
        .join(Participant, Participant.id == Episode.participant_id)
        .where(Participant.worker_id.like(f"bot-{run_id}-%"))
    )
    with readonly_session(database_url) as session:
        got = session.execute(query).all()
    assert len(got) == len(set(got))
    return len(got)


def test_predicting_bots_refuse_a_study_without_planned_steps(tmp_path: Path) -> None:
    """``assistlab bots --predict`` (no longer refused by the command) against a study
    whose episodes carry no plans: every bot stops at its first trial, saying why."""
    for served in _serve(tmp_path, STUDY):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "server.cli",
                "bots",
                "--url",
                served.url,
                "--n",
                "2",
                "--predict",
                "--catch-up",
                "--rtt-ms",
                "20",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    assert out.returncode == 1, out.stdout + out.stderr
    s = json.loads(out.stdout)
    assert (s["ok"], s["completed"], s["keys_sent"]) == (False, 0, 0)
    assert s["failures"] == {"play: --predict needs planned_steps = true": 2}
    assert all("planned_steps = true" in e for e in s["error_samples"])
