"""Trial memory: bounded running summaries of the trial as history fields."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.assist import Assistant
from server.engine.dagger import build_tilt_data, step_contexts
from server.engine.episode import run_episode
from server.engine.families import expand_features
from server.engine.featureset import FeatureSet
from server.engine.history import (
    advance_context,
    all_context_codes,
    context_info,
    encode_step,
    push_context,
)
from server.engine.maps import load_map
from server.engine.predictor import UserModel
from server.engine.trial import (
    CTX_STEPS,
    TRIAL_BUCKETS,
    TrialCounters,
    bucket_label,
    bucket_of,
    decode_trial,
    encode_trial,
)
from server.engine.users import StubbornUser
from server.engine.values import soft_values, takeover_values
from server.engine.world import KEEP, LEFT, MOVED, ROTATE, ROTATED, SWITCH, World

ALL = TrialCounters(switches=True, fights=True, inputs=True, elapsed=True)
EVERY_COUNTER = (
    "default",
    "fight_x_switches",
    "fight_x_fights",
    "fight_x_inputs",
    "fight_x_elapsed",
)


def test_counters_saturate_at_their_last_bucket_and_round_trip() -> None:
    assert decode_trial(encode_trial(2, 1, 33, 57)) == (2, 1, 33, 57)
    caps = tuple(TRIAL_BUCKETS[f][-1] for f in ("switches", "fights", "inputs", "elapsed"))
    assert decode_trial(encode_trial(99, 99, 999, 9999)) == caps
    assert [bucket_label("switches", i) for i in range(7)] == [
        "0",
        "1",
        "2",
        "3",
        "4-5",
        "6-8",
        "9+",
    ]
    assert bucket_of("inputs", 0) == 0
    assert bucket_of("inputs", 19) == 1
    assert bucket_of("inputs", 80) == 4
    assert bucket_of("inputs", 500) == 4


def test_advance_counts_switches_fights_inputs_and_time() -> None:
    ctx = 0
    ctx = advance_context(ctx, encode_step(LEFT, MOVED, SWITCH), 3, 3.0 + 1.0, ALL)
    info = context_info(ctx)
    assert (info.switches, info.fights, info.inputs, info.elapsed) == (1, 0, 1, 4)
    assert info.pending
    ctx = advance_context(ctx, encode_step(ROTATE, ROTATED, KEEP), 3, 1.0, ALL)
    info = context_info(ctx)
    assert (info.switches, info.fights, info.inputs, info.elapsed) == (1, 1, 2, 5)
    assert not info.pending
    # a ROTATE with nothing pending is no fight
    ctx = advance_context(ctx, encode_step(ROTATE, ROTATED, KEEP), 3, 1.0, ALL)
    assert context_info(ctx).fights == 1
    # the steps part is what push_context keeps
    assert ctx % CTX_STEPS == push_context(
        push_context(push_context(0, encode_step(LEFT, MOVED, SWITCH), 3), encode_step(4, 3, 0), 3),
        encode_step(4, 3, 0),
        3,
    )
    # only the counters asked for move
    only = advance_context(0, encode_step(LEFT, MOVED, SWITCH), 3, 4.0, TrialCounters(inputs=True))
    assert (context_info(only).switches, context_info(only).inputs) == (0, 1)
    assert advance_context(5, 7, 2, 1.0, TrialCounters()) == push_context(5, 7, 2)


def test_push_keeps_the_counters_and_the_memory_bound() -> None:
    hi = encode_trial(3, 0, 12, 0) * CTX_STEPS
    ctx = hi
    for _ in range(5):
        ctx = push_context(ctx, encode_step(LEFT, MOVED, KEEP), 2)
    assert ctx // CTX_STEPS == hi // CTX_STEPS
    assert context_info(ctx).n_steps == 2
    assert context_info(ctx).switches == 3


def model_reading_every_counter(world: World) -> UserModel:
    names = expand_features(EVERY_COUNTER, 3)
    rng = np.random.default_rng(1)
    theta = rng.normal(0.0, 1.0, len(names))
    return UserModel(
        world, soft_values(world, beta=3.0), features=FeatureSet(names=names), theta=theta
    )


def test_the_live_contexts_are_the_ones_the_learner_rebuilds() -> None:
    """The contexts a LiveEpisode advances key by key equal those build_tilt_data and
    step_contexts rebuild from the log: the learner sees the counters the policy saw."""
    world = World(load_map("maze"))
    model = model_reading_every_counter(world)
    assert model.features.trial_counters == ALL
    assistant = Assistant(world, "learned", model=model, warm=False)
    from server.engine.live import LiveEpisode

    user = StubbornUser(rho=0.5)
    live = LiveEpisode(world, 2, assistant, model)
    user.begin_trial(world, 2)
    seen = []
    rng = np.random.default_rng(4)
    while not live.done:
        seen.append(live.ctx)
        rec = live.step(user.act(live.observation(), rng))
    assert rec.reached
    assert any(a == SWITCH for a in [context_info(c).last_action for c in seen])
    log = run_episode(world, StubbornUser(rho=0.5), 2, assistant, model, np.random.default_rng(4))
    rebuilt = step_contexts(log, 3, model.features.trial_counters).tolist()
    # replay the logged inputs through a LiveEpisode: the same contexts
    live2 = LiveEpisode(world, 2, assistant, model)
    replayed = []
    for u in log.inputs.tolist():
        replayed.append(live2.ctx)
        live2.step(u)
    assert rebuilt == replayed
    assert context_info(replayed[-1]).inputs == min(log.n_steps - 1, 80)
    assert context_info(replayed[-1]).switches == min(int(np.sum(log.actions[:-1] == SWITCH)), 9)
    data = build_tilt_data(model, [log])
    assert data.n_steps == log.n_steps


@pytest.mark.parametrize(
    "names",
    [("fight_x_switches",), ("fight_x_fights", "fight_x_inputs"), ("fight_x_elapsed",)],
)
def test_rollout_keys_with_counters_are_closed_under_a_push(names: tuple[str, ...]) -> None:
    """Equal rollout keys give equal history keys and stay equal after the same step
    with the same time: the rollout cache stays exact with trial memory."""
    world = World(load_map("tiny"))
    fs = FeatureSet(names=expand_features(("fight", *names), 3))
    bound = fs.bind(world, soft_values(world, beta=2.0), takeover_values(world))
    rng = np.random.default_rng(0)
    codes = all_context_codes(3)
    ctxs = [
        int(codes[int(rng.integers(len(codes)))])
        + encode_trial(*(int(x) for x in rng.integers(0, [12, 7, 90, 170]))) * CTX_STEPS
        for _ in range(3000)
    ]
    groups: dict[object, list[int]] = {}
    for c in ctxs:
        groups.setdefault(bound.rollout_key(context_info(c)), []).append(c)
    steps = [encode_step(u, e, a) for u in range(5) for e in range(4) for a in (0, 1)]
    pairs = 0
    counters = fs.trial_counters
    for members in groups.values():
        y = members[0]
        for x in members[1:3]:
            pairs += 1
            for conf in (False, True):
                assert bound.history_key(context_info(x), conf) == bound.history_key(
                    context_info(y), conf
                )
            for st in steps[::5]:
                for dt in (1.0, 3.0, 4.0):
                    ax = advance_context(x, st, 3, dt, counters)
                    ay = advance_context(y, st, 3, dt, counters)
                    assert bound.rollout_key(context_info(ax)) == bound.rollout_key(
                        context_info(ay)
                    )
    assert pairs > 0


def test_a_switches_member_tests_its_bucket_while_a_switch_is_pending() -> None:
    world = World(load_map("tiny"))
    fs = FeatureSet(names=("fight", "fight_x_switches[n=3]", "fight_x_switches[n=4-5]"))
    bound = fs.bind(world, soft_values(world, beta=2.0), takeover_values(world))
    assert fs.trial_counters == TrialCounters(switches=True)
    s = world.start_state
    for n, want in ((1, (0, 0)), (3, (1, 0)), (4, (0, 1)), (5, (0, 1)), (6, (0, 0))):
        ctx = encode_trial(n, 0, 0, 0) * CTX_STEPS + encode_step(LEFT, MOVED, SWITCH)
        F = bound.compute(s, ctx, False)[:, ROTATE, :]
        assert np.all(F[:, 0] == 1)
        assert tuple(F[0, 1:]) == want
        quiet = encode_trial(n, 0, 0, 0) * CTX_STEPS + encode_step(LEFT, MOVED, KEEP)
        assert np.all(bound.compute(s, quiet, False) == 0)


def test_a_model_without_trial_features_keeps_its_contexts() -> None:
    fs = FeatureSet()
    assert not fs.trial_counters.any
    # "any" history field means the remembered steps, never a trial counter
    from server.engine.families import resolve_feature

    assert resolve_feature("fight").uses == frozenset({"pending"})
    world = World(load_map("tiny"))
    model = UserModel(world, soft_values(world, beta=3.0), features=fs, theta=np.ones(fs.size))
    log = run_episode(
        world,
        StubbornUser(rho=0.5),
        0,
        Assistant(world, "learned", model=model),
        model,
        np.random.default_rng(0),
    )
    assert np.all(step_contexts(log, 3) < CTX_STEPS)


def test_warm_covers_the_bucket_edges_of_the_counters_read() -> None:
    world = World(load_map("tiny"))
    fs = FeatureSet(names=expand_features(("default", "fight_x_switches"), 3))
    model = UserModel(world, soft_values(world, beta=3.0), features=fs, theta=np.ones(fs.size))
    plain = UserModel(world, soft_values(world, beta=3.0), theta=np.ones(FeatureSet().size))
    n = model.warm()
    assert n == min(len(model.bound_features.histories()), model.max_tables)
    # pending and in each bucket of switches (1..9+) adds one table per pending history
    assert n > plain.warm()
    assert {info.switches for info, _ in model.bound_features.histories()} == set(
        TRIAL_BUCKETS["switches"]
    )
