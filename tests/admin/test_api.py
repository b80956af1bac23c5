"""The admin API on rows the game wrote (keys played through the websocket), on SQLite
and PostgreSQL: shapes, filters, pagination, 404s and 422s, pseudonyms, the replay."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient

from server.admin.export import NEVER_EXPORTED_COLUMNS
from server.admin.pseudonym import pseudonymise
from server.engine.features import DEFAULT_FEATURES
from server.study.models.base import Base, utcnow
from server.study.models.study import (
    PARTICIPANT_STATUSES,
    Episode,
    Keydown,
    Participant,
    Step,
    Study,
)
from server.study.models.training import ModelVersion, TrainerRun
from server.study.repository import Repository

from .conftest import SECRET, STUDY_ID, Game, join

T0 = datetime(2024, 3, 1, 12, 0, tzinfo=UTC)  # the participants' created_at: T0, +1, +2 min


@dataclass
class Played:
    """W1 played the practice round and trial 1, and two keys of trial 2; W2 (Prolific)
    opened the game and pressed nothing; W3 consented only. Another study has one
    participant with one episode, which this study's API must never show."""

    w1: str
    w2: str
    w3: str
    practice: str  # W1's episodes
    trial1: str
    trial2: str
    w2_episode: str
    game: Game
    other_participant: str
    other_episode: str


@pytest.fixture
def played(app: FastAPI, client: TestClient) -> Played:
    w1, t1 = join(client, "W1")
    w2, t2 = join(client, "W2", platform="prolific")
    w3, _ = join(client, "W3")
    with Game(client, app, t1) as game:
        practice = game.finish_trial()
        game.event("resize", {"width": 800, "height": 600}, 1234.0)
        trial1 = game.finish_trial()
        trial2 = game.episode
        game.key("up")
        game.key("left")
    with Game(client, app, t2) as other:
        w2_episode = other.episode
    with app.state.runtime.db.sessions.begin() as s:
        for minutes, pid in enumerate((w1, w2, w3)):
            when = T0 + timedelta(minutes=minutes)
            s.execute(sa.update(Participant).where(Participant.id == pid).values(created_at=when))
        s.add(Study(id="other", name="other", config={}))
        s.flush()
        stranger = Participant(
            study_id="other", platform="mturk", worker_id="W9", assignment_id="A9"
        )
        s.add(stranger)
        s.flush()
        foreign = Episode(
            participant_id=stranger.id,
            study_id="other",
            trial_index=0,
            condition="direct",
            map_name="tiny",
            map_digest="x",
            goal=0,
        )
        s.add(foreign)
        s.add(TrainerRun(study_id="other", trigger="manual", status="requested"))
        Repository(s).upsert_survey_answers(w1, {"difficulty": "3", "comments": "fine"})
        s.flush()
        other_participant, other_episode = stranger.id, foreign.id
    return Played(
        w1, w2, w3, practice, trial1, trial2, w2_episode, game, other_participant, other_episode
    )


def _columns(table: str) -> set[str]:
    """The table's columns the admin API shows: every one but those never exported
    either (``episode.press_base`` and ``press_page``: server state)."""
    hidden = set(NEVER_EXPORTED_COLUMNS.get(table, {}))
    return {c.name for c in Base.metadata.tables[table].columns} - hidden


def _get(client: TestClient, url: str, headers: dict[str, str], status: int = 200) -> Any:
    r = client.get(url, headers=headers)
    assert r.status_code == status, (url, r.status_code, r.text)
    return r.json()


def _set_step_times(app: FastAPI, when: datetime, episode_started: datetime) -> None:
    with app.state.runtime.db.sessions.begin() as s:
        s.execute(sa.update(Step).values(received_at=when))
        s.execute(
            sa.update(Episode)
            .where(Episode.study_id == STUDY_ID)
            .values(started_at=episode_started)
        )


# --- summary -------------------------------------------------------------------------


