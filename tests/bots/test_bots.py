"""Headless bots against a real `assistlab serve` (issue 3, item 8): real HTTP, real
websockets, the whole flow on the protocol of docs/protocol.md; nothing lost, also with
dropped connections, and every acknowledged key in the database once."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import pytest
import sqlalchemy as sa

from server.bots import check_loopback, run_bots
from server.bots.local import free_port, local_server
from server.db import readonly_session
from server.engine.screen import PageTiming
from server.engine.timing import TimingModel
from server.study.models.study import Episode, Keydown, Participant, Step

ROOT = Path(__file__).resolve().parent.parent.parent
STUDY = """
id = "bots-test"
name = "bots test"
maps = ["open"]
conditions = ["timeopt", "prior"]
trials_per_participant = 2
practice_trials = 1
"""


class Served(NamedTuple):
    url: str
    database_url: str


def _serve(tmp: Path, *, fast: bool, join_rate_limit: str | None = None) -> Iterator[Served]:
    (tmp / "study.toml").write_text(STUDY)
    settings = {}
    if join_rate_limit is not None:  # local_server turns the limit off unless told
        settings["ASSISTLAB_JOIN_RATE_LIMIT"] = join_rate_limit
    if fast:  # no floor between keys, and a frame budget no bot reaches
        settings["ASSISTLAB_MIN_KEY_INTERVAL_MS"] = "0"
        settings["ASSISTLAB_MAX_FRAMES_PER_SECOND"] = "100000"
    database_url = f"sqlite:///{tmp / 'bots.db'}"
    log = tmp / "server.log"
    with local_server(tmp / "study.toml", database_url, log, settings=settings) as url:
        yield Served(url, database_url)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """A server that lets bots press as fast as they like."""
    yield from _serve(tmp_path_factory.mktemp("bots"), fast=True)


@pytest.fixture(scope="module")
def server(served: Served) -> str:
    return served.url


@pytest.fixture(scope="module")
def default_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A server with the default settings (keys at least 30 ms apart, 50 frames/s)."""
    for s in _serve(tmp_path_factory.mktemp("bots-default"), fast=False):
        yield s.url


def _stored(database_url: str, run_id: str) -> dict[str, Any]:
    """The step rows of one run's bots: how many, and how many (episode, seq) twice."""
    query = (
        sa.select(Step.episode_id, Step.seq)
        .join(Episode, Episode.id == Step.episode_id)
        .join(Participant, Participant.id == Episode.participant_id)
        .where(Participant.worker_id.like(f"bot-{run_id}-%"))
    )
    with readonly_session(database_url) as session:
        rows = session.execute(query).all()
    return {"rows": len(rows), "twice": len(rows) - len(set(rows))}


def test_twenty_bots_play_the_whole_flow_and_lose_nothing(served: Served) -> None:
    s = run_bots(served.url, n=20, population="boltzmann", concurrency=10, timeout_s=60)
    assert s["errors"] == 0, s["error_samples"]
    assert s["participants"] == 20
    assert s["previews_refused"] == 20
    assert s["completed"] == 20
    assert s["episodes"] == 60  # 1 practice + 2 trials each
    assert s["lost_steps"] == 0
    assert s["acked_mismatch"] == 0
    assert s["steps"] == s["keys_sent"] > 0  # no drops: every key acknowledged
    assert s["resent"] == 0
    assert s["rtt_samples"] == s["keys_sent"]
    assert 0 < s["rtt_ms_p50"] <= s["rtt_ms_p99"]
    assert (s["too_fast"], s["rate_limited"], s["write_failed"]) == (0, 0, 0)
    for name in ("participants", "completed", "episodes", "steps", "lost_steps", "errors"):
        assert isinstance(s[name], int)
    assert _stored(served.database_url, s["run_id"]) == {"rows": s["steps"], "twice": 0}
    # nothing to ride out: no retry, no reconnect; every key frame a first send
    assert (s["reconnects"], s["http_retries"], s["close_codes"]) == (0, 0, {})
    assert s["key_frames"] == s["keys_sent"] == s["acked_keys"]
    for bot in s["per_bot"]:
        assert bot["participant"]
        assert bot["completed"]
        assert len(bot["episodes"]) == 3
        for seqs in bot["episodes"].values():
            assert seqs["sent"] == seqs["acked"] == list(range(len(seqs["sent"])))


