"""Minimum cross-entropy learning of the user model during assistance (section 5).

The data are rows r with the prior's log-probabilities ``logp0[r, u]``, features
``F[r, u, k]`` and counts ``counts[r, u]`` of how often input u was seen in that exact
context (identical contexts are merged: a discrete world repeats them a lot, which is
what makes a million steps cheap). The dual of ``min KL(p || p_me)`` subject to
L2-relaxed feature matching is the penalised conditional log-likelihood

    L(theta) = (1/N) sum_r sum_u counts[r,u] (theta . F[r,u] - log Z_r(theta)) - lam/2 |theta|^2

maximised by L-BFGS with its analytic gradient, on standardised features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

__all__ = ["DEFAULT_LAMBDAS", "MinCrossEntropy", "TiltData", "nll", "objective", "tilted_log_probs"]

DEFAULT_LAMBDAS: tuple[float, ...] = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1)


@dataclass(frozen=True)
class TiltData:
    """``logp0 (R, U)``, ``F (R, U, K)``, ``counts (R, U)``, ``group (R,)``: the episode
    fold each row came from (rows are merged within a fold only)."""

    logp0: NDArray[np.float64]
    F: NDArray[np.float64]
    counts: NDArray[np.float64]
    group: NDArray[np.intp]

    def __post_init__(self) -> None:
        R, U = self.logp0.shape
        if self.F.ndim != 3 or self.F.shape[:2] != (R, U):
            raise ValueError(f"F must have shape ({R}, {U}, K), got {self.F.shape}")
        if self.counts.shape != (R, U):
            raise ValueError(f"counts must have shape ({R}, {U}), got {self.counts.shape}")
        if self.group.shape != (R,):
            raise ValueError(f"group must have shape ({R},), got {self.group.shape}")
        if np.any(self.counts < 0):
            raise ValueError("counts must be >= 0")

    @property
    def n_features(self) -> int:
        return int(self.F.shape[2])

    @property
    def n_steps(self) -> float:
        return float(self.counts.sum())

    def subset(self, mask: NDArray[np.bool_]) -> TiltData:
        return TiltData(self.logp0[mask], self.F[mask], self.counts[mask], self.group[mask])

    @classmethod
    def from_steps(
        cls, logp0: ArrayLike, F: ArrayLike, inputs: ArrayLike, group: ArrayLike | None = None
    ) -> TiltData:
        """One row per step (no merging): inputs[r] is the observed input."""
        lp = np.asarray(logp0, float)
        y = np.asarray(inputs, np.intp)
        counts = np.zeros_like(lp)
        counts[np.arange(y.size), y] = 1.0
        g = np.zeros(y.size, np.intp) if group is None else np.asarray(group, np.intp)
        return cls(lp, np.asarray(F, float), counts, g)


def tilted_log_probs(
    theta: NDArray[np.float64], logp0: NDArray[np.float64], F: NDArray[np.float64]
) -> NDArray[np.float64]:
    """log p_kl[r, u] = logp0 + F theta - log Z."""
    z: NDArray[np.float64] = logp0 + F @ theta
    m = z.max(axis=1, keepdims=True)
    out: NDArray[np.float64] = z - (m + np.log(np.exp(z - m).sum(axis=1, keepdims=True)))
    return out


def objective(
    theta: NDArray[np.float64], data: TiltData, lam: float
) -> tuple[float, NDArray[np.float64]]:
    """Negative penalised mean log-likelihood and its gradient (to minimise)."""
    return _Prepared(data)(theta, lam)


class _Prepared:
    """The data laid out for BLAS: F as (R*U, K), the empirical feature sum computed once."""

    def __init__(self, data: TiltData) -> None:
        R, U, K = data.F.shape
        self.shape = (R, U)
        self.logp0 = data.logp0
        self.F2 = np.ascontiguousarray(data.F.reshape(R * U, K))
        self.counts = data.counts
        self.tot = data.counts.sum(axis=1)
        self.n = float(self.tot.sum())
        self.emp = data.counts.reshape(-1) @ self.F2

    def __call__(self, theta: NDArray[np.float64], lam: float) -> tuple[float, NDArray[np.float64]]:
        z = self.logp0 + (self.F2 @ theta).reshape(self.shape)
        m = z.max(axis=1, keepdims=True)
        e = np.exp(z - m)
        se = e.sum(axis=1, keepdims=True)
        logp = z - m - np.log(se)
        ll = float(np.sum(self.counts * logp)) / self.n
        expct = ((self.tot[:, None] / se) * e).reshape(-1) @ self.F2
        f = -ll + 0.5 * lam * float(theta @ theta)
        g: NDArray[np.float64] = -(self.emp - expct) / self.n + lam * theta
        return f, g


def nll(theta: NDArray[np.float64], data: TiltData) -> float:
    """Mean negative log-likelihood per step (nats)."""
    if data.n_steps == 0:
        return float("nan")
    logp = tilted_log_probs(theta, data.logp0, data.F)
    return -float(np.sum(data.counts * logp)) / data.n_steps


class MinCrossEntropy:
    """Estimator of theta for p_kl. ``lambdas``: the L2 grid; the value is chosen by
    held-out NLL over ``group`` folds (groups are episodes or sets of episodes).

    After ``fit``: ``theta_`` (in raw feature units), ``lambda_``, ``cv_nll_``
    (lambda -> mean held-out NLL), ``scale_`` (feature standard deviations used),
    ``train_nll_``, ``n_steps_``, ``converged_``.
    """

    def __init__(
        self,
        *,
        lambdas: tuple[float, ...] = DEFAULT_LAMBDAS,
        n_folds: int = 4,
        standardize: bool = True,
        max_iter: int = 500,
        tol: float = 1e-10,
    ) -> None:
        self.lambdas = lambdas
        self.n_folds = n_folds
        self.standardize = standardize
        self.max_iter = max_iter
        self.tol = tol

    def _scale(self, data: TiltData) -> NDArray[np.float64]:
        K = data.n_features
        if not self.standardize or data.n_steps == 0:
            return np.ones(K)
        w = data.counts.sum(axis=1) / data.logp0.shape[1]  # each alternative weighs n_r / U
        W = float(w.sum()) * data.logp0.shape[1]
        mean = np.einsum("r,ruk->k", w, data.F) / W
        sq = np.einsum("r,ruk->k", w, data.F**2) / W
        sd = np.sqrt(np.maximum(sq - mean**2, 0.0))
        return np.where(sd > 1e-12, sd, 1.0)

    def _solve(
        self,
        data: TiltData,
        lam: float,
        scale: NDArray[np.float64],
        x0: NDArray[np.float64] | None = None,
    ) -> tuple[NDArray[np.float64], bool]:
        """theta (raw units) at one lambda; ``x0`` warm-starts in standardised units."""
        K = data.n_features
        if data.n_steps == 0:
            return np.zeros(K), True
        prepared = _Prepared(TiltData(data.logp0, data.F / scale, data.counts, data.group))
        res = minimize(
            prepared,
            np.zeros(K) if x0 is None else x0,
            args=(lam,),
            jac=True,
            method="L-BFGS-B",
            options={"maxiter": self.max_iter, "ftol": self.tol, "gtol": 1e-8},
        )
        return np.asarray(res.x) / scale, bool(res.success)

    def fit_lambda(self, data: TiltData, lam: float) -> NDArray[np.float64]:
        """theta at one fixed lambda (raw feature units)."""
        return self._solve(data, lam, self._scale(data))[0]

    def fit(self, data: TiltData) -> MinCrossEntropy:
        folds = np.unique(data.group)
        self.cv_nll_: dict[float, float] = {}
        if len(self.lambdas) == 1 or folds.size < 2:
            best = self.lambdas[len(self.lambdas) // 2] if folds.size < 2 else self.lambdas[0]
        else:
            fold_of = {int(g): i % self.n_folds for i, g in enumerate(folds)}
            fid = np.array([fold_of[int(g)] for g in data.group], dtype=np.intp)
            tot = dict.fromkeys(self.lambdas, 0.0)
            cnt = dict.fromkeys(self.lambdas, 0.0)
            for f in range(min(self.n_folds, folds.size)):
                train, test = data.subset(fid != f), data.subset(fid == f)
                if test.n_steps == 0 or train.n_steps == 0:
                    continue
                scale = self._scale(train)
                x = None
                # from the most to the least regularised, each warm-starting the next
                for lam in sorted(self.lambdas, reverse=True):
                    th, _ = self._solve(train, lam, scale, x)
                    x = th * scale
                    tot[lam] += nll(th, test) * test.n_steps
                    cnt[lam] += test.n_steps
            for lam in self.lambdas:
                self.cv_nll_[lam] = tot[lam] / cnt[lam] if cnt[lam] else float("nan")
            best = min(self.lambdas, key=lambda k: self.cv_nll_[k])
        self.lambda_ = float(best)
        self.scale_ = self._scale(data)
        self.theta_, self.converged_ = self._solve(data, self.lambda_, self.scale_)
        self.train_nll_ = nll(self.theta_, data)
        self.n_steps_ = data.n_steps
        return self
