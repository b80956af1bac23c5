"""Goal inference (ALGORITHMS.md section 3), the user model p_kl and the MaxEnt fit of p_me
(section 2)."""

from __future__ import annotations

import math
from unittest import mock

import hypothesis
import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from server.engine.assist import Assistant
from server.engine.episode import run_episode
from server.engine.featureset import FeatureSet
from server.engine.history import encode_step, push_context
from server.engine.maps import load_map, parse_map
from server.engine.predictor import (
    MAX_BELIEF,
    MaxEntPrior,
    UserModel,
    _update_belief_arrays,
    clip_belief,
    uniform_belief,
    update_belief,
)
from server.engine.users import BoltzmannUser
from server.engine.values import soft_values
from server.engine.world import MOVED, RIGHT, ROTATE, ROTATED, SWITCH, World

# 7x7 with slow patches on every route: time and input counts are not collinear, so beta
# and the time weight are separately identified.
SLOW_MAP = """\
1..~..2
.~~~~~.
.~...~.
~~.S.~~
.~...~.
.~~~~~.
3..~..4
"""


def test_posterior_concentrates_on_the_true_goal() -> None:
    """On ``corridors`` every goal has its own corridor. (Not on ``open``: goal 3 lies on
    an optimal route to goal 2, so a user bound for 3 reaches it with the belief 50/50.)"""
    world = World(load_map("corridors"))
    beta = 3.0
    model = UserModel(world, soft_values(world, beta=beta))
    assistant = Assistant(world, "direct")
    rng = np.random.default_rng(7)
    hits, final = 0, []
    n = 24
    for i in range(n):
        goal = i % world.n_goals
        log = run_episode(world, BoltzmannUser(beta=beta), goal, assistant, model, rng)
        assert log.reached
        b = log.beliefs[-1]
        hits += int(np.argmax(b) == goal)
        final.append(b[goal])
        # the belief is uniform before the first input and a distribution throughout
        assert np.allclose(log.beliefs[0], 1.0 / world.n_goals)
        assert np.allclose(log.beliefs.sum(axis=1), 1.0)
    assert hits >= 0.9 * n  # 24 of 24 with this seed
    assert float(np.mean(final)) > 0.8


def test_clip_belief_caps_and_spreads_the_excess() -> None:
    b = np.array([0.999, 0.0008, 0.0002])
    c = clip_belief(b)
    assert c[0] == pytest.approx(MAX_BELIEF)
    assert c.sum() == pytest.approx(1.0)
    # the excess goes to the others in proportion to their mass
    assert c[1] / c[2] == pytest.approx(4.0)
    # no mass at all elsewhere: spread evenly
    c = clip_belief(np.array([1.0, 0.0, 0.0]))
    assert np.allclose(c, [0.99, 0.005, 0.005])
    # below the cap: unchanged, and a copy
    b = np.array([0.5, 0.3, 0.2])
    c = clip_belief(b)
    assert np.array_equal(c, b)
    assert c is not b
    assert clip_belief(np.array([1.0]))[0] == 1.0  # a single goal cannot be spread
    assert clip_belief(np.array([0.98, 0.02]), max_prob=0.9)[0] == pytest.approx(0.9)


def test_stored_belief_stays_clipped_and_a_wrong_belief_recovers() -> None:
    b = uniform_belief(3)
    for _ in range(1000):
        b = update_belief(b, np.array([0.0, -5.0, -5.0]))
        assert b.max() <= MAX_BELIEF + 1e-12
        assert b.sum() == pytest.approx(1.0)
    assert int(np.argmax(b)) == 0
    assert b[0] == pytest.approx(MAX_BELIEF)
    # evidence now points at goal 1: with the clip it takes two steps to switch the
    # argmax (without it, 1000 steps of -5 would need 1000 steps back)
    b = update_belief(b, np.array([-5.0, 0.0, -5.0]))
    assert b[1] > 0.4
    b = update_belief(b, np.array([-5.0, 0.0, -5.0]))
    assert int(np.argmax(b)) == 1
    for _ in range(2):
        b = update_belief(b, np.array([-5.0, 0.0, -5.0]))
    assert b[1] == pytest.approx(MAX_BELIEF)


