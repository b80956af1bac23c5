"""Minimum cross-entropy learning of the user model (ALGORITHMS.md section 5)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.special import log_softmax

from server.engine.learn import MinCrossEntropy, TiltData, nll, objective, tilted_log_probs

U = 5


def random_data(rng: np.random.Generator, R: int = 50, K: int = 4, max_count: int = 4) -> TiltData:
    logp0 = log_softmax(rng.normal(0.0, 1.0, size=(R, U)), axis=1)
    F = np.concatenate(
        [
            rng.normal(0.0, 1.0, size=(R, U, K - 1)),
            (rng.random((R, U, 1)) < 0.3).astype(float),
        ],
        axis=2,
    )
    counts = rng.integers(0, max_count + 1, size=(R, U)).astype(float)
    counts[0, 0] += 1.0  # never all zero
    return TiltData(logp0, F, counts, np.arange(R) % 3)


def sample_steps(
    rng: np.random.Generator, theta: NDArray[np.float64], n: int, n_groups: int = 8
) -> TiltData:
    """n steps, one row each: random prior, a binary, a continuous and a one-hot feature,
    the input drawn from the tilted prior with weights ``theta``."""
    logp0 = log_softmax(rng.normal(0.0, 1.0, size=(n, U)), axis=1)
    F = np.empty((n, U, theta.size))
    F[:, :, 0] = rng.random((n, U)) < 0.3
    F[:, :, 1] = rng.normal(0.0, 1.0, size=(n, U))
    F[:, :, 2:] = 0.0
    F[:, U - 1, 2:] = 1.0  # "u is the last input", like `rotate`
    if theta.size > 3:
        F[:, :, 3:] = rng.normal(0.0, 1.0, size=(n, U, theta.size - 3))
    p = np.exp(tilted_log_probs(theta, logp0, F))
    c = p.cumsum(axis=1)
    y = np.minimum((rng.random((n, 1)) < c).argmax(axis=1), U - 1)
    return TiltData.from_steps(logp0, F, y, rng.integers(0, n_groups, size=n))


@pytest.mark.parametrize("lam", [0.0, 0.1])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradient_matches_central_finite_differences(lam: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    data = random_data(rng)
    theta = rng.normal(0.0, 0.7, size=data.n_features)
    f, g = objective(theta, data, lam)
    h = 1e-5
    fd = np.empty_like(theta)
    for k in range(theta.size):
        e = np.zeros_like(theta)
        e[k] = h
        fd[k] = (objective(theta + e, data, lam)[0] - objective(theta - e, data, lam)[0]) / (2 * h)
    assert np.linalg.norm(g - fd) < 1e-6 * np.linalg.norm(g)
    # the value is the penalised mean negative log-likelihood
    assert f == pytest.approx(nll(theta, data) + 0.5 * lam * float(theta @ theta), rel=1e-12)


def test_objective_value_by_hand() -> None:
    logp0 = np.log(np.array([[0.5, 0.2, 0.1, 0.1, 0.1]]))
    F = np.zeros((1, U, 1))
    F[0, 4, 0] = 1.0
    counts = np.array([[0.0, 0.0, 0.0, 0.0, 2.0]])
    data = TiltData(logp0, F, counts, np.zeros(1, np.intp))
    theta = np.array([np.log(3.0)])
    # p(4) = 0.3 / (0.9 + 0.3) = 0.25
    f, g = objective(theta, data, 0.0)
    assert f == pytest.approx(-np.log(0.25))
    # d(-ll)/d theta = E_p[F] - F(observed) = 0.25 - 1
    assert g[0] == pytest.approx(-0.75)


def test_zero_theta_gives_the_normalised_prior() -> None:
    rng = np.random.default_rng(4)
    raw = rng.normal(0.0, 2.0, size=(30, U))  # not normalised
    F = rng.normal(size=(30, U, 3))
    out = tilted_log_probs(np.zeros(3), raw, F)
    assert np.allclose(out, log_softmax(raw, axis=1), atol=1e-13)
    assert not np.allclose(tilted_log_probs(np.array([0.3, 0.0, 0.0]), raw, F), out)
    # and a normalised prior comes back unchanged
    lp = log_softmax(raw, axis=1)
    assert np.allclose(tilted_log_probs(np.zeros(3), lp, F), lp, atol=1e-13)


@pytest.mark.parametrize("standardize", [True, False])
def test_feature_expectations_match_the_data_as_lambda_goes_to_zero(standardize: bool) -> None:
    rng = np.random.default_rng(5)
    data = random_data(rng, R=60, K=4)
    theta = MinCrossEntropy(standardize=standardize).fit_lambda(data, 1e-10)
    p = np.exp(tilted_log_probs(theta, data.logp0, data.F))
    n_r = data.counts.sum(axis=1)
    model = np.einsum("r,ru,ruk->k", n_r, p, data.F)
    empirical = np.einsum("ru,ruk->k", data.counts, data.F)
    assert np.all(np.abs(model - empirical) <= 1e-5 * np.abs(empirical))
    # not trivially: the prior alone does not match them
    p0 = np.exp(tilted_log_probs(np.zeros(4), data.logp0, data.F))
    prior = np.einsum("r,ru,ruk->k", n_r, p0, data.F)
    assert np.max(np.abs(prior - empirical) / np.abs(empirical)) > 1e-2


def test_recovers_a_known_theta() -> None:
    """50,000 steps drawn from theta = [0.8, -1.2, 0.5]; the fit at a tiny lambda must be
    within 0.05 of it in every coordinate. The tolerance is about 4 standard errors: the
    standard errors, from the inverse Fisher information at the true theta (computed
    below), are 0.007-0.013 here, so an honest maximum-likelihood estimate misses by more
    than 0.05 with probability ~1e-4 (over ten seeds the largest miss was 0.022), while a
    wrong gradient, a wrong feature scale or a sign error misses by far more."""
    rng = np.random.default_rng(12345)
    theta = np.array([0.8, -1.2, 0.5])
    data = sample_steps(rng, theta, 50_000)
    fit = MinCrossEntropy(lambdas=(1e-8,)).fit(data)
    assert fit.lambda_ == 1e-8
    assert fit.converged_
    # the standard errors the tolerance is based on
    p = np.exp(tilted_log_probs(theta, data.logp0, data.F))
    mean = np.einsum("ru,ruk->rk", p, data.F)
    dev = data.F - mean[:, None, :]
    fisher = np.einsum("ru,ruk,rul->kl", p, dev, dev)
    se = np.sqrt(np.diag(np.linalg.inv(fisher)))
    assert np.all(se < 0.05 / 3.5)
    assert np.max(np.abs(fit.theta_ - theta)) < 0.05
    # the fitted model explains the data better than the prior
    assert fit.train_nll_ < nll(np.zeros(3), data) - 0.05


def test_lambda_selection_prefers_more_shrinkage_on_noise() -> None:
    lambdas = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
    chosen = {}
    for kind, theta in [
        ("noise", np.zeros(6)),
        ("signal", np.array([0.8, -1.2, 0.5, 0.6, -0.4, 0.3])),
    ]:
        rng = np.random.default_rng(21)
        data = sample_steps(rng, theta, 3000, n_groups=8)
        fit = MinCrossEntropy(lambdas=lambdas, n_folds=4).fit(data)
        assert set(fit.cv_nll_) == set(lambdas)
        assert all(np.isfinite(v) for v in fit.cv_nll_.values())
        assert fit.lambda_ == min(lambdas, key=lambda k: fit.cv_nll_[k])
        chosen[kind] = fit.lambda_
        if kind == "noise":
            assert np.max(np.abs(fit.theta_)) < 0.1
    assert chosen["noise"] > chosen["signal"]
    assert chosen["noise"] == max(lambdas)
    assert chosen["signal"] <= 1e-3


def test_one_fold_uses_the_middle_lambda() -> None:
    rng = np.random.default_rng(2)
    data = sample_steps(rng, np.array([0.5, 0.0, 0.0]), 400, n_groups=1)
    fit = MinCrossEntropy(lambdas=(1e-4, 1e-2, 1.0)).fit(data)
    assert fit.lambda_ == 1e-2
    assert fit.cv_nll_ == {}


def test_larger_lambda_shrinks_theta() -> None:
    rng = np.random.default_rng(8)
    data = sample_steps(rng, np.array([0.8, -1.2, 0.5]), 5000)
    est = MinCrossEntropy()
    norms = [float(np.linalg.norm(est.fit_lambda(data, lam))) for lam in (1e-6, 1e-2, 1e-1, 1.0)]
    assert all(a > b for a, b in zip(norms, norms[1:], strict=False))


def test_no_data_gives_the_prior() -> None:
    data = TiltData(np.zeros((0, U)), np.zeros((0, U, 2)), np.zeros((0, U)), np.zeros(0, np.intp))
    fit = MinCrossEntropy().fit(data)
    assert np.array_equal(fit.theta_, np.zeros(2))
    assert np.isnan(nll(np.zeros(2), data))


def test_tilt_data_validation() -> None:
    R = 3
    lp = np.zeros((R, U))
    F = np.zeros((R, U, 2))
    c = np.ones((R, U))
    g = np.zeros(R, np.intp)
    with pytest.raises(ValueError, match=r"F must have shape \(3, 5, K\)"):
        TiltData(lp, np.zeros((R, U)), c, g)
    with pytest.raises(ValueError, match=r"F must have shape"):
        TiltData(lp, np.zeros((R, 4, 2)), c, g)
    with pytest.raises(ValueError, match=r"counts must have shape \(3, 5\)"):
        TiltData(lp, F, np.ones((R, 4)), g)
    with pytest.raises(ValueError, match=r"group must have shape \(3,\)"):
        TiltData(lp, F, c, np.zeros(R + 1, np.intp))
    bad = c.copy()
    bad[1, 2] = -1.0
    with pytest.raises(ValueError, match="counts must be >= 0"):
        TiltData(lp, F, bad, g)
    ok = TiltData(lp, F, c, g)
    assert ok.n_features == 2
    assert ok.n_steps == 15.0
    assert ok.subset(np.array([True, False, True])).n_steps == 10.0


def test_from_steps_builds_one_hot_counts() -> None:
    lp = np.zeros((3, U))
    F = np.zeros((3, U, 1))
    d = TiltData.from_steps(lp, F, [4, 0, 4], group=[0, 1, 1])
    assert np.array_equal(d.counts, [[0, 0, 0, 0, 1], [1, 0, 0, 0, 0], [0, 0, 0, 0, 1]])
    assert np.array_equal(d.group, [0, 1, 1])
    assert np.array_equal(TiltData.from_steps(lp, F, [1, 1, 1]).group, [0, 0, 0])


def test_merged_rows_give_the_same_theta_as_one_row_per_step() -> None:
    rng = np.random.default_rng(9)
    R, K = 12, 3
    logp0 = log_softmax(rng.normal(size=(R, U)), axis=1)
    F = rng.normal(size=(R, U, K))
    theta = np.array([0.7, -0.5, 0.2])
    p = np.exp(tilted_log_probs(theta, logp0, F))
    visits = rng.integers(20, 80, size=R)
    rows = np.repeat(np.arange(R), visits)
    y = np.array([rng.choice(U, p=p[r]) for r in rows])
    per_step = TiltData.from_steps(logp0[rows], F[rows], y)
    counts = np.zeros((R, U))
    np.add.at(counts, (rows, y), 1.0)
    merged = TiltData(logp0, F, counts, np.zeros(R, np.intp))
    assert merged.n_steps == per_step.n_steps
    est = MinCrossEntropy()
    for lam in (1e-6, 1e-2):
        a = est.fit_lambda(per_step, lam)
        b = est.fit_lambda(merged, lam)
        assert np.allclose(a, b, atol=1e-6)
        assert nll(a, per_step) == pytest.approx(nll(b, merged), rel=1e-9)
    f1, g1 = objective(theta, per_step, 0.1)
    f2, g2 = objective(theta, merged, 0.1)
    assert f1 == pytest.approx(f2, rel=1e-12)
    assert np.allclose(g1, g2, atol=1e-12)
