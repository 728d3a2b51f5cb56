"""The held-out predictive intervals of the campaign diagnose (capper_tune.identify.predictive),
each piece against an analytic result: the importance weights turn the proposal into the
target, the proposal's Mahalanobis distances are the covariance's, the discrepancy's
moment estimate recovers a planted variance, the mixture's quantiles are the normal's,
and a test's own fold never enters its discrepancy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from capper_tune.identify import predictive as pr
from capper_tune.identify.jackknife import Jackknife
from scipy.stats import norm

SPACE = {"a": (-50.0, 50.0, False), "b": (-50.0, 50.0, False), "c": (-50.0, 50.0, False)}


def _jk(cov: np.ndarray) -> Jackknife:
    n = cov.shape[0]
    return Jackknife(list(SPACE)[:n], np.zeros(n, dtype=bool), np.zeros(n), cov, 5, np.zeros(n, dtype=bool))


def test_scored_draws_carry_the_mahalanobis_distance_of_the_covariance() -> None:
    """Full rank: m2 = d' C^-1 d; rank 1 (a jackknife of few folds): the draws lie on
    the covariance's span and m2 = d' C^+ d, the pseudo-inverse's."""
    rng = np.random.default_rng(1)
    full = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.3], [0.0, 0.3, 1.0]])
    pts, m2 = _jk(full).draw_scored({"a": 0.0, "b": 0.0, "c": 0.0}, SPACE, 200, rng)
    d = np.array([[p[k] for k in ("a", "b", "c")] for p in pts])
    np.testing.assert_allclose(m2, np.einsum("ij,jk,ik->i", d, np.linalg.inv(full), d), rtol=1e-9)
    u = np.array([1.0, 2.0, -1.0])
    low = 0.5 * np.outer(u, u)
    pts, m2 = _jk(low).draw_scored({"a": 1.0, "b": 2.0, "c": 3.0}, SPACE, 50, rng)
    d = np.array([[p[k] for k in ("a", "b", "c")] for p in pts]) - [1.0, 2.0, 3.0]
    assert np.allclose(np.cross(d, u), 0.0, atol=1e-9), "draws on the covariance's span"
    np.testing.assert_allclose(m2, np.einsum("ij,jk,ik->i", d, np.linalg.pinv(low), d), rtol=1e-7)


def test_importance_weights_turn_the_proposal_into_the_target() -> None:
    """Proposal N(0, 1), target exp(-V / (2 kappa)) with V = (x - 1)^2 / 0.25: the target
    is N(1, 0.25 kappa); the weighted draws have its mean and variance. Without the
    proposal's density they would have the product's, N(2/3, 1/3)."""
    rng = np.random.default_rng(2)
    kappa = 2.0
    pts, m2 = _jk(np.array([[1.0]])).draw_scored({"a": 0.0}, SPACE, 40000, rng)
    x = np.array([p["a"] for p in pts])
    v = (x - 1.0) ** 2 / 0.25
    w = pr.importance_weights(v, 0.0, m2, kappa)
    assert w.sum() == pytest.approx(1.0)
    mean = float(np.sum(w * x))
    var = float(np.sum(w * (x - mean) ** 2))
    assert mean == pytest.approx(1.0, abs=0.03)
    assert var == pytest.approx(0.25 * kappa, rel=0.06)
    w_bad = pr.importance_weights(v, 0.0, np.zeros_like(m2), kappa)
    assert float(np.sum(w_bad * x)) == pytest.approx(2.0 / 3.0, abs=0.02)
    # a failed draw (nan value) gets no weight; none finite: all zero
    w2 = pr.importance_weights(np.array([1.0, np.nan, 2.0]), 1.0, np.zeros(3), 1.0)
    assert w2[1] == 0.0 and w2.sum() == pytest.approx(1.0)
    assert not pr.importance_weights(np.array([np.nan, np.inf]), 0.0, np.zeros(2), 1.0).any()


def test_discrepancy_recovers_a_planted_variance() -> None:
    """Errors r_j ~ N(0, s^2 + v_j) with known draw variances v_j: the estimate is s
    (sampling error of 4000 tests); errors the draws explain give 0, not a negative."""
    rng = np.random.default_rng(3)
    v = rng.uniform(0.5, 2.0, 4000)
    r = rng.normal(0.0, np.sqrt(2.0**2 + v))
    assert pr.discrepancy_sd(r, v) == pytest.approx(2.0, rel=0.04)
    assert pr.discrepancy_sd(0.1 * r, v) == 0.0
    assert pr.discrepancy_sd([np.nan, 1.0], [1.0, np.nan]) == 0.0


