"""Bounded-memory history contexts and the feature registry (ALGORITHMS.md section 5)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from server.engine.features import DEFAULT_FEATURES, FEATURES, FeatureView, register_feature
from server.engine.featureset import FeatureSet
from server.engine.history import context_info, encode_step, push_context
from server.engine.maps import MODE_H, MODE_V, parse_map
from server.engine.predictor import UserModel
from server.engine.values import soft_values, takeover_values
from server.engine.world import (
    BLOCKED,
    DOWN,
    KEEP,
    LEFT,
    MOVED,
    RIGHT,
    ROTATE,
    ROTATED,
    SWITCH,
    UP,
    WRONG_AXIS,
    World,
)

# Row 0 has a slow cell at (1, 0); the goal is in the corner.
MAP = "S~..\n....\n...1\n"


def rotate_on_slow(view: FeatureView) -> NDArray[np.float64]:
    """u is ROTATE on a slow cell: a feature loaded by ``module:function`` name."""
    out = np.zeros((view.s.size, 1, 5))
    out[:, 0, ROTATE] = view.tables.slow[view.s]
    return out


def ctx_of(steps: list[tuple[int, int, int]], memory: int) -> int:
    ctx = 0
    for u, e, a in steps:
        ctx = push_context(ctx, encode_step(u, e, a), memory)
    return ctx


def test_encode_step_is_one_to_one_and_nonzero() -> None:
    codes = {encode_step(u, e, a) for u in range(5) for e in range(4) for a in (KEEP, SWITCH)}
    assert len(codes) == 40
    assert min(codes) >= 1
    assert max(codes) <= 63


@pytest.mark.parametrize("memory", [1, 2, 3])
def test_memory_keeps_only_the_last_k_steps(memory: int) -> None:
    steps = [
        (RIGHT, MOVED, KEEP),
        (UP, WRONG_AXIS, SWITCH),
        (LEFT, BLOCKED, KEEP),
        (ROTATE, ROTATED, KEEP),
        (DOWN, MOVED, KEEP),
    ]
    ctx = ctx_of(steps, memory)
    assert ctx == ctx_of(steps[-memory:], memory)
    info = context_info(ctx)
    assert info.n_steps == memory
    assert (info.last_u, info.last_effect, info.last_action) == (DOWN, MOVED, KEEP)
    assert context_info(0).n_steps == 0
    assert context_info(0).last_u == -1
    assert not context_info(0).pending


def test_pending_until_the_user_rotates_and_since_counts_inputs() -> None:
    m = 3
    ctx = push_context(0, encode_step(RIGHT, MOVED, SWITCH), m)
    info = context_info(ctx)
    assert info.pending
    assert info.since == 0
    ctx = push_context(ctx, encode_step(UP, MOVED, KEEP), m)
    assert context_info(ctx).pending
    assert context_info(ctx).since == 1
    ctx = push_context(ctx, encode_step(LEFT, WRONG_AXIS, KEEP), m)
    assert context_info(ctx).pending
    assert context_info(ctx).since == 2
    # the user's ROTATE answers the switch
    after = push_context(ctx_of([(RIGHT, MOVED, SWITCH)], m), encode_step(ROTATE, ROTATED, KEEP), m)
    assert not context_info(after).pending
    assert context_info(after).since == -1
    # a switch right after the user's own rotation is a new pending switch
    again = push_context(after, encode_step(ROTATE, ROTATED, SWITCH), m)
    assert context_info(again).pending
    assert context_info(again).since == 0
    # no switch at all: nothing pending
    assert not context_info(ctx_of([(RIGHT, MOVED, KEEP)] * 3, m)).pending


def test_with_memory_one_the_switch_falls_out_after_one_more_input() -> None:
    ctx = push_context(0, encode_step(RIGHT, MOVED, SWITCH), 1)
    assert context_info(ctx).pending
    ctx = push_context(ctx, encode_step(UP, MOVED, KEEP), 1)
    assert not context_info(ctx).pending
    # with memory 2 it is still there
    ctx2 = ctx_of([(RIGHT, MOVED, SWITCH), (UP, MOVED, KEEP)], 2)
    assert context_info(ctx2).pending


PENDING = ctx_of([(RIGHT, MOVED, SWITCH)], 2)
ANSWERED = ctx_of([(RIGHT, MOVED, SWITCH), (ROTATE, ROTATED, KEEP)], 2)
NOTHING = ctx_of([(RIGHT, MOVED, KEEP), (UP, MOVED, KEEP)], 2)


def test_fight_is_rotate_while_a_switch_is_pending() -> None:
    world = World(parse_map(MAP))
    fs = FeatureSet(names=("fight", "fight_x_slow", "confusion", "rotate"))
    bf = fs.bind(world, soft_values(world, beta=2.0), takeover_values(world))
    onehot_rot = np.eye(5)[ROTATE]
    for s in (world.state(0, 0, MODE_V), world.state(2, 1, MODE_H)):
        F = bf.compute(s, PENDING, False)
        assert F.shape == (world.n_goals, 5, 4)
        assert np.array_equal(F[:, :, 0], np.tile(onehot_rot, (world.n_goals, 1)))
        for ctx in (ANSWERED, NOTHING, 0):
            assert not bf.compute(s, ctx, False)[:, :, 0].any()
            # `rotate` does not care about the history
            assert np.array_equal(bf.compute(s, ctx, True)[:, :, 3], F[:, :, 3])


def test_fight_x_slow_only_on_slow_cells() -> None:
    world = World(parse_map(MAP))
    fs = FeatureSet(names=("fight_x_slow",))
    bf = fs.bind(world, soft_values(world, beta=2.0), takeover_values(world))
    slow = world.state(1, 0, MODE_V)
    fast = world.state(2, 0, MODE_V)
    assert bf.compute(slow, PENDING, False)[0, :, 0].tolist() == [0, 0, 0, 0, 1]
    assert not bf.compute(fast, PENDING, False).any()
    assert not bf.compute(slow, ANSWERED, False).any()


def test_confusion_only_on_wrong_axis_keys_while_pending() -> None:
    world = World(parse_map(MAP))
    fs = FeatureSet(names=("confusion", "wasted"))
    bf = fs.bind(world, soft_values(world, beta=2.0), takeover_values(world))
    sh, sv = world.state(1, 1, MODE_H), world.state(1, 1, MODE_V)
    assert bf.compute(sh, PENDING, False)[0, :, 0].tolist() == [0, 0, 1, 1, 0]  # UP, DOWN
    assert bf.compute(sv, PENDING, False)[0, :, 0].tolist() == [1, 1, 0, 0, 0]  # LEFT, RIGHT
    assert not bf.compute(sh, NOTHING, False)[:, :, 0].any()
    # `wasted` is the same keys, pending or not
    assert bf.compute(sh, NOTHING, False)[0, :, 1].tolist() == [0, 0, 1, 1, 0]


def test_repeat_best_move_and_confident_features() -> None:
    world = World(parse_map(MAP))
    prior = soft_values(world, beta=2.0)
    fs = FeatureSet(names=("repeat", "best_move", "fight_x_confident", "accept_best"))
    bf = fs.bind(world, prior, takeover_values(world))
    s = world.state(0, 0, MODE_H)
    F = bf.compute(s, ctx_of([(UP, WRONG_AXIS, SWITCH)], 2), True)
    assert F[0, :, 0].tolist() == [0, 0, 1, 0, 0]  # repeats UP
    best = int(np.argmax(prior.log_policy[0, s]))
    assert F[0, :, 1].tolist() == np.eye(5)[best].tolist()
    assert F[0, :, 2].tolist() == [0, 0, 0, 0, 1]
    assert np.array_equal(F[:, :, 3], F[:, :, 1])  # accept_best = best_move while pending
    F2 = bf.compute(s, ctx_of([(UP, WRONG_AXIS, SWITCH)], 2), False)
    assert not F2[:, :, 2].any()  # not confident: no confident fight
    F3 = bf.compute(s, 0, True)
    assert not F3[:, :, 0].any()  # no previous input
    assert not F3[:, :, 3].any()


def test_fight_x_early_and_good_mode_read_the_takeover_tables() -> None:
    world = World(parse_map("S...\n###.\n###1\n"))  # L corridor: right 3, then down 2
    tk = takeover_values(world)
    fs = FeatureSet(names=("fight_x_early", "fight_x_good_mode"))
    bf = fs.bind(world, soft_values(world, beta=2.0), tk)
    # switched to V at the start: the old mode (H) still had 3 moves to go: early, bad
    early = bf.compute(world.state(0, 0, MODE_V), PENDING, False)
    assert early[0, :, 0].tolist() == [0, 0, 0, 0, 1]
    assert not early[0, :, 1].any()
    # switched to V at the corner: on time, and a good mode
    timely = bf.compute(world.state(3, 0, MODE_V), PENDING, False)
    assert not timely[0, :, 0].any()
    assert timely[0, :, 1].tolist() == [0, 0, 0, 0, 1]


def test_register_feature_extends_the_registry_and_changes_the_model() -> None:
    name = "test_features_rotate_on_row_0"

    def fn(view: FeatureView) -> NDArray[np.float64]:
        out = np.zeros((view.s.size, 1, 5))
        out[:, 0, ROTATE] = view.s < 2 * 4  # cells of row 0 on a 4-wide map
        return out

    assert name not in FEATURES
    try:
        register_feature(name, "u is ROTATE on the top row")(fn)
        assert FEATURES[name].doc == "u is ROTATE on the top row"
        with pytest.raises(ValueError, match="already registered"):
            register_feature(name, "again")(fn)
        fs = FeatureSet(names=("rotate", name))
        world = World(parse_map(MAP))
        prior = soft_values(world, beta=2.0)
        model = UserModel(world, prior, features=fs, theta=[0.0, 3.0])
        top, below = world.state(2, 0, MODE_H), world.state(2, 1, MODE_H)
        lp_top = model.log_probs(top, 0, False)
        assert lp_top[0, ROTATE] > prior.log_policy[0, top, ROTATE] + 2.0
        assert np.allclose(model.log_probs(below, 0, False), prior.log_policy[:, below, :])
    finally:
        FEATURES.pop(name, None)
    with pytest.raises(ValueError, match="unknown history fields"):
        register_feature("test_features_bad_uses", "x", uses=("nonsense",))


def test_module_function_names_resolve() -> None:
    name = f"{__name__}:rotate_on_slow"
    fs = FeatureSet(names=(name,))
    world = World(parse_map(MAP))
    prior = soft_values(world, beta=2.0)
    model = UserModel(world, prior, features=fs, theta=[2.0])
    slow, fast = world.state(1, 0, MODE_H), world.state(2, 0, MODE_H)
    gain = model.log_probs(slow, 0, False)[:, ROTATE] - prior.log_policy[:, slow, ROTATE]
    assert np.all(gain > 1.0)  # theta = 2 minus what the normaliser takes back
    assert np.allclose(model.log_probs(fast, 0, False), prior.log_policy[:, fast, :])
    with pytest.raises(ValueError, match="cannot load feature"):
        FeatureSet(names=(f"{__name__}:no_such_function",))
    with pytest.raises(ValueError, match="cannot load feature"):
        FeatureSet(names=("no_such_module_xyz:fn",))
    with pytest.raises(ValueError, match="not callable"):
        FeatureSet(names=(f"{__name__}:MAP",))


def test_unknown_feature_names_list_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="unknown feature 'nope'") as err:
        FeatureSet(names=("rotate", "nope"))
    for valid in DEFAULT_FEATURES:  # a plain name, or its family with its parameters
        assert valid.partition("[")[0] in str(err.value)
    assert "fight_x_u[j=...,u=...]" in str(err.value)
    assert "module:function" in str(err.value)


@pytest.mark.parametrize("memory", [0, 4, -1])
def test_feature_set_rejects_bad_memory(memory: int) -> None:
    with pytest.raises(ValueError, match="memory k must be 1, 2 or 3"):
        FeatureSet(memory=memory)


def test_feature_set_rejects_duplicates_and_bad_confidence() -> None:
    with pytest.raises(ValueError, match="duplicate feature names"):
        FeatureSet(names=("fight", "rotate", "fight"))
    for c in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match="confidence threshold"):
            FeatureSet(confidence=c)
    assert FeatureSet().names == DEFAULT_FEATURES
    assert FeatureSet().size == len(DEFAULT_FEATURES)


# -- every remembered step (issue 12) ----------------------------------------------------


def _input_two_back(view: FeatureView) -> NDArray[np.float64]:
    """u is the input the user made two steps back."""
    u2 = view.info.u(2)
    return np.eye(5)[u2][None, None, :] if u2 >= 0 else np.zeros((1, 1, 5))


def _with_feature(name: str, uses: tuple[str, ...]) -> None:
    FEATURES.pop(name, None)
    register_feature(name, "u is the input two steps back", uses=uses)(_input_two_back)


def test_context_info_exposes_every_remembered_step() -> None:
    steps = [(ROTATE, ROTATED, KEEP), (UP, WRONG_AXIS, KEEP), (RIGHT, MOVED, SWITCH)]
    info = context_info(ctx_of(steps, 3))
    assert info.steps == tuple(reversed(steps))  # most recent first
    assert [info.u(j) for j in (1, 2, 3)] == [RIGHT, UP, ROTATE]
    assert [info.effect(j) for j in (1, 2, 3)] == [MOVED, WRONG_AXIS, ROTATED]
    assert [info.action(j) for j in (1, 2, 3)] == [SWITCH, KEEP, KEEP]
    assert (info.last_u, info.last_effect, info.last_action) == info.step(1)
    assert info.field("u@3") == ROTATE
    assert info.field("pending") is True
    # fewer steps than the lag: as last_* say of an empty history
    short = context_info(ctx_of(steps[-1:], 3))
    assert (short.u(2), short.effect(2), short.action(2)) == (-1, -1, KEEP)
    with pytest.raises(ValueError, match="lag"):
        info.step(0)


def test_a_feature_reading_the_input_two_steps_back_gets_it_right() -> None:
    name = "test_features_input_two_back"
    _with_feature(name, ("u@2",))
    try:
        world = World(parse_map(MAP))
        prior = soft_values(world, beta=2.0)
        fs = FeatureSet(names=("repeat", name), memory=3)
        bound = fs.bind(world, prior, takeover_values(world))
        assert bound.fields == ("u@1", "u@2")  # repeat reads last_u, the same as u@1
        s = world.state(1, 1, MODE_H)
        hist = [(LEFT, MOVED, KEEP), (ROTATE, ROTATED, KEEP), (UP, WRONG_AXIS, SWITCH)]
        F = bound.compute(s, ctx_of(hist, 3), False)  # (G, U, K)
        assert np.array_equal(F[0, :, 0], np.eye(5)[UP])  # repeat: the last input
        assert np.array_equal(F[0, :, 1], np.eye(5)[ROTATE])  # two back
        # one step more: ROTATE moves to three back, UP to two back
        F2 = bound.compute(s, ctx_of([*hist, (RIGHT, MOVED, KEEP)], 3), False)
        assert np.array_equal(F2[0, :, 1], np.eye(5)[UP])
        # a one-step history has no input two back
        assert not bound.compute(s, ctx_of(hist[-1:], 3), False)[..., 1].any()
        # a model tilts by it: theta on the feature raises ROTATE after that history
        model = UserModel(world, prior, features=fs, theta=[0.0, 2.0])
        lp = model.log_probs(s, ctx_of(hist, 3), False)
        assert np.all(lp[:, ROTATE] > prior.log_policy[:, s, ROTATE] + 1.0)
        # reading further back than the memory is refused
        with pytest.raises(ValueError, match="further back than the memory"):
            FeatureSet(names=(name,), memory=1)
    finally:
        FEATURES.pop(name, None)
    with pytest.raises(ValueError, match="unknown history fields"):
        register_feature("test_features_bad_lag", "x", uses=("u@4",))
    with pytest.raises(ValueError, match="unknown history fields"):
        register_feature("test_features_bad_lag", "x", uses=("mode@1",))
    with pytest.raises(ValueError, match="unknown history fields.*NAME@J=VALUE"):
        register_feature("test_features_bad_lag", "x", uses=("u@2=jump",))


def test_histories_that_differ_only_where_no_feature_reads_share_one_table() -> None:
    from server.engine.assist import Assistant

    name = "test_features_input_two_back_shared"
    _with_feature(name, ("u@2",))
    try:
        world = World(parse_map(MAP))
        prior = soft_values(world, beta=2.0)
        fs = FeatureSet(names=("fight", name), memory=3)
        model = UserModel(world, prior, features=fs, theta=[1.0, 2.0])
        tail = [(ROTATE, ROTATED, KEEP), (RIGHT, MOVED, SWITCH)]
        a = ctx_of([(LEFT, MOVED, KEEP), *tail], 3)
        b = ctx_of([(UP, WRONG_AXIS, KEEP), *tail], 3)  # differs 3 steps back only
        c = ctx_of([(LEFT, MOVED, KEEP), (DOWN, MOVED, KEEP), tail[1]], 3)  # 2 back
        ta = model.table(context_info(a), False)
        assert model.table(context_info(b), False) is ta
        assert model.tables_built == 1
        assert model.table(context_info(c), False) is not ta
        assert model.tables_built == 2
        # the effect 2 back and the action 2 back are not read either
        d = ctx_of([(LEFT, MOVED, KEEP), (ROTATE, ROTATED, SWITCH), tail[1]], 3)
        assert model.table(context_info(d), False) is ta
        # warm builds one table per distinct key: pending x u@2 (6 values), not per history
        n = model.warm()
        assert n == len(model.bound_features.histories()) == model.tables_built
        assert n <= 2 * 6
        # the rollout cache shares too, and stays exact: a fresh assistant agrees
        s = world.state(1, 1, MODE_H)
        belief = np.array([1.0])
        shared = Assistant(world, "learned", model=model, horizon=3)
        qa = shared.decide(s, a, RIGHT, MOVED, belief).q
        size = len(shared._cache)
        qb = shared.decide(s, b, RIGHT, MOVED, belief).q
        assert len(shared._cache) == size  # b's rollout was all cache hits
        fresh = Assistant(world, "learned", model=model, horizon=3)
        assert fresh.decide(s, b, RIGHT, MOVED, belief).q == qb == qa
    finally:
        FEATURES.pop(name, None)


@pytest.mark.parametrize(
    "uses",
    [
        ("pending",),
        ("u@2", "since"),
        ("effect@3", "action@2"),
        ("u@1", "u@2=rotate", "u@3=rotate"),
        ("u@2=rotate", "u@2", "effect@3=moved"),
        None,
    ],
)
def test_rollout_keys_are_closed_under_a_push_and_decide_the_history_key(
    uses: tuple[str, ...] | None,
) -> None:
    """Equal rollout keys stay equal after any step is pushed and give equal history
    keys: so caching the rollout on them is exact."""
    name = "test_features_rollout_key_probe"
    FEATURES.pop(name, None)
    register_feature(name, "probe", uses=uses)(_input_two_back)
    try:
        world = World(parse_map(MAP))
        bound = FeatureSet(names=(name,), memory=3).bind(
            world, soft_values(world, beta=2.0), takeover_values(world)
        )
        from server.engine.history import all_context_codes

        codes = all_context_codes(3)
        rng = np.random.default_rng(0)
        pick = rng.choice(len(codes), 400, replace=False)
        groups: dict[object, list[int]] = {}
        for c in (codes[i] for i in pick):
            groups.setdefault(bound.rollout_key(context_info(c)), []).append(c)
        for c in codes[:2000]:  # add histories that collide with the sample
            k = bound.rollout_key(context_info(c))
            if k in groups:
                groups[k].append(c)
        steps = [encode_step(u, e, a) for u in range(5) for e in range(4) for a in (0, 1)]
        pairs = 0
        for members in groups.values():
            for x in members[1:4]:
                y = members[0]
                pairs += 1
                for conf in (False, True):
                    assert bound.history_key(context_info(x), conf) == bound.history_key(
                        context_info(y), conf
                    )
                for st in steps[::3]:
                    assert bound.rollout_key(
                        context_info(push_context(x, st, 3))
                    ) == bound.rollout_key(context_info(push_context(y, st, 3)))
        assert pairs > 0 or uses is None
    finally:
        FEATURES.pop(name, None)
