"""What the worker saw, over the socket (docs/protocol.md, "What was on the screen"): the
key frame's display facts are stored in the key's own step row, a keydown's ``seen`` in
the input log, and the last step's display (``inputs``' ``shown``) on its episode, on
SQLite and PostgreSQL; bad values are refused naming the field and the valid range."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.study.models.study import Episode, Keydown, Step
from server.study.protocol import MAX_QUEUED, FrameError, parse_client_frame
from tests.study.test_input_log import _keydown, _tiny_app
from tests.study.test_ws import _participant, _until

T0 = 1_734_393_600_000.0  # a Date.now() of the page


def _keys(state: dict[str, Any]) -> list[str]:
    """The tiny map's keys to the participant's goal."""
    return ["right"] * 3 + (["rotate", "down", "down"] if state["goal"] == 1 else [])


def test_display_facts_are_stored_with_their_key_and_the_last_step_with_its_episode(
    tmp_path: Path, db_url: str
) -> None:
    app = _tiny_app(tmp_path, db_url)
    with TestClient(app) as client, client.websocket_connect("/ws") as ws:
        token = _participant(app)
        ws.send_text(json.dumps({"type": "hello", "token": token}))
        state = _until(ws, "state")
        ep = state["episode"]
        keys = _keys(state)
        facts = []
        for seq, key in enumerate(keys):
            # key 0 saw only the start; the others alternate: pressed after the step
            # before was drawn, or typed ahead of it (seen two behind), with one waiting
            seen = -1 if seq == 0 else (seq - 1 if seq % 2 else seq - 2)
            fact = {
                "seen": seen,
                "shown_ms": T0 + 1000.0 * seq,
                "rtt_ms": None if seq == 0 else 100.0 + seq,
                "queued": seq % 2,
            }
            frame = {"type": "key", "episode": ep, "seq": seq, "key": key, "press": seq}
            frame["client_ms"] = T0 + 1000.0 * seq + (50.0 if seq % 2 else -30.0)
            ws.send_text(json.dumps(frame | {k: v for k, v in fact.items() if v is not None}))
            facts.append(fact)
            assert _until(ws, "step")["seq"] == seq
        nxt = _until(ws, "state")
        assert nxt["episode"] != ep
        last = len(keys) - 1
        log = [_keydown(key, "sent") | {"seen": facts[i]["seen"]} for i, key in enumerate(keys)] + [
            _keydown("left", "ignored", "trial_over")
        ]  # no seen: unknown
        # a `shown` naming a step that did not end the episode is not stored
        wrong = {"seq": last - 1, "client_ms": T0 + 9e3, "rtt_ms": 99.0}
        ws.send_text(
            json.dumps(
                {"type": "inputs", "episode": ep, "first": 0, "keys": log[:2], "shown": wrong}
            )
        )
        assert _until(ws, "logged")["last"] == 1
        with app.state.runtime.db.sessions() as s:
            row = s.get(Episode, ep)
            assert row is not None
            assert (row.final_shown_ms, row.final_rtt_ms) == (None, None)
        shown = {"seq": last, "client_ms": T0 + 7777.5, "rtt_ms": 151.25}
        ws.send_text(
            json.dumps(
                {"type": "inputs", "episode": ep, "first": 2, "keys": log[2:], "shown": shown}
            )
        )
        assert _until(ws, "logged")["last"] == len(log) - 1
        # sent again (a reload): the same values, stored once
        ws.send_text(
            json.dumps(
                {"type": "inputs", "episode": ep, "first": 2, "keys": log[2:], "shown": shown}
            )
        )
        assert _until(ws, "logged")["last"] == len(log) - 1
    with app.state.runtime.db.sessions() as s:
        steps = s.execute(
            sa.select(Step.seq, Step.seen, Step.prev_shown_ms, Step.prev_rtt_ms, Step.queued)
            .where(Step.episode_id == ep)
            .order_by(Step.seq)
        ).all()
        assert [tuple(r) for r in steps] == [
            (i, f["seen"], f["shown_ms"], f["rtt_ms"], f["queued"]) for i, f in enumerate(facts)
        ]
        seen = s.scalars(
            sa.select(Keydown.seen).where(Keydown.episode_id == ep).order_by(Keydown.n)
        )
        assert list(seen) == [f["seen"] for f in facts] + [None]
        row = s.get(Episode, ep)
        assert row is not None
        assert (row.final_shown_ms, row.final_rtt_ms) == (T0 + 7777.5, 151.25)
        # the next trial's keys said nothing: unknown, not zero
        other = s.get(Episode, nxt["episode"])
        assert other is not None
        assert (other.final_shown_ms, other.final_rtt_ms) == (None, None)


def test_a_display_no_key_carried_is_stored_late_on_the_next_key_only_where_it_said_none(
    tmp_path: Path, db_url: str
) -> None:
    """``inputs``' ``drawn`` (planned steps: the next key went before the step was drawn)
    fills ``prev_shown_late_ms`` and ``prev_rtt_late_ms`` of key ``seq + 1`` where that
    key said no ``shown_ms``, the first told kept; never its own ``prev_*`` columns, and
    nothing for a key not stored. The export's derived columns read it."""
    from server.admin.timing import derived_step_columns

    app = _tiny_app(tmp_path, db_url)
    with TestClient(app) as client, client.websocket_connect("/ws") as ws:
        ws.send_text(json.dumps({"type": "hello", "token": _participant(app)}))
        ep = _until(ws, "state")["episode"]
        for seq in range(3):  # key 1 said its shown_ms, key 2 went before step 1 was drawn
            frame = {"type": "key", "episode": ep, "seq": seq, "key": "right", "press": seq}
            frame |= {"client_ms": T0 + 100.0 * seq, "seen": seq - 1 if seq < 2 else 0}
            if seq == 1:
                frame |= {"shown_ms": T0 + 80.0, "rtt_ms": 140.0}
            ws.send_text(json.dumps(frame))
            assert _until(ws, "step")["seq"] == seq
        log = [_keydown("right", "sent") for _ in range(3)]
        drawn = [
            {"seq": 0, "client_ms": T0 + 999.0, "rtt_ms": 1.0},  # key 1 said it: ignored
            {"seq": 1, "client_ms": T0 + 260.5, "rtt_ms": 151.0},
            {"seq": 5, "client_ms": T0 + 999.0},  # no key 6: nothing
        ]
        ws.send_text(
            json.dumps({"type": "inputs", "episode": ep, "first": 0, "keys": log, "drawn": drawn})
        )
        assert _until(ws, "logged")["last"] == 2
        later = [{"seq": 1, "client_ms": T0 + 777.0, "rtt_ms": 2.0}]  # told again: first kept
        ws.send_text(
            json.dumps(
                {"type": "inputs", "episode": ep, "first": 2, "keys": log[2:], "drawn": later}
            )
        )
        assert _until(ws, "logged")["last"] == 2
    with app.state.runtime.db.sessions() as s:
        rows = s.execute(
            sa.select(
                Step.seq,
                Step.prev_shown_ms,
                Step.prev_rtt_ms,
                Step.prev_shown_late_ms,
                Step.prev_rtt_late_ms,
                *derived_step_columns(),
            )
            .where(Step.episode_id == ep)
            .order_by(Step.seq)
        ).all()
    stored = [tuple(r[:5]) for r in rows]
    assert stored == [
        (0, None, None, None, None),
        (1, T0 + 80.0, 140.0, None, None),
        (2, None, None, T0 + 260.5, 151.0),
    ]
    by_name = [r._mapping for r in rows]
    assert [m["shown_ms"] for m in by_name[:2]] == [T0 + 80.0, T0 + 260.5]
    assert [m["rtt_ms"] for m in by_name[:2]] == [140.0, 151.0]
    assert by_name[2]["since_shown_ms"] == pytest.approx(200.0 - 260.5)