def test_discrepancy_is_the_likelihood_root_and_one_bimodal_test_does_not_zero_it() -> None:
    """The estimate solves the likelihood's score equation (checked against a grid of the
    log likelihood), recovers s where the draw variances differ by orders of magnitude,
    and stays there when two tests have a draw variance far above every error (draws split
    between two outcomes), where the pooled moment estimate mean(r^2) - mean(v) is 0."""
    rng = np.random.default_rng(5)
    v = rng.uniform(0.05, 0.5, 400)
    r = rng.normal(0.0, np.sqrt(4.0**2 + v))
    s = pr.discrepancy_sd(r, v)
    grid = np.linspace(0.5, 8.0, 3001) ** 2
    ll = [-0.5 * np.sum(np.log(v + g) + r**2 / (v + g)) for g in grid]
    assert s**2 == pytest.approx(grid[int(np.argmax(ll))], rel=2e-3)
    assert s == pytest.approx(4.0, rel=0.1)
    r2, v2 = np.append(r[:16], [0.5, 0.5]), np.append(v[:16], [4.0e3, 4.0e3])
    assert np.mean(r2**2) - np.mean(v2) < 0.0  # the moment estimate would say 0
    assert pr.discrepancy_sd(r2, v2) > 2.0


def test_mixture_interval_is_the_normal_quantiles() -> None:
    """One component (any number of equal draws): y +- 1.645 sd; two equal halves far
    apart: the 5 % quantile solves the mixture's cdf; sd = 0: the weighted sample's own
    quantiles; fewer than 5 draws or no weight: no interval."""
    y = np.full(8, 600.0)
    w = np.full(8, 1.0)
    lo, hi = pr.mixture_interval(y, w, 2.0)
    assert lo == pytest.approx(600.0 - 2.0 * norm.ppf(0.95), abs=1e-6)
    assert hi == pytest.approx(600.0 + 2.0 * norm.ppf(0.95), abs=1e-6)
    y2 = np.array([0.0] * 5 + [100.0] * 5)
    lo, _hi = pr.mixture_interval(y2, np.ones(10), 1.0)
    assert 0.5 * norm.cdf(lo) + 0.5 * norm.cdf(lo - 100.0) == pytest.approx(0.05, abs=1e-7)
    ys = np.arange(100.0)
    ws = np.where(ys < 50, 0.0, 1.0)  # the lower half has no weight
    lo, hi = pr.mixture_interval(ys, ws, 0.0)
    assert 50.0 <= lo <= 53.0 and hi >= 97.0
    assert pr.mixture_interval(y[:4], w[:4], 1.0) == [None, None]
    assert pr.mixture_interval(y, np.zeros(8), 1.0) == [None, None]


def test_a_tests_own_fold_never_enters_its_discrepancy() -> None:
    """Fold 0's tests are 30 deg off, the others 1 deg, all draws exact: fold 0's
    discrepancy comes from the others (about 1 deg), every other fold's takes fold 0's
    errors in; fold 0's intervals are the narrow ones."""
    fold_of = {t: t % 3 for t in range(12)}
    errors = {t: {"final_angle_error_deg": 30.0 if fold_of[t] == 0 else (1.0 if t % 2 else -1.0), "closure_time_error_ms": 0.0}
              for t in range(12)}
    rng = np.random.default_rng(4)
    outcomes = {t: {k: (np.full(10, 600.0) + rng.normal(0, 1e-6, 10), np.ones(10)) for k in pr.KEYS} for t in range(12)}
    iv, sds = pr.fold_intervals(outcomes, errors, fold_of)
    assert sds[0]["final_wrap_angle_deg"] == pytest.approx(1.0, abs=1e-3)
    assert sds[1]["final_wrap_angle_deg"] > 15.0 and sds[2]["final_wrap_angle_deg"] > 15.0
    w0 = iv[0]["final_wrap_angle_deg"][1] - iv[0]["final_wrap_angle_deg"][0]
    w1 = iv[1]["final_wrap_angle_deg"][1] - iv[1]["final_wrap_angle_deg"][0]
    assert w0 == pytest.approx(2 * norm.ppf(0.95) * 1.0, rel=1e-3) and w1 > 10 * w0
    assert all(math.isfinite(x) for x in iv[5]["closure_time_ms"])  # zero discrepancy: the draws' own range