def test_update_belief_is_bayes_below_the_cap() -> None:
    b = np.array([0.5, 0.3, 0.2])
    lik = np.array([0.2, 0.5, 0.3])
    out = update_belief(b, np.log(lik))
    want = b * lik / np.sum(b * lik)
    assert np.allclose(out, want)


_PROBS = st.one_of(
    st.just(0.0),
    st.floats(1e-300, 1.0),
    st.floats(0.0, 1.0, allow_subnormal=True),
)
_LOGLIKS = st.one_of(st.floats(-60.0, 0.0), st.just(-math.inf), st.floats(-1e-12, 0.0))


def _libm_log(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.log`` with libm's ``log`` (what ``math.log`` calls) for every element."""
    inf, nan = math.inf, math.nan
    return np.array(
        [math.log(v) if v > 0.0 else -inf if v == 0.0 else nan for v in np.ravel(x).tolist()]
    ).reshape(np.shape(x))


def _libm_exp(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([math.exp(v) for v in np.ravel(x).tolist()]).reshape(np.shape(x))


def _draw_update(
    data: st.DataObject, goals: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_] | None, float]:
    belief = np.array(data.draw(st.lists(_PROBS, min_size=goals, max_size=goals)))
    hypothesis.assume(belief.sum() > 0)
    loglik = np.array(data.draw(st.lists(_LOGLIKS, min_size=goals, max_size=goals)))
    excluded = data.draw(
        st.none() | st.lists(st.booleans(), min_size=goals, max_size=goals).map(np.array)
    )
    max_prob = data.draw(st.sampled_from([MAX_BELIEF, 0.5, 0.9, 1.0]))
    return belief, loglik, excluded, max_prob


@hypothesis_settings(max_examples=600, deadline=None)
@given(data=st.data(), goals=st.integers(1, 7))
def test_update_belief_on_lists_is_the_numpy_update_to_the_bit_given_the_same_log_and_exp(
    data: st.DataObject, goals: int
) -> None:
    """The list version (below eight goals, once per live key) does the numpy version's
    arithmetic in the same order: with libm's log and exp inside both, the floats are
    the same to the bit, for any belief (zeros included, not normalised), any
    log-likelihood (-inf included), any exclusion, any cap. (numpy's own log and exp
    are libm's on some CPUs and its own AVX-512 code on others; the next test bounds
    that difference.)"""
    belief, loglik, excluded, max_prob = _draw_update(data, goals)
    with mock.patch.object(np, "log", _libm_log), mock.patch.object(np, "exp", _libm_exp):
        want = _update_belief_arrays(belief, loglik, excluded=excluded, max_prob=max_prob)
    got = update_belief(belief, loglik, excluded=excluded, max_prob=max_prob)
    assert got.dtype == np.float64
    assert got.shape == want.shape
    assert got.tobytes() == want.tobytes(), (got.tolist(), want.tolist())


@hypothesis_settings(max_examples=600, deadline=None)
@given(data=st.data(), goals=st.integers(1, 9))
def test_update_belief_on_lists_is_numpy_s_own_update_to_a_few_ulps(
    data: st.DataObject, goals: int
) -> None:
    """Against numpy's own log and exp, whichever this CPU gets: the same zeros, the
    same cap, and every probability within 1e-12 relative (an ulp of a log-belief
    near -700 is 1e-13 of the probability); from eight goals on, the same code."""
    belief, loglik, excluded, max_prob = _draw_update(data, goals)
    with np.errstate(divide="ignore", invalid="ignore"):
        want = _update_belief_arrays(belief, loglik, excluded=excluded, max_prob=max_prob)
    got = update_belief(belief, loglik, excluded=excluded, max_prob=max_prob)
    assert got.shape == want.shape
    if excluded is not None:
        assert (got[excluded] == 0.0).all() or excluded.all()
    assert np.allclose(got, want, rtol=1e-12, atol=1e-300), (got.tolist(), want.tolist())
    if goals >= 8:
        assert got.tobytes() == want.tobytes()


def test_excluded_goals_get_zero_and_stay_zero() -> None:
    b = uniform_belief(3)
    excluded = np.array([False, False, True])
    b = update_belief(b, np.array([0.0, -1.0, 3.0]), excluded=excluded)
    assert b[2] == 0.0
    assert b.sum() == pytest.approx(1.0)
    assert b[0] > b[1]
    for _ in range(200):  # later updates without the mask never revive it, even the clip
        b = update_belief(b, np.array([0.0, -4.0, 10.0]))
        assert b[2] == 0.0
    assert b[0] == pytest.approx(MAX_BELIEF)
    assert b[1] == pytest.approx(1 - MAX_BELIEF)
    # one live goal left: it takes everything (the clip needs two goals to spread over)
    b2 = update_belief(np.array([0.5, 0.5]), np.zeros(2), excluded=np.array([True, False]))
    assert np.array_equal(b2, [0.0, 1.0])
    # every goal ruled out: fall back to uniform over all
    b3 = update_belief(np.array([0.5, 0.5]), np.zeros(2), excluded=np.array([True, True]))
    assert np.allclose(b3, [0.5, 0.5])


def test_user_model_with_zero_theta_is_exactly_the_prior() -> None:
    world = World(load_map("open"))
    prior = soft_values(world, beta=2.0)
    features = FeatureSet()
    for theta in (None, np.zeros(features.size)):
        model = UserModel(world, prior, features=features, theta=theta)
        assert model.is_prior
        ctx = push_context(0, encode_step(RIGHT, MOVED, SWITCH), features.memory)
        for s in (world.start_state, 0, 17, world.n_states - 1):
            for c in (0, ctx):
                for conf in (False, True):
                    assert np.array_equal(model.log_probs(s, c, conf), prior.log_policy[:, s, :])


def test_user_model_tilts_the_prior_and_normalises() -> None:
    world = World(load_map("swamps"))
    prior = soft_values(world, beta=2.0)
    features = FeatureSet()
    rng = np.random.default_rng(3)
    theta = rng.normal(0.0, 1.5, size=features.size)
    model = UserModel(world, prior, features=features, theta=theta)
    assert not model.is_prior
    bound = model.bound_features
    ctxs = [
        0,
        push_context(0, encode_step(RIGHT, MOVED, SWITCH), 2),
        push_context(0, encode_step(ROTATE, ROTATED, 0), 2),
    ]
    for s in rng.choice(np.flatnonzero(world.valid & (world.goal_at < 0)), size=20):
        for ctx in ctxs:
            for conf in (False, True):
                lp = model.log_probs(int(s), ctx, conf)
                assert lp.shape == (world.n_goals, 5)
                assert np.allclose(np.exp(lp).sum(axis=1), 1.0, atol=1e-12)
                # exactly the exponential tilt of section 5
                z = prior.log_policy[:, s, :] + bound.compute(int(s), ctx, conf) @ theta
                want = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
                assert np.allclose(lp, want, atol=1e-10)
    s = world.start_state
    assert not np.allclose(model.log_probs(s, 0, False), prior.log_policy[:, s, :])


def test_user_model_rejects_bad_theta() -> None:
    world = World(load_map("tiny"))
    prior = soft_values(world)
    with pytest.raises(ValueError, match="theta must have shape"):
        UserModel(world, prior, theta=np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        UserModel(world, prior, theta=np.full(FeatureSet().size, np.nan))


def direct_teleop_data(
    world: World, beta: float, n_episodes: int, seed: int
) -> tuple[list[int], list[int], list[int]]:
    model = UserModel(world, soft_values(world, beta=beta))
    assistant = Assistant(world, "direct")
    rng = np.random.default_rng(seed)
    states: list[int] = []
    inputs: list[int] = []
    goals: list[int] = []
    user = BoltzmannUser(beta=beta)
    for i in range(n_episodes):
        log = run_episode(world, user, i % world.n_goals, assistant, model, rng)
        assert log.reached
        states += log.states.tolist()
        inputs += log.inputs.tolist()
        goals += [log.goal] * log.n_steps
    return states, inputs, goals


def test_maxent_fit_recovers_beta_on_a_map_with_slow_cells() -> None:
    """Only beta * w_time and beta * w_input are identified; with w_input pinned to the
    world's (1) the fit must report beta ~ 3 and w_time ~ 1 for a beta = 3 user."""
    world = World(parse_map(SLOW_MAP))
    s, u, g = direct_teleop_data(world, 3.0, n_episodes=400, seed=11)
    assert len(s) > 2500
    fit = MaxEntPrior().fit(world, s, u, g)
    assert fit.beta_ == pytest.approx(3.0, rel=0.15)
    assert fit.w_time_ == pytest.approx(1.0, rel=0.15)
    assert fit.w_input_ == world.config.w_input
    # the fitted values are the soft values at the fitted parameters
    assert fit.values_.beta == pytest.approx(fit.beta_)
    # and the fit is a maximum: the likelihood at beta = 1 (the default) is worse
    keys = (np.asarray(g), np.asarray(s), np.asarray(u))
    nll_fit = -float(np.mean(fit.values_.log_policy[keys]))
    nll_default = -float(np.mean(soft_values(world, beta=1.0).log_policy[keys]))
    assert nll_fit == pytest.approx(fit.nll_, rel=1e-6)
    assert nll_fit < nll_default - 0.05


def test_maxent_fit_with_no_data_keeps_the_defaults() -> None:
    world = World(parse_map(SLOW_MAP))
    fit = MaxEntPrior().fit(world, [], [], [])
    assert fit.beta_ == 1.0
    assert fit.w_time_ == world.config.w_time
    assert fit.w_input_ == world.config.w_input
    assert np.isnan(fit.nll_)
    assert fit.n_steps_ == 0
    assert np.array_equal(fit.values_.V, soft_values(world, beta=1.0).V)
    assert MaxEntPrior(beta=2.5).fit(world, [], [], []).beta_ == 2.5


def test_maxent_fit_rejects_ragged_data() -> None:
    world = World(load_map("tiny"))
    with pytest.raises(ValueError, match="one length"):
        MaxEntPrior().fit(world, [0, 1], [0], [0, 0])


def test_clip_survives_a_subnormal_remainder() -> None:
    """The rest of the mass can be ~1e-320 after a long run of evidence; scaling it up
    must not overflow to inf (0 * inf = NaN) - seen in a simulation before the fix."""
    from server.engine.predictor import clip_belief

    b = np.array([1.0, 1e-320, 0.0, 0.0])
    out = clip_belief(b)
    assert np.all(np.isfinite(out))
    assert out[0] == 0.99
    assert out.sum() == pytest.approx(1.0)


def test_a_joint_fit_over_two_maps_recovers_beta_and_matches_the_pooled_likelihood() -> None:
    """Practice rounds cycle through a study's maps: one (beta, w_time) fits them all."""
    slow, other = World(parse_map(SLOW_MAP)), World(load_map("swamps"))
    data_slow = direct_teleop_data(slow, 3.0, n_episodes=200, seed=12)
    data_other = direct_teleop_data(other, 3.0, n_episodes=60, seed=13)
    fit = MaxEntPrior().fit_many([(slow, *data_slow), (other, *data_other)])
    assert fit.n_steps_ == len(data_slow[0]) + len(data_other[0])
    assert fit.beta_ == pytest.approx(3.0, rel=0.15)
    # nll_ is the mean over all steps of both maps at the fitted parameters
    total = 0.0
    for world, (s, u, g) in ((slow, data_slow), (other, data_other)):
        sv = soft_values(world, beta=fit.beta_, w_time=fit.w_time_)
        total -= float(np.sum(sv.log_policy[np.asarray(g), np.asarray(s), np.asarray(u)]))
    assert fit.nll_ == pytest.approx(total / fit.n_steps_, rel=1e-6)
    # a map with no data adds nothing
    alone = MaxEntPrior().fit_many([(slow, *data_slow), (other, [], [], [])])
    single = MaxEntPrior().fit(slow, *data_slow)
    assert alone.beta_ == pytest.approx(single.beta_, rel=1e-6)


@pytest.mark.parametrize(
    ("states", "inputs", "goals", "message"),
    [
        ([10**6], [0], [0], "state is outside"),
        ([0], [7], [0], "input is outside"),
        ([0], [0], [9], "goal is outside"),
    ],
)
def test_a_joint_fit_names_data_outside_the_map(
    states: list[int], inputs: list[int], goals: list[int], message: str
) -> None:
    world = World(parse_map(SLOW_MAP))
    with pytest.raises(ValueError, match=message):
        MaxEntPrior().fit_many([(world, states, inputs, goals)])