def test_bots_in_time_log_their_keydowns_and_the_last_steps_display(served: Served) -> None:
    """A bot in time keeps the page's input log (docs/bots.md, "In time"): one keydown
    per key, numbered as its key frame's ``press``, with the same press time and
    ``seen``; and each trial's last step's display, stored on the episode."""
    page = PageTiming(fast_ms=8.0, slow_ms=16.0, rotate_ms=8.0, switch_ms=12.0)
    quick = TimingModel(key_ms=15.0, decide_ms=20.0, reaction_ms=30.0, rtt_ms=20.0, page=page)
    s = run_bots(
        served.url, n=2, population="boltzmann", concurrency=2, timing=quick, timeout_s=120, seed=4
    )
    assert s["ok"], s["error_samples"]
    assert s["keydowns"] == s["keydowns_logged"] == s["keys_sent"] == s["steps"] > 0
    assert s["shown_logged"] == s["episodes"] == 6
    with readonly_session(served.database_url) as session:
        episodes = session.scalars(
            sa.select(Episode)
            .join(Participant, Participant.id == Episode.participant_id)
            .where(Participant.worker_id.like(f"bot-{s['run_id']}-%"))
        ).all()
        assert len(episodes) == 6
        outcomes: set[str] = set()
        for ep in episodes:
            steps = session.scalars(
                sa.select(Step).where(Step.episode_id == ep.id).order_by(Step.seq)
            ).all()
            downs = session.scalars(
                sa.select(Keydown).where(Keydown.episode_id == ep.id).order_by(Keydown.n)
            ).all()
            assert [d.n for d in downs] == [st.press for st in steps] == list(range(len(steps)))
            assert [(d.key, d.client_time_ms, d.seen) for d in downs] == [
                (st.key, st.client_time_ms, st.seen) for st in steps
            ]
            outcomes |= {f"{d.outcome}/{d.reason}" for d in downs}
            # the last step finished drawing after its key was pressed, and its key's
            # round trip is at least the link's
            assert ep.final_shown_ms is not None
            assert ep.final_shown_ms > steps[-1].client_time_ms
            assert ep.final_rtt_ms is not None
            assert ep.final_rtt_ms >= quick.rtt_ms
    assert outcomes <= {"sent/None", "queued/moving"}
    assert "queued/moving" in outcomes  # keys pressed while a step was on its way wait


def test_dropped_connections_lose_nothing(served: Served) -> None:
    s = run_bots(served.url, n=5, population="stubborn", concurrency=5, drop_every=7, seed=1)
    assert s["errors"] == 0, s["error_samples"]
    assert s["completed"] == 5
    assert s["episodes"] == 15
    assert s["lost_steps"] == 0
    assert s["acked_mismatch"] == 0
    assert s["drops"] > 0
    # each drop closed the socket right after a key, before any answer: that key (at
    # least) was not acknowledged yet; the state after the next hello says which are
    # stored (its acked), and the rest were re-sent
    assert s["in_flight_at_drop"] >= s["drops"]
    assert s["connections"] == 5 + s["drops"]
    assert s["steps"] == s["keys_sent"]  # every key sent was stored, and acknowledged
    assert _stored(served.database_url, s["run_id"]) == {"rows": s["steps"], "twice": 0}


def test_a_plug_in_population_on_the_bot_platform(server: str) -> None:
    s = run_bots(
        server,
        n=2,
        population="server.engine.users:AdaptiveUser",
        user_params={"beta": 4.0},
        think_ms=5,
        platform="bot",
    )
    assert s["errors"] == 0, s["error_samples"]
    assert s["completed"] == 2
    assert s["lost_steps"] == 0


def test_bots_slow_down_when_the_server_says_too_fast(default_server: str) -> None:
    s = run_bots(default_server, n=3, population="boltzmann", concurrency=3, drop_every=5)
    assert s["errors"] == 0, s["error_samples"]
    assert s["completed"] == 3
    assert s["lost_steps"] == 0
    assert s["too_fast"] > 0  # refused, then re-sent more slowly: never counted as an error


