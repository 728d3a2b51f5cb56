"""The population of the campaign's cap samples: N(mean, sd^2) over the samples' alphas,
and each sample's alpha, from per-test loss curves sampled on alpha grids (the EM of
:func:`population_em`, with a Laplace E step on a local parabola), and the joint
posterior value at its point (:func:`joint_value`). Used by
:class:`capper_tune.identify.campaign.CampaignFit` for every trial of the campaign fit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["PRIOR_NU", "joint_value", "population_em"]

#: pseudo-tests of the tester prior on alpha_sd (weak: 2 against a campaign's tests)
PRIOR_NU = 2.0




def _local_min(x: np.ndarray, j: np.ndarray) -> tuple[float, float, float]:
    """Minimum of a curve sampled at ``x`` (ascending): the parabola through the lowest
    point and its two neighbours when it curves up and all three are regular
    (< 1e3), else the lowest point. Returns (argmin, min, curvature c2 of j ~ c2 (x - x0)^2,
    0 when there is none). One curve of :func:`_local_mins`."""
    a, m, c2 = _local_mins(np.asarray(x, dtype=np.float64)[None, :], np.asarray(j, dtype=np.float64)[None, :],
                           np.array([len(x)]))
    return float(a[0]), float(m[0]), float(c2[0])


def _local_mins(x: np.ndarray, j: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_local_min` of each row: row i holds a curve's ``n[i]`` points (``x``
    ascending), padded past them (``j`` there is ignored). The parabola through the lowest
    point k and its neighbours in Newton's form, p(x) = j0 + d1 (x - x0) + c2 (x - x0)(x - x1)
    with d1 = (j1 - j0)/(x1 - x0), d2 = (j2 - j1)/(x2 - x1), c2 = (d2 - d1)/(x2 - x0); its
    vertex x1/2 + x0/2 - d1/(2 c2), clipped to [x0, x2]. Returns (argmin, min, c2 or 0)."""
    rows = np.arange(x.shape[0])
    valid = np.arange(x.shape[1])[None, :] < n[:, None]
    jm = np.where(valid, j, np.inf)
    k = np.argmin(jm, axis=1)
    inner = (k > 0) & (k < n - 1)
    km, kp = np.where(inner, k - 1, k), np.where(inner, k + 1, k)
    x0, x1, x2 = x[rows, km], x[rows, k], x[rows, kp]
    j0, j1, j2 = jm[rows, km], jm[rows, k], jm[rows, kp]
    ok = inner & (np.maximum(np.maximum(j0, j1), j2) < 1e3)
    with np.errstate(divide="ignore", invalid="ignore"):
        d1 = (j1 - j0) / (x1 - x0)
        c2 = ((j2 - j1) / (x2 - x1) - d1) / (x2 - x0)
        ok &= c2 > 0
        xv = np.clip(0.5 * (x0 + x1) - d1 / (2.0 * c2), x0, x2)
        pv = j0 + d1 * (xv - x0) + c2 * (xv - x0) * (xv - x1)
    return np.where(ok, xv, x1), np.where(ok, pv, j1), np.where(ok, c2, 0.0)