def test_summary_counts_what_is_being_played(
    app: FastAPI,
    client: TestClient,
    played: Played,
    read_headers: dict[str, str],
    write_headers: dict[str, str],
) -> None:
    with app.state.runtime.db.sessions() as s:
        n_keys = s.scalar(sa.select(sa.func.count()).select_from(Step))
    now = utcnow()
    _set_step_times(app, now - timedelta(seconds=5), now - timedelta(seconds=20))
    body = _get(client, "/admin/api/summary", read_headers)
    assert body["study"] == STUDY_ID
    assert abs(datetime.fromisoformat(body["now"]) - utcnow()) < timedelta(seconds=30)
    assert body["keys_per_s"] == pytest.approx(n_keys / 10)
    by_participant = {p["participant"]: p for p in body["playing"]}
    assert set(by_participant) == {played.w1, played.w2}
    w1 = by_participant[played.w1]
    assert w1 == {
        "participant": played.w1,
        "condition": "timeopt",
        "episode": played.trial2,
        "trial": 2,
        "trials": 3,
        "practice": False,
        "map": "tiny",
        "n_steps": 2,
        "last_key_at": w1["last_key_at"],
    }
    assert datetime.fromisoformat(w1["last_key_at"]) == now - timedelta(seconds=5)
    w2 = by_participant[played.w2]
    assert (w2["episode"], w2["practice"], w2["n_steps"], w2["last_key_at"]) == (
        played.w2_episode,
        True,
        0,
        None,
    )
    assert body["participants_by_status"] == {
        status: {"started": 2, "consented": 1}.get(status, 0) for status in PARTICIPANT_STATUSES
    }
    assert body["episodes"] == {"running": 2, "ended": 2}
    assert body["active_versions"] == {"prior": 0, "learned": None}
    assert body["last_run"] is None  # the other study's run is not this study's

    # Keys 30 s ago: no longer in keys_per_s; W1 still plays (a key within 60 s), W2,
    # whose episode started 2 minutes ago without a key, no longer does.
    _set_step_times(app, now - timedelta(seconds=30), now - timedelta(minutes=2))
    body = _get(client, "/admin/api/summary", read_headers)
    assert body["keys_per_s"] == 0
    assert [p["participant"] for p in body["playing"]] == [played.w1]
    _set_step_times(app, now - timedelta(seconds=90), now - timedelta(minutes=2))
    assert _get(client, "/admin/api/summary", read_headers)["playing"] == []

    run = client.post("/admin/api/train", headers=write_headers).json()
    last = _get(client, "/admin/api/summary", read_headers)["last_run"]
    assert (last["id"], last["status"], last["trigger"]) == (run["run"], "requested", "manual")
    assert set(last) == _columns("trainer_run")


# --- participants --------------------------------------------------------------------