def test_bots_wait_for_the_join_limit_and_all_complete(tmp_path: Path) -> None:
    """3 joins per 2 s from one address: the 4th to 6th bots are answered 429 with a
    Retry-After, wait it and join; their previews are not counted by the limit."""
    for served in _serve(tmp_path, fast=True, join_rate_limit="3/2second"):
        s = run_bots(served.url, n=6, population="stubborn", concurrency=6, seed=2)
    assert s["ok"] is True, s["failures"]
    assert (s["completed"], s["errors"], s["previews_refused"]) == (6, 0, 6)
    assert s["failures"] == {}
    assert s["throttled"] >= 3  # the 4th, 5th and 6th joins at least once each
    assert 0 < s["throttled_s"] < 6 * 10
    assert s["http_retries"] >= s["throttled"]


def test_the_command_exits_1_and_names_why_when_bots_are_refused_for_good(
    tmp_path: Path,
) -> None:
    """2 joins an hour: the others are told to come back in about an hour, past the wait
    a bot allows, so they end at once with the step and status, and the command fails."""
    for served in _serve(tmp_path, fast=True, join_rate_limit="2/hour"):
        out = subprocess.run(
            [sys.executable, "-m", "server.cli", "bots", "--url", served.url, "--n", "4"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    assert out.returncode == 1, out.stdout + out.stderr
    s = json.loads(out.stdout)
    assert (s["ok"], s["bots"], s["completed"], s["errors"]) == (False, 4, 2, 2)
    assert s["failures"] == {"join: HTTP 429, retries exhausted": 2}
    assert s["seconds"] < 60  # nobody slept for the hour
    refused = [b for b in s["per_bot"] if not b["completed"]]
    assert all("Retry-After" in b["errors"][0] for b in refused)


@pytest.mark.parametrize(
    "url",
    [
        "http://10.0.0.1:8000",
        "http://192.168.1.5",
        "https://example.com",
        "http://0.0.0.0:8000",
        "http://[fe80::1]:8000",
        "ftp://127.0.0.1",
        "http://localhost.example.com",
    ],
)
def test_only_loopback_servers_are_allowed(url: str) -> None:
    with pytest.raises(ValueError, match="machine|http"):
        run_bots(url, n=1, population="boltzmann")


@pytest.mark.parametrize(
    "url", ["http://127.0.0.1:8000", "http://127.1.2.3", "http://localhost:9", "http://[::1]:80/"]
)
def test_loopback_urls_pass_the_guard(url: str) -> None:
    assert check_loopback(url) == url.rstrip("/")


def test_bad_population_or_parameters_fail_before_any_traffic() -> None:
    with pytest.raises(ValueError, match="unknown population"):
        run_bots("http://127.0.0.1:9", n=1, population="nobody")
    with pytest.raises(ValueError, match="beta"):
        run_bots("http://127.0.0.1:9", n=1, population="boltzmann", user_params={"beta": -1})
    with pytest.raises(ValueError, match="concurrency"):
        run_bots("http://127.0.0.1:9", n=1, population="boltzmann", concurrency=0)


def test_an_unreachable_server_is_an_error_not_a_hang() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    s = run_bots(url, n=2, population="boltzmann", timeout_s=10, outage_s=1, backoff_max_s=0.2)
    assert s["completed"] == 0
    assert s["errors"] == 2
    assert all("outage_s 1" in e and "ConnectError" in e for e in s["error_samples"])
    assert s["participants"] == 0
    assert s["http_retries"] >= 2 * 3  # /healthz, retried for a second each
    assert s["seconds"] < 5


@pytest.mark.postgres
def test_two_app_processes_on_postgres_lose_nothing_across_reconnects(
    tmp_path: Path, postgres_url: str
) -> None:
    """``assistlab serve --workers 2``: the kernel hands each new connection to either
    process, so a reconnect after a drop often lands on the other one, which rebuilds
    the episode from the database (and claims the participant there)."""
    (tmp_path / "study.toml").write_text(STUDY)
    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_WORKERS": "2"}
    log = tmp_path / "server.log"
    with local_server(tmp_path / "study.toml", postgres_url, log, settings=settings) as url:
        s = run_bots(url, n=8, population="stubborn", concurrency=8, drop_every=5, seed=4)
    assert s["errors"] == 0, s["error_samples"]
    assert (s["completed"], s["episodes"], s["lost_steps"]) == (8, 24, 0)
    assert s["drops"] > 0
    text = log.read_text()
    assert text.count("Started server process") == 2  # two app processes served
    assert "Traceback" not in text
