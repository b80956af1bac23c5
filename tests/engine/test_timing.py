"""Simulated users in time, the learner's reading of typed-ahead keys, and the
``typed_ahead`` policies (issue 25; docs/users.md, "Timing")."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from server.engine.assist import Assistant
from server.engine.dagger import Dagger, build_tilt_data, perceived_steps, step_contexts
from server.engine.episode import EpisodeLog, run_episode
from server.engine.live import LiveEpisode
from server.engine.maps import load_map, parse_map
from server.engine.predictor import UserModel
from server.engine.screen import PAGE, KeyTiming, PageTiming, UnseenRate
from server.engine.simulate import SimulationConfig, run_simulation
from server.engine.timing import TimingModel, in_view_ms, run_timed_episode, unseen_keys
from server.engine.users import BoltzmannUser, StubbornUser
from server.engine.values import soft_values
from server.engine.world import (
    BLOCKED,
    KEEP,
    MODE_H,
    MODE_V,
    MOVED,
    ROTATE,
    ROTATED,
    SWITCH,
    World,
)

STATIC = Path(__file__).resolve().parents[2] / "static" / "game"


@pytest.fixture(scope="module")
def world() -> World:
    return World(load_map("maze"))


def _timed(world: World, timing: TimingModel, seed: int = 0, condition: str = "timeopt"):
    model = UserModel(world, soft_values(world))
    assistant = Assistant(world, condition, model=model)
    return run_timed_episode(
        world, BoltzmannUser(), 1, assistant, model, np.random.default_rng(seed), timing
    )


def test_page_constants_are_the_pages_own() -> None:
    """The simulator's page is the page: animation.js and keys.js hold the same figures."""
    anim = (STATIC / "animation.js").read_text()
    keys = (STATIC / "keys.js").read_text()

    def const(src: str, name: str) -> float:
        m = re.search(rf"^export const {name} = ([^;]+);", src, re.M)
        assert m, name
        expr = m.group(1).split("//")[0].strip()
        return float(eval(expr, {"FAST_MS": const(src, "FAST_MS")} if "FAST_MS" in expr else {}))

    assert const(anim, "FAST_MS") == PAGE.fast_ms
    assert const(anim, "SLOW_MS") == PAGE.slow_ms
    assert const(anim, "ROTATE_MS") == PAGE.rotate_ms
    assert const(anim, "SWITCH_MS") == PAGE.switch_ms
    assert const(keys, "MAX_QUEUED_KEYS") == PAGE.queue
    assert const(keys, "MAX_IN_FLIGHT") == PAGE.in_flight  # planned steps
    assert const(anim, "CATCH_UP_MAX") == PAGE.queue  # catch-up
    m = re.search(r"^export const SWITCH_WITH_MOVE = (true|false);", anim, re.M)
    assert m
    assert (m.group(1) == "true") == PAGE.switch_with_move


_PLAN_STEPS = """
import { planStep, restPose } from "./static/game/animation.js";
const rows = ["..~", "..."];
const out = [];
for (const [effect, x, action, waiting] of JSON.parse(process.argv[1])) {
  const mode = effect === "rotated" ? "V" : "H";
  const flipped = mode === "H" ? "V" : "H";
  const s = { effect, action, x, y: 0, mode: action === "switch" ? flipped : mode };
  const a = planStep(restPose(0, 0, "H"), "H", s, rows, 1000, waiting);
  out.push([a.hold - 1000, a.end - 1000]);
}
console.log(JSON.stringify(out));
"""


