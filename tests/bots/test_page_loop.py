"""The timed bot's page (server/bots/timed.py ``_Page``) is the offline loop
(``run_timed_episode``): driven on a virtual clock, its steps answered by a live episode
a round trip after each key is sent, it presses, sends and draws every key at the times
the simulator does, for the page that waits for each step and for the predicting page."""

from __future__ import annotations

import heapq
import math
from typing import Any

import numpy as np
import pytest

from server.bots.client import _Episode
from server.bots.config import BotResult
from server.bots.timed import TimedTrial, _Page
from server.engine.assist import Assistant
from server.engine.live import LiveEpisode
from server.engine.maps import load_map
from server.engine.predictor import UserModel
from server.engine.screen import PageClock, PageTiming
from server.engine.timing import TimedUser, TimingModel, run_timed_episode
from server.engine.users import BoltzmannUser
from server.engine.values import soft_values
from server.engine.world import EFFECT_NAMES, SWITCH, World
from server.study.protocol import KEYS, StepFrame


class _Bot:
    """What of a bot the page reads."""

    def __init__(self, timing: TimingModel, world: World, trial: TimedTrial) -> None:
        self.cfg = type("Cfg", (), {"timing": timing, "max_keys": 10_000})()
        self.world, self.timed = world, trial
        self.result = BotResult("bot-test")
        self.last_input, self.pace_s, self.last_send = -1, 0.0, -1e9
        self.stashed_state = None


def _step(world: World, live: LiveEpisode, seq: int, u: int, episode: str) -> StepFrame:
    rec = live.step(u)
    x, y, mode = world.coords(rec.state_after)
    plan = {KEYS[k]: ("switch" if a == SWITCH else "keep") for k, (a, _) in live.plan.items()}
    return StepFrame(
        episode=episode,
        seq=seq,
        effect=EFFECT_NAMES[rec.effect],  # type: ignore[arg-type]
        action="switch" if rec.action == SWITCH else "keep",
        x=x,
        y=y,
        mode="HV"[mode],  # type: ignore[arg-type]
        done=rec.done,
        reached=rec.reached,
        plan=plan or None,  # type: ignore[arg-type]
    )


def _play(
    world: World, model: UserModel, timing: TimingModel, goal: int, seed: int
) -> dict[str, Any]:
    """The page's trial on a virtual clock: a key sent at ``t`` is read back at
    ``t + rtt / 2`` (the bot reads a step half a round trip before it is on the page)."""
    user = BoltzmannUser()
    user.begin_trial(world, goal)
    base = int(np.random.default_rng(seed).integers(2**63))  # as run_timed_episode draws it
    tu = TimedUser(user, world, goal, timing, base)
    trial = TimedTrial(tu, 0.0, 0.0, PageClock(timing.page, tu.start_drawn))
    live = LiveEpisode(
        world,
        goal,
        Assistant(world, "timeopt", model=model),
        model,
        reaction_ms=timing.reaction_ms,
        page=timing.page,
        predict=timing.page.predict,
    )
    plan = {KEYS[k]: ("switch" if a == SWITCH else "keep") for k, (a, _) in live.plan.items()}
    trial.before[0] = world.start_state
    if plan:
        trial.plans[0] = (plan, 0.0)  # type: ignore[assignment]
    ep = _Episode("ep")
    page = _Page(_Bot(timing, world, trial), None, ep)  # type: ignore[arg-type]
    reads: list[tuple[float, int, StepFrame]] = []

    def write(seq: int, at: float) -> None:  # the server answers at once
        u = int(KEYS.index(ep.sent[seq]))  # type: ignore[arg-type]
        heapq.heappush(reads, (at + timing.rtt_ms / 2.0, seq, _step(world, live, seq, u, "ep")))

    page._write_key = write  # type: ignore[method-assign]
    now = 0.0
    for _ in range(100_000):
        page._advance(now)
        if page._over():
            break
        wake = page._send(now)
        nxt = min(wake if wake is not None else math.inf, reads[0][0] if reads else math.inf)
        assert nxt < math.inf, "the page waits for nothing"
        now = max(now, nxt)
        while reads and reads[0][0] <= now:
            at, _, frame = heapq.heappop(reads)
            page._on_step(frame, at / 1000.0)  # trial.origin is 0
    n = len(ep.sent)
    return {
        "keys": tu.keys[:n],
        "press": tu.presses[:n],
        "seen": tu.seen_at_press[:n],
        "drawn": tu.drawn[:n],
        "queued": [ep.screens[k]["queued"] for k in range(n)],
        "predicted": len(trial.predicted),
    }


@pytest.fixture(scope="module")
def world() -> World:
    return World(load_map("maze"))


@pytest.fixture(scope="module")
def model(world: World) -> UserModel:
    return UserModel(world, soft_values(world))


@pytest.mark.parametrize(
    ("predict", "catch_up", "speed"),
    [(False, False, 1.0), (False, True, 2.0), (True, False, 1.0), (True, True, 2.0)],
)
def test_the_bots_page_keeps_the_offline_loops_times(
    world: World, model: UserModel, predict: bool, catch_up: bool, speed: float
) -> None:
    page = PageTiming(predict=predict, catch_up=catch_up)
    timing = TimingModel(rtt_ms=150.0, rtt_spread=0.0, page=page).scaled(1.0 / speed)
    for goal, seed in ((1, 3), (0, 8)):
        log = run_timed_episode(
            world,
            BoltzmannUser(),
            goal,
            Assistant(world, "timeopt", model=model),
            model,
            np.random.default_rng(seed),
            timing,
        )
        got = _play(world, model, timing, goal, seed)
        n = log.n_steps
        assert log.press_ms is not None
        assert log.seen is not None
        assert log.shown_prev_ms is not None
        assert log.queued is not None
        assert got["keys"] == log.inputs.tolist()
        np.testing.assert_allclose(got["press"], log.press_ms, atol=1e-9)
        assert got["seen"] == log.seen.tolist()
        np.testing.assert_allclose(got["drawn"][: n - 1], log.shown_prev_ms[1:], atol=1e-9)
        assert got["queued"] == log.queued.tolist()
        assert (got["predicted"] > 0) == predict