def test_a_key_without_display_facts_stores_nulls(tmp_path: Path, db_url: str) -> None:
    app = _tiny_app(tmp_path, db_url)
    with TestClient(app) as client, client.websocket_connect("/ws") as ws:
        ws.send_text(json.dumps({"type": "hello", "token": _participant(app)}))
        ep = _until(ws, "state")["episode"]
        ws.send_text(json.dumps({"type": "key", "episode": ep, "seq": 0, "key": "right"}))
        _until(ws, "step")
        _until(ws, "ack")
    with app.state.runtime.db.sessions() as s:
        row = s.execute(
            sa.select(Step.seen, Step.queued, Step.prev_shown_ms, Step.prev_rtt_ms)
        ).one()
    assert tuple(row) == (None, None, None, None)


KEY = {"type": "key", "episode": "E", "seq": 3, "key": "up"}
INPUTS = {"type": "inputs", "episode": "E", "first": 0, "keys": [_keydown("up", "sent")]}


@pytest.mark.parametrize(
    ("frame", "field", "valid"),
    [
        (KEY | {"seen": -2}, "'seen'", "an integer from -1 to 1000000, or null"),
        (KEY | {"seen": 1_000_001}, "'seen'", "an integer from -1 to 1000000"),
        (KEY | {"seen": 1.0}, "'seen'", "an integer from -1"),
        (KEY | {"seen": True}, "'seen'", "an integer from -1"),
        (KEY | {"queued": -1}, "'queued'", f"an integer from 0 to {MAX_QUEUED}"),
        (KEY | {"queued": MAX_QUEUED + 1}, "'queued'", f"an integer from 0 to {MAX_QUEUED}"),
        (KEY | {"rtt_ms": -0.5}, "'rtt_ms'", "a number from 0 to 3600000"),
        (KEY | {"rtt_ms": 3_600_001}, "'rtt_ms'", "a number from 0 to 3600000"),
        (KEY | {"rtt_ms": "150"}, "'rtt_ms'", "a number from 0"),
        (KEY | {"shown_ms": 2e15}, "'shown_ms'", "a number from -1e+15 to 1e+15"),
        (
            INPUTS | {"keys": [_keydown("up", "sent") | {"seen": -5}]},
            "'keys.0.seen'",
            "an integer from -1",
        ),
        (INPUTS | {"shown": {"seq": 2}}, "'shown.client_ms'", "Field required"),
        (INPUTS | {"shown": {"seq": -1, "client_ms": 5.0}}, "'shown.seq'", "greater than"),
        (
            INPUTS | {"shown": {"seq": 2, "client_ms": 5.0, "rtt_ms": -3}},
            "'shown.rtt_ms'",
            "a number from 0 to 3600000",
        ),
        (INPUTS | {"shown": [1, 2]}, "'shown'", "valid dictionary"),
        (INPUTS | {"drawn": [{"seq": 2}]}, "'drawn.0.client_ms'", "Field required"),
        (INPUTS | {"drawn": {"seq": 2, "client_ms": 1.0}}, "'drawn'", "valid list"),
        (
            INPUTS | {"drawn": [{"seq": i, "client_ms": 1.0} for i in range(33)]},
            "'drawn'",
            "at most 32 items",
        ),
    ],
)
def test_bad_display_facts_are_refused_naming_the_field_and_the_range(
    frame: dict[str, Any], field: str, valid: str
) -> None:
    with pytest.raises(FrameError) as caught:
        parse_client_frame(json.dumps(frame))
    assert caught.value.code == "bad_field"
    message = str(caught.value)
    assert field in message, message
    assert valid in message, message