def test_participants_are_listed_newest_first_with_pseudonyms(
    app: FastAPI, client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    body = _get(client, "/admin/api/participants", read_headers)
    assert body["total"] == 3
    assert (body["limit"], body["offset"]) == (100, 0)
    items = body["items"]
    assert [p["id"] for p in items] == [played.w3, played.w2, played.w1]
    # W2 joined on Prolific, whose ids are stored lower-case (docs/participants.md)
    for p, worker in zip(items, ("W3", "w2", "W1"), strict=True):
        assert p["worker_pseudonym"] == pseudonymise(SECRET, STUDY_ID, worker)
        assert "worker_id" not in p  # read scope: never the raw id
        # no field holds the raw id (a substring test of the whole item was flaky: the
        # random 22-character participant id contains "W1".."W3" about 1% of the time)
        assert worker not in {str(v) for v in p.values()}
    w1 = items[2]
    assert set(w1) == {
        "id", "platform", "worker_pseudonym", "condition", "status", "created_at",
        "consented_at", "started_at", "completed_at", "submitted_at", "episodes",
        "user_cost", "rtt_median_ms", "rtt_p95_ms", "typed_ahead_share",
    }  # fmt: skip
    # the page of these keys said nothing of its screen: unknown, not zero
    assert (w1["rtt_median_ms"], w1["rtt_p95_ms"], w1["typed_ahead_share"]) == (None, None, None)
    with app.state.runtime.db.sessions() as s:
        trial1 = s.get(Episode, played.trial1)
        assert trial1 is not None
        cost = trial1.user_cost
    assert cost > 0
    assert (w1["platform"], w1["status"], w1["condition"]) == ("mturk", "started", "timeopt")
    assert datetime.fromisoformat(w1["created_at"]) == T0
    assert w1["started_at"] is not None
    assert w1["completed_at"] is None
    # three episodes; the cost of the scored, ended one only (not the practice round)
    assert (w1["episodes"], w1["user_cost"]) == (3, pytest.approx(cost))
    assert (items[1]["platform"], items[1]["episodes"], items[1]["user_cost"]) == (
        "prolific",
        1,
        0.0,
    )
    assert (items[0]["status"], items[0]["episodes"], items[0]["started_at"]) == (
        "consented",
        0,
        None,
    )


def test_write_scope_sees_raw_worker_ids(
    client: TestClient, played: Played, write_headers: dict[str, str]
) -> None:
    items = _get(client, "/admin/api/participants", write_headers)["items"]
    assert [p["worker_id"] for p in items] == ["W3", "w2", "W1"]  # Prolific's lower-case
    detail = _get(client, f"/admin/api/participants/{played.w1}", write_headers)
    assert (detail["worker_id"], detail["assignment_id"]) == ("W1", "A-W1")


@pytest.mark.parametrize(
    ("query", "expected"),
    [
        ("status=started", {"w1", "w2"}),
        ("status=consented", {"w3"}),
        ("status=", {"w1", "w2", "w3"}),  # an empty filter is no filter
        ("platform=prolific", {"w2"}),
        ("condition=timeopt", {"w1", "w2", "w3"}),
        ("condition=direct", set()),
        ("created_since=2024-03-01T12:00:30Z", {"w2", "w3"}),
        ("created_since=2024-03-01T12:01:00Z", {"w2", "w3"}),  # inclusive
        ("created_until=2024-03-01T12:01:00Z", {"w1"}),  # exclusive
        ("created_since=2024-03-01T12:00:30&created_until=2024-03-01T12:01:30", {"w2"}),
        ("created_since=2024-03-01T13:00:30%2B01:00", {"w2", "w3"}),  # an offset
        ("status=started&platform=mturk", {"w1"}),
    ],
)
def test_participant_filters(
    client: TestClient,
    played: Played,
    read_headers: dict[str, str],
    query: str,
    expected: set[str],
) -> None:
    body = _get(client, f"/admin/api/participants?{query}", read_headers)
    names = {getattr(played, n): n for n in ("w1", "w2", "w3")}
    assert {names[p["id"]] for p in body["items"]} == expected
    assert body["total"] == len(expected)


def test_participant_pages(
    client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    first = _get(client, "/admin/api/participants?limit=2", read_headers)
    rest = _get(client, "/admin/api/participants?limit=2&offset=2", read_headers)
    past = _get(client, "/admin/api/participants?offset=10", read_headers)
    assert (first["total"], rest["total"], past["total"]) == (3, 3, 3)
    assert [p["id"] for p in first["items"] + rest["items"]] == [played.w3, played.w2, played.w1]
    assert past["items"] == []
    assert _get(client, "/admin/api/participants?limit=1000", read_headers)["total"] == 3


def test_one_participant_with_episodes_survey_and_events(
    client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    body = _get(client, f"/admin/api/participants/{played.w1}", read_headers)
    assert body["id"] == played.w1
    assert body["worker_pseudonym"] == pseudonymise(SECRET, STUDY_ID, "W1")
    assert "worker_id" not in body
    assert "assignment_id" not in body
    assert [e["id"] for e in body["episodes"]] == [played.practice, played.trial1, played.trial2]
    assert [e["outcome"] for e in body["episodes"]] == ["reached", "reached", "running"]
    assert set(body["episodes"][0]) == _columns("episode")
    assert body["survey"] == {"difficulty": "3", "comments": "fine"}
    resize = [e for e in body["events"] if e["kind"] == "resize"]
    assert len(resize) == 1
    assert resize[0]["payload"] == {"width": 800, "height": 600}
    assert resize[0]["client_time_ms"] == 1234.0
    assert resize[0]["episode_id"] == played.trial1  # sent while trial 1 was shown
    assert "disconnect" in {e["kind"] for e in body["events"]}
    assert set(resize[0]) == {"id", "episode_id", "kind", "payload", "client_time_ms", "created_at"}
    assert body["user_cost"] > 0


def test_unknown_and_foreign_participants_are_404(
    client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    for pid in ("no-such-id", played.other_participant):
        body = _get(client, f"/admin/api/participants/{pid}", read_headers, status=404)
        assert body["detail"] == f"no participant {pid!r} in study {STUDY_ID!r}"


# --- bad input -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "needle"),
    [
        ("/admin/api/participants?status=playing", "status must be one of allocated, consented"),
        ("/admin/api/participants?platform=ebay", "platform must be one of mturk, prolific"),
        ("/admin/api/participants?limit=0", "limit"),
        ("/admin/api/participants?limit=1001", "limit"),
        ("/admin/api/participants?limit=ten", "limit"),
        ("/admin/api/participants?offset=-1", "offset"),
        ("/admin/api/participants?created_since=yesterday", "created_since"),
        (
            "/admin/api/participants?created_since=2024-02-01T00:00Z&created_until=2024-01-01T00:00Z",
            "created_since (2024-02-01T00:00:00+00:00) must be before created_until",
        ),
        ("/admin/api/episodes?outcome=won", "outcome must be one of running, reached"),
        ("/admin/api/episodes?condition=magic", "condition must be one of direct, timeopt"),
        ("/admin/api/episodes?model_version=-1", "model_version"),
        ("/admin/api/episodes?practice=maybe", "practice"),
        ("/admin/api/episodes?limit=5000", "limit"),
        ("/admin/api/trainer/runs?status=done", "status must be one of requested, running"),
        ("/admin/api/trainer/runs?limit=0", "limit"),
    ],
)
def test_bad_filters_are_422_and_say_what_is_valid(
    client: TestClient, read_headers: dict[str, str], url: str, needle: str
) -> None:
    detail = _get(client, url, read_headers, status=422)["detail"]
    if isinstance(detail, str):  # our own checks: one sentence
        assert needle in detail
        assert "got" in detail or "before" in detail
    else:  # a parameter of the wrong type or range: FastAPI's list, naming it
        assert any(needle in e["loc"] and e["msg"] for e in detail), detail


# --- episodes and the replay ---------------------------------------------------------


@pytest.mark.parametrize(
    ("query", "expected"),
    [
        ("", {"practice", "trial1", "trial2", "w2_episode"}),
        ("participant={w1}", {"practice", "trial1", "trial2"}),
        ("practice=true", {"practice", "w2_episode"}),
        ("practice=false", {"trial1", "trial2"}),
        ("outcome=running", {"trial2", "w2_episode"}),
        ("outcome=reached&practice=false", {"trial1"}),
        ("condition=direct", {"practice", "w2_episode"}),
        ("condition=timeopt&participant={w1}", {"trial1", "trial2"}),
        ("model_version=0", {"practice", "trial1", "trial2", "w2_episode"}),
        ("model_version=1", set()),
        ("participant={other_participant}", set()),  # another study's
    ],
)
def test_episode_filters(
    client: TestClient,
    played: Played,
    read_headers: dict[str, str],
    query: str,
    expected: set[str],
) -> None:
    url = "/admin/api/episodes?" + query.format(**vars(played))
    body = _get(client, url, read_headers)
    names = {getattr(played, n): n for n in ("practice", "trial1", "trial2", "w2_episode")}
    assert {names[e["id"]] for e in body["items"]} == expected
    assert body["total"] == len(expected)
    for item in body["items"]:
        assert set(item) == _columns("episode")


def test_episode_pages_are_newest_first(
    client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    ids = [e["id"] for e in _get(client, "/admin/api/episodes", read_headers)["items"]]
    assert ids[-1] == played.practice
    assert ids.index(played.trial2) < ids.index(played.trial1)
    paged = [
        _get(client, f"/admin/api/episodes?limit=1&offset={i}", read_headers)["items"][0]["id"]
        for i in range(4)
    ]
    assert paged == ids


def _decode(state: int, width: int) -> list[Any]:
    """docs/data.md: state = (y * width + x) * 2 + mode."""
    cell, mode = divmod(state, 2)
    return [cell % width, cell // width, "HV"[mode]]


def test_the_replay_decodes_every_step_as_the_game_showed_it(
    app: FastAPI, client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    body = _get(client, f"/admin/api/episodes/{played.trial1}", read_headers)
    grid = app.state.runtime.engines.grids["tiny"]
    assert body["map"] == {
        "name": "tiny",
        "rows": grid.to_text().splitlines(),
        "width": 4,
        "height": 3,
        "goals": [[3, 0], [3, 2]],
        "start": [0, 0, "H"],
        "changed": False,
    }
    assert (body["id"], body["outcome"], body["condition"]) == (played.trial1, "reached", "timeopt")
    assert set(body) == _columns("episode") | {"map", "steps"}
    frames = played.game.steps[played.trial1]
    steps = body["steps"]
    assert len(steps) == len(frames) == body["n_steps"] > 0
    assert [s["key"] for s in steps] == played.game.sent[played.trial1]
    raw = _get(client, f"/admin/api/episodes/{played.trial1}/steps", read_headers)["items"]
    position = [0, 0, "H"]
    for step, frame, row in zip(steps, frames, raw, strict=True):
        assert step["before"] == position  # each step starts where the last one ended
        assert step["after"] == [frame["x"], frame["y"], frame["mode"]]
        assert (step["effect"], step["action"]) == (frame["effect"], frame["action"])
        assert step["after_input"] == _decode(row["state_input"], 4)
        assert step["belief"] == row["belief"]
        assert sum(step["belief"]) == pytest.approx(1.0)
        assert (step["seq"], step["t"], step["cost"]) == (row["seq"], row["t"], row["cost"])
        position = step["after"]
    assert position[:2] in ([3, 0], [3, 2])  # it ended on a goal
    # timeopt compares keep and switch on every key but the one that reached the goal
    assert [s["q_keep"] is not None for s in steps] == [True] * (len(steps) - 1) + [False]


def test_the_replay_and_the_participants_say_what_was_on_the_screen(
    app: FastAPI, client: TestClient, read_headers: dict[str, str]
) -> None:
    """The replay's steps carry their stored display facts and the derived ones (typed
    ahead, time since the display, the step's own display and round trip); the
    participants list their round trips' median and 95th percentile and the share of keys
    typed ahead."""
    pid, secret = join(client, "W7")
    t0 = 1.7e12
    with Game(client, app, secret) as game:
        episode = game.episode
        game.key("right", client_ms=t0, seen=-1, shown_ms=t0 - 500, queued=0)
        # typed ahead of step 0's result: pressed 80 ms before it was drawn
        game.key("right", client_ms=t0 + 100, seen=-1, shown_ms=t0 + 180, rtt_ms=150, queued=1)
        game.key("left", client_ms=t0 + 400, seen=1, shown_ms=t0 + 350, rtt_ms=250, queued=0)
        game.key("left")  # an older page: nothing said
    body = _get(client, f"/admin/api/episodes/{episode}", read_headers)
    facts = [
        (
            s["seen"],
            s["queued"],
            s["typed_ahead"],
            s["since_shown_ms"],
            s["shown_ms"],
            s["rtt_ms"],
        )
        for s in body["steps"]
    ]
    assert facts == [
        (-1, 0, False, 500.0, t0 + 180, 150.0),
        (-1, 1, True, -80.0, t0 + 350, 250.0),
        (1, 0, False, 50.0, None, None),  # the next key said nothing
        (None, None, None, None, None, None),  # the running episode's last step: unknown
    ]
    assert [s["prev_rtt_ms"] for s in body["steps"]] == [None, 150.0, 250.0, None]
    assert (body["final_shown_ms"], body["final_rtt_ms"]) == (None, None)
    items = _get(client, "/admin/api/participants", read_headers)["items"]
    mine = next(p for p in items if p["id"] == pid)
    assert mine["rtt_median_ms"] == pytest.approx(200.0)
    assert mine["rtt_p95_ms"] == pytest.approx(245.0)  # linear between 150 and 250
    assert mine["typed_ahead_share"] == pytest.approx(1 / 2)  # of keys 1 and 2
    detail = _get(client, f"/admin/api/participants/{pid}", read_headers)
    assert detail["rtt_median_ms"] == pytest.approx(200.0)
    assert detail["episodes"][0]["final_rtt_ms"] is None


def test_raw_steps_are_the_stored_rows(
    app: FastAPI, client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    items = _get(client, f"/admin/api/episodes/{played.trial2}/steps", read_headers)["items"]
    with app.state.runtime.db.sessions() as s:
        rows = Repository(s).list_steps(played.trial2)
    assert len(items) == len(rows) == 2
    for item, row in zip(items, rows, strict=True):
        assert set(item) == _columns("step")
        for name in _columns("step") - {"received_at"}:
            assert item[name] == getattr(row, name), name
        assert datetime.fromisoformat(item["received_at"]) == row.received_at
    assert [item["key"] for item in items] == [2, 0]  # up, left


def test_an_episode_s_input_log_is_listed_as_stored(
    app: FastAPI, client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    with app.state.runtime.db.sessions() as s:
        for n, (outcome, reason) in enumerate([("sent", None), ("ignored", "queue_full")]):
            s.add(
                Keydown(
                    episode_id=played.trial2,
                    n=n,
                    key=2,
                    repeat=False,
                    outcome=outcome,
                    reason=reason,
                )
            )
        s.commit()
    items = _get(client, f"/admin/api/episodes/{played.trial2}/keydowns", read_headers)["items"]
    assert [(i["n"], i["outcome"], i["reason"]) for i in items] == [
        (0, "sent", None),
        (1, "ignored", "queue_full"),
    ]
    assert set(items[0]) == _columns("keydown")
    missing = client.get("/admin/api/episodes/nope/keydowns", headers=read_headers)
    assert missing.status_code == 404


def test_an_episode_on_a_map_the_study_lost_replays_without_positions(
    app: FastAPI, client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    with app.state.runtime.db.sessions.begin() as s:
        gone = Episode(
            participant_id=played.w3,
            study_id=STUDY_ID,
            trial_index=0,
            condition="direct",
            map_name="a-map-since-removed",
            map_digest="0" * 64,
            goal=0,
            model_version=0,
        )
        s.add(gone)
        s.flush()
        values = dict(t=0, state_before=0, key=4, effect=3, state_input=1, action=0)
        s.add(Step(episode_id=gone.id, seq=0, **values, state_after=1, belief=[1.0], cost=1.0,
                   time=1.0, decision_us=5.0))  # fmt: skip
        s.flush()
        gone_id = gone.id
    body = _get(client, f"/admin/api/episodes/{gone_id}", read_headers)
    assert body["map"] is None
    (step,) = body["steps"]
    assert (step["key"], step["effect"], step["action"]) == ("rotate", "rotated", "keep")
    assert step["before"] is None
    assert step["after"] is None


def test_unknown_and_foreign_episodes_are_404(
    client: TestClient, played: Played, read_headers: dict[str, str]
) -> None:
    for eid in ("no-such-episode", played.other_episode):
        for url in (f"/admin/api/episodes/{eid}", f"/admin/api/episodes/{eid}/steps"):
            body = _get(client, url, read_headers, status=404)
            assert body["detail"] == f"no episode {eid!r} in study {STUDY_ID!r}"


# --- models and the trainer ----------------------------------------------------------


def test_models_list_every_version_and_the_active_ones(
    app: FastAPI, client: TestClient, read_headers: dict[str, str]
) -> None:
    body = _get(client, "/admin/api/models", read_headers)
    assert body["active"] == {"prior": 0, "learned": None}
    (v0,) = body["items"]
    assert set(v0) == _columns("model_version") | {"theta_by_feature"}
    assert (v0["version"], v0["kind"], v0["status"], v0["lambda_reg"]) == (
        0,
        "prior",
        "accepted",
        0,
    )
    assert v0["theta_by_feature"] == dict.fromkeys(DEFAULT_FEATURES, 0.0)
    theta = [0.5 * (k + 1) for k in range(len(DEFAULT_FEATURES))]
    with app.state.runtime.db.sessions.begin() as s:
        for version, status in ((1, "accepted"), (2, "rejected")):
            s.add(
                ModelVersion(
                    study_id=STUDY_ID,
                    version=version,
                    kind="learned",
                    status=status,
                    features=list(DEFAULT_FEATURES),
                    memory=2,
                    theta=theta,
                    lambda_=0.1,
                    prior={"beta": 1.0, "w_time": 1.0, "w_input": 0.0},
                    n_steps=50,
                    reason=f"{status} by the test",
                )
            )
    body = _get(client, "/admin/api/models", read_headers)
    assert body["active"] == {"prior": 0, "learned": 1}  # the rejected 2 never serves
    assert [(m["version"], m["status"]) for m in body["items"]] == [
        (0, "accepted"),
        (1, "accepted"),
        (2, "rejected"),
    ]
    v1 = body["items"][1]
    assert v1["theta_by_feature"] == dict(zip(DEFAULT_FEATURES, theta, strict=True))
    assert (v1["lambda_reg"], v1["reason"]) == (0.1, "accepted by the test")


def test_train_requests_one_run_and_runs_list_it(
    app: FastAPI,
    client: TestClient,
    played: Played,
    read_headers: dict[str, str],
    write_headers: dict[str, str],
) -> None:
    first = client.post("/admin/api/train", headers=write_headers)
    again = client.post("/admin/api/train", headers=write_headers)
    assert first.status_code == again.status_code == 202
    assert first.json() == again.json()
    body = first.json()
    assert (body["status"], body["requested_by"]) == ("requested", "token:writer")
    with app.state.runtime.db.sessions() as s:
        runs = s.scalars(sa.select(TrainerRun).where(TrainerRun.study_id == STUDY_ID)).all()
    assert [r.id for r in runs] == [body["run"]]
    items = _get(client, "/admin/api/trainer/runs", read_headers)["items"]
    assert [r["id"] for r in items] == [body["run"]]  # not the other study's run
    assert set(items[0]) == _columns("trainer_run")
    assert items[0]["requested_by"] == "token:writer"
    assert len(_get(client, "/admin/api/trainer/runs?status=requested", read_headers)["items"]) == 1
    assert _get(client, "/admin/api/trainer/runs?status=failed", read_headers)["items"] == []
    with app.state.runtime.db.sessions.begin() as s:
        s.execute(sa.update(TrainerRun).values(status="failed", reason="test"))
    newer = client.post("/admin/api/train", headers=write_headers).json()
    assert newer["run"] != body["run"]  # the first no longer waits: a new request
    items = _get(client, "/admin/api/trainer/runs?limit=1", read_headers)["items"]
    assert [r["id"] for r in items] == [newer["run"]]  # newest first


def test_every_route_of_the_admin_api_is_documented() -> None:
    from fastapi.routing import APIRoute

    from server.admin.api import router

    text = (Path(__file__).resolve().parents[2] / "docs" / "api.md").read_text()
    routes = [r for r in router.routes if isinstance(r, APIRoute)]
    assert len(routes) >= 9
    for route in routes:
        for method in route.methods:
            assert f"### `{method} {route.path}" in text, (method, route.path)