def test_the_page_draws_a_step_as_the_simulated_page_does() -> None:
    """animation.js planStep's (hold, end) are PageTiming.drawing's (busy, drawn), with
    and without catch-up, for every kind of step and number of keys behind it."""
    import json
    import shutil
    import subprocess

    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (.ci/run installs it)")
    world = World(parse_map("S.~\n..1\n", name="tiny"))
    cases = [
        (effect, x, action, waiting)
        for effect, x in (("moved", 1), ("moved", 2), ("rotated", 0), ("blocked", 0))
        for action in ("keep", "switch")
        for waiting in (None, 0, 1, 2, 5)
    ]
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run(
        [node, "--input-type=module", "-e", _PLAN_STEPS, json.dumps(cases)],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    drawn = json.loads(done.stdout)
    names = {"moved": MOVED, "rotated": ROTATED, "blocked": BLOCKED}
    for (effect, x, action, waiting), (hold, end) in zip(cases, drawn, strict=True):
        page = PageTiming(catch_up=waiting is not None)
        s_in = world.state(x, 0, MODE_V if effect == "rotated" else MODE_H)
        act = SWITCH if action == "switch" else KEEP
        busy, full = page.drawing(world, s_in, names[effect], act, waiting or 0)
        assert (hold, end) == pytest.approx((busy, full)), (effect, x, action, waiting)


def test_timed_episode_is_deterministic_and_consistent(world: World) -> None:
    t = TimingModel(rtt_ms=150)
    a, b = _timed(world, t, 3), _timed(world, t, 3)
    assert np.array_equal(a.inputs, b.inputs)
    assert np.array_equal(a.press_ms, b.press_ms)
    assert a.timed
    assert a.reached
    p, shown = np.asarray(a.press_ms), np.asarray(a.shown_prev_ms)
    assert np.all(np.diff(p) > 0)  # keys in press order
    assert np.all(np.diff(shown) >= 0)
    # a key is sent once the step before is drawn, so its round trip ends after both
    seen = np.asarray(a.seen)
    for t_ in range(1, a.n_steps):
        drawn = shown[1 : t_ + 1]  # drawn[j] for j < t_
        assert seen[t_] == int(np.sum(drawn[:t_] <= p[t_])) - 1
    rtt = np.asarray(a.rtt_prev_ms)[1:]
    assert np.all(rtt > 100)
    assert np.all(rtt < 250)


def test_typed_ahead_emerges_from_speed_and_latency(world: World) -> None:
    """Nothing decides that a key is typed ahead: a slow user on a fast link never is,
    a fast one on a slow link mostly is."""

    def share(timing: TimingModel) -> float:
        logs = [_timed(world, timing, s, "direct") for s in range(4)]
        ahead = np.concatenate([np.asarray(e.seen) < np.arange(e.n_steps) - 1 for e in logs])
        return float(ahead.mean())

    slow = share(TimingModel(key_ms=1500, decide_ms=500, rtt_ms=0))
    fast = share(TimingModel(key_ms=150, rtt_ms=300))
    assert slow == 0.0
    assert fast > 0.5


def test_slow_user_plays_as_the_idealised_one(world: World) -> None:
    """A user slow enough to see every step before its next key presses the same keys
    as the idealised runner (same per-key random streams): the timing adds no dice."""
    model = UserModel(world, soft_values(world))
    for seed in range(3):
        ideal = run_episode(
            world,
            StubbornUser(),
            2,
            Assistant(world, "timeopt", model=model),
            model,
            np.random.default_rng(seed),
        )
        timed = run_timed_episode(
            world,
            StubbornUser(),
            2,
            Assistant(world, "timeopt", model=model),
            model,
            np.random.default_rng(seed),
            TimingModel(key_ms=3000, decide_ms=0, spread=0, rtt_ms=0),
        )
        assert np.array_equal(ideal.inputs, timed.inputs)
        assert np.array_equal(ideal.actions, timed.actions)
        assert not unseen_keys(timed, 250).any()


def _log(world: World, inputs, actions, press, shown) -> EpisodeLog:
    """A hand-made timed record played by direct control plus the given actions."""
    s = world.start_state
    states, effects = [], []
    for u, a in zip(inputs, actions, strict=True):
        states.append(s)
        effects.append(int(world.effect[s, u]))
        s = int(world.next_state[s, u])
        if a == SWITCH:
            s = int(world.switched[s])
    n = len(inputs)
    return EpisodeLog(
        goal=0,
        condition="timeopt",
        model_version=0,
        states=np.array(states),
        inputs=np.array(inputs),
        effects=np.array(effects),
        actions=np.array(actions),
        beliefs=np.full((n + 1, world.n_goals), 1 / world.n_goals),
        q=np.zeros((n, 2)),
        cost=np.ones(n),
        time=np.ones(n),
        reached=False,
        press_ms=np.array(press, dtype=float),
        seen=np.full(n, -2),
        shown_prev_ms=np.array(shown, dtype=float),
        queued=np.zeros(n, dtype=int),
        rtt_prev_ms=np.full(n, np.nan),
    )


def test_perceived_steps_put_an_unseen_switch_out_of_the_users_view(world: World) -> None:
    """Key 1 was pressed 100 ms after the switch after key 0 began to turn: the user had
    not taken it in, so the learner sees the pre-switch robot; key 2, pressed long after,
    answers the switch and keeps its real state."""
    u = 0  # any key: what it did is replayed by direct control
    # step 0 drawn at 1000 (its switch's turn began at 1000 - 550 = 450)
    log = _log(world, [u, ROTATE, u], [SWITCH, KEEP, KEEP], [0, 550, 5000], [0, 1000, 1200])
    ctx = step_contexts(log, 2)
    got = perceived_steps(log, world, ctx, 2, 250)
    assert [t for t, _, _ in got] == [1]
    _, s, c = got[0]
    real = int(log.states[1])
    assert s == int(world.switched[real])  # the mode before the switch
    assert world.coords(s)[:2] == world.coords(real)[:2]
    assert c != int(ctx[1])  # the history says KEEP after key 0, not SWITCH
    # the same key 250+ ms after the turn began is a response
    late = _log(world, [u, ROTATE, u], [SWITCH, KEEP, KEEP], [0, 701, 5000], [0, 1000, 1200])
    assert perceived_steps(late, world, step_contexts(late, 2), 2, 250) == []
    assert in_view_ms(log)[1] == 1000 - PAGE.switch_ms


def test_the_learner_does_not_read_typed_ahead_rotations_as_fights(world: World) -> None:
    """A population that accepts every switch it sees, on a slow link: read as responses,
    its typed-ahead ROTATEs look like fights and the fight weight goes far above what the
    same users give when they see every switch; read as what the user saw, it stays
    near that."""
    model = UserModel(world, soft_values(world))

    def play(timing: TimingModel | None) -> list[EpisodeLog]:
        out = []
        for g in range(12):
            a = Assistant(world, "timeopt", model=model)
            rng = np.random.default_rng(g)
            goal = g % world.n_goals
            if timing is None:
                out.append(run_episode(world, BoltzmannUser(), goal, a, model, rng))
            else:
                out.append(run_timed_episode(world, BoltzmannUser(), goal, a, model, rng, timing))
        return out

    timed, ideal = play(TimingModel(rtt_ms=150)), play(None)
    assert sum(int(np.sum(e.actions == SWITCH)) for e in timed) > 20
    fight = list(model.features.names).index("fight")

    def weight(logs: list[EpisodeLog], reaction: float | None) -> float:
        d = Dagger(model, reaction_ms=reaction)
        d.add(logs)
        return float(d.refit().theta[fight])

    seen_all = weight(ideal, None)
    as_response = weight(timed, None)
    as_seen = weight(timed, 250.0)
    assert as_response - seen_all > 1.0
    assert abs(as_seen - seen_all) < (as_response - seen_all) / 4
    # the rows themselves differ only where a switch was out of view
    a = build_tilt_data(model, timed)
    b = build_tilt_data(model, timed, reaction_ms=250.0)
    assert a.n_steps == b.n_steps


def test_key_timing_unseen() -> None:
    k = KeyTiming(press_ms=1100.0, shown_prev_ms=1000.0, queued=0)
    assert k.unseen(250, prev_switched=False)
    assert not k.unseen(50, prev_switched=False)
    # a switch was in view from the start of its turn
    assert not k.unseen(250, prev_switched=True)
    assert not KeyTiming().unseen(250, prev_switched=True)


def test_unseen_rate() -> None:
    r = UnseenRate(window=4)
    assert r.p == 0.5
    for _ in range(10):
        r.observe(True)
    assert r.p == pytest.approx(5 / 6)
    with pytest.raises(ValueError, match="window"):
        UnseenRate(window=0)


def _corner_switch(world: World, policy: str, queued: int, rate: float = 0.0):
    """The first step after which timeopt switches on the maze, under ``policy``."""
    model = UserModel(world, soft_values(world))
    ur = UnseenRate(prior_unseen=max(rate, 1e-9) * 1e6, prior_seen=max(1 - rate, 1e-9) * 1e6)
    ep = LiveEpisode(
        world,
        0,
        Assistant(world, "timeopt", model=model),
        model,
        typed_ahead=policy,
        unseen_rate=ur,
    )
    ideal = LiveEpisode(world, 0, Assistant(world, "timeopt", model=model), model)
    pol = soft_values(world).log_policy[0]
    for _ in range(200):
        u = int(np.argmax(pol[ideal.state]))
        r0 = ideal.step(u)
        r = ep.step(u, timing=KeyTiming(press_ms=0.0, shown_prev_ms=0.0, queued=queued))
        if r0.action == SWITCH:
            return r0, r
        if r0.done:
            break
    raise AssertionError("timeopt never switched")


def _corner_switch_silent(world: World):
    model = UserModel(world, soft_values(world))
    ep = LiveEpisode(world, 0, Assistant(world, "timeopt", model=model), model, typed_ahead="price")
    ideal = LiveEpisode(world, 0, Assistant(world, "timeopt", model=model), model)
    pol = soft_values(world).log_policy[0]
    for _ in range(200):
        u = int(np.argmax(pol[ideal.state]))
        r0, r = ideal.step(u), ep.step(u, timing=KeyTiming(press_ms=1.0))
        if r0.action == SWITCH:
            return r0, r
    raise AssertionError("timeopt never switched")


def test_hold_and_price(world: World) -> None:
    ideal, held = _corner_switch(world, "hold", queued=1)
    assert held.action == KEEP
    assert held.q == ideal.q
    _, free = _corner_switch(world, "hold", queued=0)
    assert free.action == SWITCH
    _, sure = _corner_switch(world, "price", queued=0, rate=0.0)
    assert sure.action == SWITCH
    _, unsure = _corner_switch(world, "price", queued=0, rate=0.99)
    assert unsure.action == KEEP
    assert unsure.q[1] > unsure.q[0]
    # a key whose page said nothing is applied as it comes
    ideal2, silent = _corner_switch_silent(world)
    assert silent.action == ideal2.action == SWITCH
    with pytest.raises(ValueError, match="typed_ahead"):
        LiveEpisode(
            world,
            0,
            Assistant(world, "direct"),
            UserModel(world, soft_values(world)),
            typed_ahead="later",
        )


def test_timing_model_checks_its_figures() -> None:
    with pytest.raises(ValueError, match="rtt_ms"):
        TimingModel(rtt_ms=-1)
    with pytest.raises(ValueError, match="ahead must be 1..4"):
        TimingModel(ahead=5)
    fast = TimingModel(rtt_ms=150).scaled(0.5)
    assert (fast.key_ms, fast.decide_ms, fast.reaction_ms, fast.rtt_ms) == (100, 375, 250, 150)
    w = World(load_map("maze"))
    assert PageTiming().draw_ms(w, 0, 2, SWITCH) == PAGE.switch_ms  # blocked, then the turn
    assert PageTiming().draw_ms(w, 0, 0, SWITCH) == max(PAGE.fast_ms, PAGE.switch_ms)
    after = PageTiming(switch_with_move=False)
    assert after.switch_starts_ms(w, 0, 0) == PAGE.fast_ms
    assert after.draw_ms(w, 0, 0, SWITCH) == PAGE.fast_ms + PAGE.switch_ms
    assert PageTiming().draw_ms(w, 0, 3, SWITCH) == PAGE.rotate_ms + PAGE.switch_ms
    assert MODE_H != MODE_V


def test_simulate_with_timing_reports_what_was_seen() -> None:
    cfg = SimulationConfig(
        population="boltzmann",
        rounds=1,
        episodes=4,
        practice_episodes=4,
        seed=1,
        timing=TimingModel(rtt_ms=150),
        typed_ahead="price",
    )
    out = run_simulation(cfg)
    row = out["timeopt"][0]
    assert 0 < row["typed_ahead_share"] <= 1
    assert row["press_interval_median_ms"] > 150
    assert out["meta"]["config"]["timing"]["rtt_ms"] == 150
    assert out["meta"]["config"]["typed_ahead"] == "price"
    with pytest.raises(ValueError, match="typed_ahead must be one of apply, hold, price"):
        SimulationConfig(typed_ahead="later")
    ideal = SimulationConfig().to_dict()
    assert "timing" not in ideal
    assert "typed_ahead" not in ideal


def test_page_clock_draws_one_turn_at_a_time() -> None:
    """With catch-up a move goes on under a switch's turn and counts as drawn when the
    turn ends; a rotation waits for it. Without catch-up the turn holds the page."""
    from server.engine.screen import PageClock

    world = World(parse_map("S...\n...1\n", name="tiny"))
    s1 = world.state(1, 0, MODE_H)
    s2 = world.state(2, 0, MODE_V)
    clock = PageClock(PageTiming(catch_up=True), 0.0)
    start = clock.begins(MOVED, SWITCH, 100.0)
    assert start == 100.0
    assert clock.draws(world, s1, MOVED, SWITCH, 0, start) == 650.0  # the turn's end
    move = clock.begins(MOVED, KEEP, 110.0)
    assert move == 240.0  # after the move, under the turn
    assert clock.draws(world, s2, MOVED, KEEP, 1, move) == 650.0  # on screen with the turn
    rotate = clock.begins(ROTATED, KEEP, 320.0)
    assert rotate == 650.0  # one turn at a time
    assert clock.draws(world, s2, ROTATED, KEEP, 0, rotate) == 810.0
    plain = PageClock(PageTiming(), 0.0)
    start = plain.begins(MOVED, SWITCH, 100.0)
    assert plain.draws(world, s1, MOVED, SWITCH, 3, start) == 650.0
    assert plain.begins(MOVED, KEEP, 110.0) == 650.0