def _interp_near(a: np.ndarray, x: np.ndarray, y: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Each row's curve (``x``, ``y``, its first ``n[i]`` points; :func:`_local_mins`'
    layout) linearly interpolated at ``a[i]`` (np.interp's, per row)."""
    return np.array([np.interp(a[i], x[i, : n[i]], y[i, : n[i]]) for i in range(len(a))])


def population_em(grids: Sequence[np.ndarray], losses: Sequence[np.ndarray], prior_sd: float, prior_nu: float = PRIOR_NU,
                  iterations: int = 60, mean_prior: tuple[float, float] | None = None
                  ) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray]:
    """The population N(mean, sd^2) and each sample's alpha from per-test loss curves.

    ``losses[i]`` is test i's loss (-2 log-likelihood) at the alphas ``grids[i]``. EM
    with a Laplace E step: alpha_i = argmin_alpha L_i(alpha) + (alpha - mean)^2 / sd^2 (on
    the points, refined by a local parabola, :func:`_local_mins`) with posterior variance
    v_i = 1 / c2 of that parabola (sd^2 where the curve has none); M step: mean = mean of
    alpha_i, sd^2 = (prior_nu prior_sd^2 + sum (alpha_i - mean)^2 + v_i) / (prior_nu + n), a
    scaled inverse chi-square prior with ``prior_nu`` pseudo-observations at ``prior_sd``.
    The E step takes every test at once (the tests' curves as rows of one array).

    ``mean_prior`` = (m0, tau): a normal prior N(m0, tau^2) on the mean (the tester
    curves' lot mean and its standard error); the M step's mean is then the precision-
    weighted (sum alpha_i / sd^2 + m0 / tau^2) / (n / sd^2 + 1 / tau^2).

    Returns (mean, sd, alpha, v, loss at alpha).
    """
    n = len(grids)
    if n == 0:
        raise ValueError("no tests")
    lens = np.array([len(g) for g in grids])
    if len(losses) != n or any(len(v) != m for v, m in zip(losses, lens, strict=False)):
        raise ValueError("each test needs one loss per grid point")
    width = int(lens.max())
    xs = np.zeros((n, width))
    ls = np.zeros((n, width))
    for i, (g, v) in enumerate(zip(grids, losses, strict=True)):
        xs[i, : lens[i]] = np.asarray(g, dtype=np.float64)
        xs[i, lens[i]:] = xs[i, lens[i] - 1]
        ls[i, : lens[i]] = np.asarray(v, dtype=np.float64)
    valid = np.arange(width)[None, :] < lens[:, None]
    alpha = xs[np.arange(n), np.argmin(np.where(valid, ls, np.inf), axis=1)].copy()
    mean = float(np.mean(alpha))
    var = max(float(np.var(alpha)), (prior_sd * prior_sd) if prior_sd > 0 else 1e-6)
    v = np.full(n, var)
    for _ in range(iterations):
        alpha, _, c2 = _local_mins(xs, ls + (xs - mean) ** 2 / var, lens)
        v = np.where(c2 > 0, 1.0 / np.where(c2 > 0, c2, 1.0), var)
        new_mean = float(np.mean(alpha))
        if mean_prior is not None:
            m0, tau = mean_prior
            new_mean = (float(np.sum(alpha)) / var + m0 / tau**2) / (n / var + 1.0 / tau**2)
        ss = float(np.sum((alpha - new_mean) ** 2 + v))
        new_var = (prior_nu * prior_sd**2 + ss) / (prior_nu + n) if prior_nu > 0 else ss / n
        new_var = max(new_var, 1e-12)
        done = abs(new_mean - mean) < 1e-7 and abs(math.sqrt(new_var) - math.sqrt(var)) < 1e-7
        mean, var = new_mean, new_var
        if done:
            break
    return mean, math.sqrt(var), alpha, v, _interp_near(alpha, xs, ls, lens)


def joint_value(lmin: np.ndarray, alpha: np.ndarray, mean: float, sd: float, prior_sd: float, prior_nu: float = PRIOR_NU,
                mean_prior: tuple[float, float] | None = None) -> float:
    """-2 log of the joint posterior at the EM point: sum_i L_i(alpha_i) +
    (alpha_i - mean)^2 / sd^2 + log sd^2, plus the prior on sd^2 and, with
    ``mean_prior`` = (m0, tau), (mean - m0)^2 / tau^2."""
    var = sd * sd
    tot = float(np.sum(lmin + (alpha - mean) ** 2 / var) + len(alpha) * math.log(var))
    if prior_nu > 0 and prior_sd > 0:
        tot += (prior_nu + 2.0) * math.log(var) + prior_nu * prior_sd**2 / var
    if mean_prior is not None:
        tot += (mean - mean_prior[0]) ** 2 / mean_prior[1] ** 2
    return tot
