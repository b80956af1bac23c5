"""``observe_key`` tells a participant's UnseenRate what ``LiveEpisode.step`` tells it,
so the live server can read the rate of a participant's earlier trials back from their
stored keys (server/study/play.py, ``participant_rate``; docs/users.md, "Timing")."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.assist import Assistant
from server.engine.maps import load_map
from server.engine.predictor import UserModel
from server.engine.screen import KeyTiming, UnseenRate, observe_key
from server.engine.timing import TimingModel, run_timed_episode
from server.engine.users import BoltzmannUser
from server.engine.values import soft_values
from server.engine.world import SWITCH, World


def _state(rate: UnseenRate) -> tuple[list[bool], list[float]]:
    return list(rate._recent), list(rate._intervals)


@pytest.mark.parametrize("typed_ahead", ["apply", "price"])
def test_observe_key_replays_what_the_live_episodes_told_the_rate(typed_ahead: str) -> None:
    world = World(load_map("maze"))
    model = UserModel(world, soft_values(world))
    assistant = Assistant(world, "timeopt", model=model)
    timing = TimingModel(rtt_ms=150.0, key_ms=120.0, decide_ms=300.0)
    user, rng = BoltzmannUser(), np.random.default_rng(3)
    played, replayed = UnseenRate(), UnseenRate()
    for goal in (0, 1, 2):  # one participant's trials, one rate across them
        log = run_timed_episode(
            world,
            user,
            goal,
            assistant,
            model,
            rng,
            timing,
            typed_ahead=typed_ahead,
            unseen_rate=played,
        )
        assert log.press_ms is not None
        assert log.shown_prev_ms is not None
        before = None
        counted = 0
        for i in range(log.n_steps):
            press, shown = float(log.press_ms[i]), float(log.shown_prev_ms[i])
            timing_i = KeyTiming(press_ms=press, shown_prev_ms=shown, queued=0)
            key = int(log.inputs[i])
            counted += observe_key(replayed, key, timing_i, before, timing.reaction_ms)
            before = (key, bool(log.actions[i] == SWITCH), press)
        assert 0 < counted < log.n_steps  # runs of one key are not decisions
        assert _state(replayed) == _state(played)
    assert sum(played._recent) > 0  # some keys were chosen before the step was in view


def test_observe_key_reads_a_key_against_the_one_before() -> None:
    rate = UnseenRate()
    pressed = KeyTiming(press_ms=1000.0, shown_prev_ms=900.0)  # 100 ms after the drawing
    assert observe_key(rate, 2, pressed, None, 250.0)  # a first key: no interval
    assert _state(rate) == ([True], [])
    assert not observe_key(rate, 2, pressed, (2, False, 700.0), 250.0)  # the same key again
    # after a switch: in view from the start of its turn, 550 ms before its drawing ended
    assert observe_key(rate, 3, pressed, (2, True, 700.0), 250.0)
    assert _state(rate) == ([True, False], [300.0])
    assert observe_key(rate, 1, KeyTiming(), (3, False, 700.0), 250.0)  # nothing said
    assert _state(rate) == ([True, False, False], [300.0])
