"""A timed bot's input log (server/bots/timed.py, ``InputLog``), as the page keeps its own
(docs/protocol.md, "The input log"): frames of consecutive keydowns, at most 32, sent
once and again after a ``state``; the last step's ``shown`` carried until a frame that
had it is ``logged``, by the last keydown again if nothing else is left to carry it."""

from __future__ import annotations

from server.bots.timed import InputLog
from server.study.protocol import MAX_INPUTS, PRESS_RESERVE, Keydown, Shown


def _down(ms: float) -> Keydown:
    return Keydown(key="up", client_ms=ms, outcome="sent", seen=-1)


def test_frames_runs_resends_and_the_last_display() -> None:
    log = InputLog()
    log.count_from(5)  # a state's presses
    numbers = [log.record(_down(float(i))) for i in range(MAX_INPUTS + 3)]
    assert numbers == list(range(5, 5 + MAX_INPUTS + 3))
    frames = log.frames("ep")
    assert [(f.first, len(f.keys)) for f in frames] == [(5, MAX_INPUTS), (5 + MAX_INPUTS, 3)]
    assert all(f.shown is None for f in frames)
    assert log.frames("ep") == []  # sent, not logged: not again until a state
    assert [f.first for f in log.frames("ep", again=True)] == [5, 5 + MAX_INPUTS]
    log.on_logged(5, 4 + MAX_INPUTS + 3)
    assert not log.waiting()
    # the trial ends: every keydown logged already, so the last one carries `shown`
    log.shown = Shown(seq=7, client_ms=123.5, rtt_ms=20.0)
    assert log.waiting()
    (carrier,) = log.frames("ep")
    assert (carrier.first, len(carrier.keys), carrier.shown) == (4 + MAX_INPUTS + 3, 1, log.shown)
    log.on_logged(carrier.first, carrier.first)
    assert log.shown_logged
    assert not log.waiting()


def test_a_frame_sent_before_the_display_was_known_does_not_confirm_it() -> None:
    log = InputLog()
    log.record(_down(1.0))
    (early,) = log.frames("ep")
    log.shown = Shown(seq=0, client_ms=9.0)
    log.on_logged(0, 0)  # the early frame, without `shown`
    assert log.waiting()
    (again,) = log.frames("ep")
    assert again.shown == log.shown
    log.on_logged(0, 0)
    assert not log.waiting()


def test_no_keydown_is_numbered_a_reserve_past_what_the_server_confirmed() -> None:
    log = InputLog()
    assert all(log.record(_down(1.0)) is not None for _ in range(PRESS_RESERVE))
    assert log.record(_down(1.0)) is None
    log.on_logged(0, 9)
    assert log.record(_down(1.0)) == PRESS_RESERVE
