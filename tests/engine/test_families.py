"""Feature families, their names, their keys and the bounded table cache (issue 12)."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.assist import Assistant
from server.engine.families import FAMILIES, expand_features, parse_feature_list
from server.engine.features import DEFAULT_FEATURES, default_features
from server.engine.featureset import FeatureSet
from server.engine.history import all_context_codes, context_info, encode_step, push_context
from server.engine.maps import MODE_H, parse_map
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
from tests.engine.test_features import MAP, ctx_of


def bound_of(names: tuple[str, ...], memory: int = 3):  # type: ignore[no-untyped-def]
    world = World(parse_map(MAP))
    prior = soft_values(world, beta=2.0)
    fs = FeatureSet(names=names, memory=memory)
    return world, prior, fs, fs.bind(world, prior, takeover_values(world))


def test_parse_feature_list_splits_outside_brackets() -> None:
    spec = "rotate, fight_x_u[j=1..3,u=rotate],tests.engine.test_features:rotate_on_slow"
    assert parse_feature_list(spec) == [
        "rotate",
        "fight_x_u[j=1..3,u=rotate]",
        "tests.engine.test_features:rotate_on_slow",
    ]
    for bad, why in (("a,,b", "empty item"), ("a,", "empty item"), ("f[j=1", "unbalanced")):
        with pytest.raises(ValueError, match=why):
            parse_feature_list(bad)


def test_a_family_expands_to_its_members_up_to_the_memory() -> None:
    assert expand_features(["fight_x_u[u=rotate]"], 2) == (
        "fight_x_u[j=1,u=rotate]",
        "fight_x_u[j=2,u=rotate]",
    )
    assert len(expand_features(["fight_x_effect"], 3)) == 3 * 4
    assert expand_features(["fight_x_action[j=2..3]"], 3) == (
        "fight_x_action[j=2,action=keep]",
        "fight_x_action[j=2,action=switch]",
        "fight_x_action[j=3,action=keep]",
        "fight_x_action[j=3,action=switch]",
    )
    # since counts inputs after the switch within the memory: 0..k-1
    assert expand_features(["fight_x_since"], 2) == ("fight_x_since[n=0]", "fight_x_since[n=1]")
    # default is the default set; duplicates keep the first place
    names = expand_features(["default", "rotate", "fight_x_cell"], 2)
    assert names == (*default_features(2), "fight_x_cell[cell=fast]", "fight_x_cell[cell=slow]")
    # the defaults at k = 3 less the member that reads 3 back
    assert default_features(2) == tuple(n for n in DEFAULT_FEATURES if "j=3" not in n)
    # every expansion is a valid feature set
    FeatureSet(names=expand_features([*FAMILIES], 3), memory=3)


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("fight_x_u[j=3,u=rotate]", "further back than the memory"),
        ("fight_x_u[u=jump]", "u may be left, right, up, down, rotate"),
        ("fight_x_u[k=1]", "not PARAM=VALUE with PARAM one of j, u"),
        ("fight_x_u[j=1,j=2]", "given twice"),
        ("fight_x_u[j=a..b]", "not a range"),
        ("no_such_thing", "unknown feature 'no_such_thing'.*families fight_x_u"),
    ],
)
def test_bad_family_names_say_what_is_valid(name: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        expand_features([name], 2)


def test_a_feature_set_lists_members_one_by_one_in_canonical_form() -> None:
    with pytest.raises(ValueError, match="names several features"):
        FeatureSet(names=("fight_x_u[u=rotate]",), memory=2)
    with pytest.raises(ValueError, match="write it as 'fight_x_u\\[j=1,u=rotate\\]'"):
        FeatureSet(names=("fight_x_u[u=rotate,j=1]",), memory=2)


def test_fight_x_u_reads_the_input_two_steps_back_on_a_hand_built_history() -> None:
    world, _, _, bound = bound_of(("fight_x_u[j=2,u=rotate]", "fight_x_effect[j=3,effect=moved]"))
    s = world.state(1, 1, MODE_H)
    # most recent last: LEFT (3 back), ROTATE (2 back), RIGHT then the system switched
    hist = [(LEFT, MOVED, KEEP), (ROTATE, ROTATED, KEEP), (RIGHT, MOVED, SWITCH)]
    F = bound.compute(s, ctx_of(hist, 3), False)  # (G, U, K)
    assert np.array_equal(F[0, :, 0], np.eye(5)[ROTATE])  # pending, ROTATE two back
    assert np.array_equal(F[0, :, 1], np.eye(5)[ROTATE])  # pending, moved three back
    # not pending (the user rotated after the switch): nothing
    rotated = [*hist[1:], (ROTATE, ROTATED, KEEP)]
    assert not bound.compute(s, ctx_of(rotated, 3), False).any()
    # pending, but two back was not ROTATE and three back did not move
    other = [(UP, WRONG_AXIS, KEEP), (DOWN, BLOCKED, KEEP), (RIGHT, MOVED, SWITCH)]
    assert not bound.compute(s, ctx_of(other, 3), False).any()


def test_members_share_tables_across_values_their_predicate_does_not_tell_apart() -> None:
    world, prior, fs, _ = bound_of(("fight", "fight_x_u[j=2,u=rotate]"))
    model = UserModel(world, prior, features=fs, theta=[1.0, 2.0])
    last = (RIGHT, MOVED, SWITCH)
    # the input two back is LEFT, UP or DOWN: "not ROTATE" for the member, one table
    t = {
        u: model.table(context_info(ctx_of([(u, MOVED, KEEP), last], 3)), False)
        for u in (LEFT, UP, DOWN)
    }
    assert t[LEFT] is t[UP] is t[DOWN]
    rot = model.table(context_info(ctx_of([(ROTATE, ROTATED, KEEP), last], 3)), False)
    assert rot is not t[LEFT]
    assert model.tables_built == 2
    # the whole model: pending x (ROTATE two back) -> 3 keys, not 2 x 6 x ...
    assert model.warm() == len(model.bound_features.histories()) == 3
    # a member declares that it tests the input two back against ROTATE
    assert model.bound_features.fields == ("pending",)  # fight's; the member is keyed


def test_a_plain_feature_may_read_only_whether_a_step_had_a_value() -> None:
    from server.engine.features import FEATURES, FeatureView, register_feature

    name = "test_families_rotated_two_back"

    @register_feature(name, "u is ROTATE when the input two back was ROTATE", uses=("u@2=rotate",))
    def _f(v: FeatureView):  # type: ignore[no-untyped-def]
        return np.eye(5)[ROTATE][None, None, :] * (v.info.u(2) == ROTATE)

    try:
        world, prior, fs, bound = bound_of((name,))
        assert bound.fields == ("u@2=rotate",)
        model = UserModel(world, prior, features=fs, theta=[1.5])
        tables = {
            u: model.table(context_info(ctx_of([(u, MOVED, KEEP), (UP, MOVED, KEEP)], 3)), False)
            for u in (LEFT, RIGHT, DOWN)
        }
        assert tables[LEFT] is tables[RIGHT] is tables[DOWN]
        assert model.warm() == 2  # rotated two back, or not
        # the rollout key keeps that test, not the input, of the step two back
        k1 = bound.rollout_key(context_info(ctx_of([(LEFT, MOVED, KEEP), (UP, MOVED, KEEP)], 3)))
        k2 = bound.rollout_key(context_info(ctx_of([(DOWN, BLOCKED, KEEP), (UP, MOVED, KEEP)], 3)))
        assert k1 == k2
    finally:
        FEATURES.pop(name, None)


@pytest.mark.parametrize(
    "names",
    [
        ("repeat", "fight_x_u[j=2,u=rotate]", "fight_x_u[j=3,u=rotate]"),
        ("fight_x_effect[j=3,effect=moved]", "fight_x_since[n=1]"),
        ("fight_x_action[j=2,action=switch]", "fight_x_cell[cell=slow]"),
    ],
)
def test_family_rollout_keys_are_closed_under_a_push(names: tuple[str, ...]) -> None:
    _, _, _, bound = bound_of(names)
    codes = all_context_codes(3)
    rng = np.random.default_rng(1)
    groups: dict[object, list[int]] = {}
    for i in rng.choice(len(codes), 3000, replace=False):
        c = codes[int(i)]
        groups.setdefault(bound.rollout_key(context_info(c)), []).append(c)
    steps = [encode_step(u, e, a) for u in range(5) for e in range(4) for a in (KEEP, SWITCH)]
    pairs = 0
    for members in groups.values():
        y = members[0]
        for x in members[1:3]:
            pairs += 1
            for conf in (False, True):
                assert bound.history_key(context_info(x), conf) == bound.history_key(
                    context_info(y), conf
                )
            for st in steps[::2]:
                kx = bound.rollout_key(context_info(push_context(x, st, 3)))
                assert kx == bound.rollout_key(context_info(push_context(y, st, 3)))
    assert pairs >= 20
    # the projection shares more than whole steps would
    assert len(groups) < 3000


def test_the_table_cache_is_bounded_lru_and_exact() -> None:
    world, prior, fs, _ = bound_of(("fight", "fight_x_u[j=2,u=rotate]", "fight_x_u[j=3,u=rotate]"))
    theta = [0.5, 1.0, -1.0]
    small = UserModel(world, prior, features=fs, theta=theta, max_tables=2)
    full = UserModel(world, prior, features=fs, theta=theta)
    hs = full.bound_features.histories()
    assert len(hs) > 2
    assert small.warm() == 2  # warm stops at the bound
    for info, conf in hs:  # each use past the bound evicts the least recently used
        assert np.array_equal(small.table(info, conf), full.table(info, conf))
        assert len(small._tables) <= 2
    assert small.tables_built == len(hs)
    # the assistant's rollout is the same with a small cache as with a full one
    s = world.state(1, 1, MODE_H)
    ctx = ctx_of([(ROTATE, ROTATED, KEEP), (UP, WRONG_AXIS, KEEP)], 3)
    belief = np.array([1.0])
    q_small = Assistant(world, "learned", model=small, horizon=3).decide(
        s, ctx, RIGHT, MOVED, belief
    )
    q_full = Assistant(world, "learned", model=full, horizon=3).decide(s, ctx, RIGHT, MOVED, belief)
    assert q_small == q_full
    with pytest.raises(ValueError, match="max_tables"):
        UserModel(world, prior, features=fs, max_tables=0)


def _two_back_probe(view):  # type: ignore[no-untyped-def]
    """u is ROTATE when the input two back was ROTATE (named as module:function below)."""
    return np.eye(5)[ROTATE][None, None, :] * (view.info.u(2) == ROTATE)


def test_module_function_keeps_the_fields_its_decorator_or_attribute_declared() -> None:
    from server.engine.features import FEATURES, register_feature

    ref = f"{__name__}:_two_back_probe"
    # undeclared: it may read anything, so every history of up to k steps is its own key
    _, _, _, bound = bound_of((ref,))
    assert bound.fields[-1] == "confident"
    assert "u@3" in bound.fields
    register_feature("test_families_probe", "probe", uses=("u@2=rotate",))(_two_back_probe)
    try:
        _, _, _, bound = bound_of((ref,))
        assert bound.fields == ("u@2=rotate",)  # the decorator's, under the module:function name
    finally:
        FEATURES.pop("test_families_probe")
    _two_back_probe.uses = ("u@2",)  # type: ignore[attr-defined]
    try:
        _, _, _, bound = bound_of((ref,))
        assert bound.fields == ("u@2",)
    finally:
        del _two_back_probe.uses  # type: ignore[attr-defined]