@pytest.mark.parametrize(
    "frame",
    [
        KEY,  # every fact absent: an old client, the bots
        KEY | {"seen": -1, "shown_ms": 1.7e12, "rtt_ms": 0, "queued": 0},
        KEY | {"seen": 2, "shown_ms": None, "rtt_ms": None, "queued": None},
        KEY | {"seen": 0, "rtt_ms": 3_600_000.0, "queued": MAX_QUEUED},
        INPUTS | {"keys": [_keydown("up", "sent") | {"seen": -1}]},
        INPUTS | {"shown": {"seq": 7, "client_ms": 1.7e12}},
        INPUTS | {"shown": {"seq": 7, "client_ms": 1.7e12, "rtt_ms": 150.5}},
        INPUTS | {"shown": None},
        INPUTS | {"drawn": [{"seq": 3, "client_ms": 1.7e12, "rtt_ms": 150.5}]},
        INPUTS | {"drawn": None},
    ],
)
def test_good_display_facts_parse(frame: dict[str, Any]) -> None:
    parsed = parse_client_frame(json.dumps(frame)).model_dump()
    for name, value in frame.items():
        if name == "keys":
            assert parsed["keys"][0]["seen"] == value[0].get("seen")
        elif name == "shown" and value is not None:
            assert parsed["shown"] == {"rtt_ms": None} | value
        elif name == "drawn" and value is not None:
            assert parsed["drawn"] == [{"rtt_ms": None} | d for d in value]
        elif name != "type":
            assert parsed[name] == value
