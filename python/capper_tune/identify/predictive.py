"""The 90 % intervals of a campaign diagnose's held-out predictions (item 5 of
:mod:`capper_tune.identify.campaign_diagnose`): the twin's predictive distribution of each
held-out test's final wrap angle and closure time, drawn over the parameter uncertainty,
over the population of cap samples, and over the model's discrepancy.

1. **The parameters, importance-weighted.** Each fold draws :data:`N_DRAWS` sets of the
   shared parameters from the delete-a-fold jackknife normal around its own optimum
   (:meth:`~capper_tune.identify.jackknife.Jackknife.draw_scored`, the proposal q), and
   weights each by the fold's own quasi-likelihood over the proposal's density:
   w_j ~ exp(-(V_j - V_0) / (2 kappa)) / q(theta_j), V the joint -2 log posterior of the
   fold's training tests with the population profiled at theta_j (so alpha_mean and
   alpha_sd follow the parameters along a ridge instead of staying at the fold's), kappa
   the model's overdispersion. Draws that the training tests refute (a friction that
   stalls every cap early, say) get no weight; the jackknife's spread alone, a few folds'
   optimiser scatter among it, sent such draws into the intervals. The effective sample
   size (sum w)^2 / sum w^2 is reported per fold.
2. **The population.** Each draw runs the held-out test at an alpha from the population
   N(alpha_mean_j, alpha_sd_j) profiled at that draw.
3. **The model's discrepancy.** What a twin predicts wrong apart from its parameters and
   the cap's alpha (a misfit of its forms) does not shrink with more draws. Its variance
   per output is estimated from the other folds' held-out tests by maximum likelihood:
   r_j ~ N(0, var_j + s^2), r_j the held-out error of test j at its fold's alpha_mean and
   var_j the variance of its draws (:func:`discrepancy_sd`); the test's own fold never
   enters.
   The interval is the 5-95 % range of the mixture sum_j w_j N(y_j, s^2).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from capper_tune.identify.campaign import ALPHA_BOUNDS, CampaignFit, FitOutcome, split_params
from capper_tune.identify.campaign_run import _full_runs
from capper_tune.identify.cases import Case
from capper_tune.identify.jackknife import Jackknife

__all__ = ["N_DRAWS", "KEYS", "FoldDraws", "weighted_draws", "draw_outcomes", "discrepancy_sd", "mixture_interval", "ERROR_OF"]

#: parameter draws per fold (each one profile of the fold's training tests and one run
#: of each held-out test)
N_DRAWS = 32
#: the two predicted outputs
KEYS = ("final_wrap_angle_deg", "closure_time_ms")
#: each output's held-out error metric (twin minus measured)
ERROR_OF = {"final_wrap_angle_deg": "final_angle_error_deg", "closure_time_ms": "closure_time_error_ms"}


@dataclass
class FoldDraws:
    """One fold's weighted parameter draws: the shared parameters, the population profiled
    at each, the normalised weights and their effective sample size."""

    points: list[dict[str, float]]
    means: np.ndarray
    sds: np.ndarray
    weights: np.ndarray
    ess: float


def importance_weights(values: np.ndarray, v0: float, m2: np.ndarray, kappa: float) -> np.ndarray:
    """Normalised weights exp(-(V_j - V_0) / (2 kappa) + m2_j / 2) (item 1; m2_j the
    draw's squared Mahalanobis distance under the proposal); a draw whose value is not
    finite gets none. All zero when none is finite."""
    v = np.asarray(values, dtype=np.float64)
    logw = np.where(np.isfinite(v), -(v - v0) / (2.0 * kappa) + 0.5 * np.asarray(m2, dtype=np.float64), -np.inf)
    if not np.any(np.isfinite(logw)):
        return np.zeros(len(v))
    w = np.exp(logw - np.max(logw))
    return w / np.sum(w)


def weighted_draws(fo: FitOutcome, jk: Jackknife, space: Mapping[str, tuple], prior_cv: float, fidelity: str, kappa: float,
                   n: int, rng: np.random.Generator, mean_prior: tuple[float, float] | None = None) -> FoldDraws:
    """Item 1 for one fold: ``n`` draws of the proposal around the fold's optimum, each
    profiled on the fold's training tests (local alpha grids around the fold's alphas)."""
    cf = CampaignFit(fo.cases, prior_cv, fidelity, centers=list(fo.profile.alpha), vert=True, mean_prior=mean_prior)
    pts, m2 = jk.draw_scored(fo.shared, space, n, rng)
    p0 = cf.profile(fo.shared)
    profs = [cf.profile(p) for p in pts]
    w = importance_weights(np.array([p.value for p in profs]), p0.value, m2, kappa)
    ess = float(1.0 / np.sum(w * w)) if np.sum(w) > 0 else 0.0
    return FoldDraws(pts, np.array([p.mean for p in profs]), np.array([p.sd for p in profs]), w, ess)


def draw_outcomes(held: Sequence[Case], fd: FoldDraws, fidelity: str, rng: np.random.Generator
                  ) -> dict[int, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Item 2: each held-out test run at every weighted draw, alpha from the population
    profiled there. Per test and output: (values, weights) of the draws that ran and gave
    a finite value."""
    live = [j for j in range(len(fd.points)) if fd.weights[j] > 0]
    cases, changes, owner = [], [], []
    for c in held:
        for j in live:
            a = float(np.clip(rng.normal(fd.means[j], fd.sds[j]), *ALPHA_BOUNDS))
            base, eff = split_params(fd.points[j])
            cases.append(c)
            changes.append({**base, "effects": eff, "alpha": a})
            owner.append((c.test, fd.weights[j]))
    res = _full_runs(cases, changes, fidelity)
    out: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for c in held:
        idx = [i for i, (t, _w) in enumerate(owner) if t == c.test and not isinstance(res[i], Exception)]
        out[c.test] = {}
        for key in KEYS:
            y = np.array([res[i].summary[key] for i in idx], dtype=np.float64)  # type: ignore[union-attr]
            w = np.array([owner[i][1] for i in idx], dtype=np.float64)
            ok = np.isfinite(y)
            out[c.test][key] = (y[ok], w[ok])
    return out


def weighted_var(y: np.ndarray, w: np.ndarray) -> float:
    """The variance of the weighted sample (nan when it has no weight)."""
    if len(y) == 0 or np.sum(w) <= 0:
        return float("nan")
    m = float(np.sum(w * y) / np.sum(w))
    return float(np.sum(w * (y - m) ** 2) / np.sum(w))


def discrepancy_sd(errors: Sequence[float], variances: Sequence[float]) -> float:
    """Item 3: the maximum-likelihood s of r_j ~ N(0, var_j + s^2) over the tests where both
    are finite (the other folds' held-out tests); 0 without any, or where the draws explain
    the errors. The score sum_j (r_j^2 - var_j - s^2) / (var_j + s^2)^2 = 0 is solved by
    scipy's brentq (it is negative for every s^2 past max(r_j^2 - var_j)). Each test weighs
    by its own precision: the pooled moment estimate, mean(r^2) - mean(var), is swamped by
    one test whose draws split between two outcomes (on the lab, two high-speed tests whose
    draws stall or not, 13 or 40 ms, made it 0 for every fold while the others' errors were
    1-10 ms)."""
    from scipy.optimize import brentq

    r = np.asarray(errors, dtype=np.float64)
    v = np.asarray(variances, dtype=np.float64)
    ok = np.isfinite(r) & np.isfinite(v)
    if not np.any(ok):
        return 0.0
    r2, v = r[ok] ** 2, np.maximum(v[ok], 0.0)
    hi = float(np.max(r2 - v))
    if hi <= 0.0:
        return 0.0

    def score(s2: float) -> float:
        return float(np.sum((r2 - v - s2) / (v + s2) ** 2))

    lo = 1e-12 * (1.0 + hi)
    if score(lo) <= 0.0:
        return 0.0
    return math.sqrt(brentq(score, lo, hi, xtol=1e-12 * (1.0 + hi)))


def mixture_interval(y: np.ndarray, w: np.ndarray, sd: float, probs: tuple[float, float] = (0.05, 0.95)) -> list[float | None]:
    """The ``probs`` quantiles of sum_j w_j N(y_j, sd^2) (weights normalised; sd = 0: the
    weighted sample's own quantiles). [None, None] with fewer than 5 draws or no weight."""
    from scipy.optimize import brentq
    from scipy.stats import norm

    if len(y) < 5 or np.sum(w) <= 0:
        return [None, None]
    w = w / np.sum(w)
    if sd <= 0:
        o = np.argsort(y)
        cw = np.cumsum(w[o])
        return [float(y[o][min(int(np.searchsorted(cw, p)), len(y) - 1)]) for p in probs]
    lo, hi = float(np.min(y)) - 10.0 * sd, float(np.max(y)) + 10.0 * sd

    def q(p: float) -> float:
        return float(brentq(lambda x: float(np.sum(w * norm.cdf((x - y) / sd))) - p, lo, hi, xtol=1e-9 * max(1.0, abs(hi))))

    return [q(p) for p in probs]


def fold_intervals(outcomes: Mapping[int, Mapping[str, tuple[np.ndarray, np.ndarray]]], errors: Mapping[int, Mapping[str, float]],
                   fold_of: Mapping[int, int]) -> tuple[dict[int, dict[str, list[float | None]]], dict[int, dict[str, float]]]:
    """Items 2-3 put together: each test's 90 % intervals, the discrepancy of its fold
    estimated on the other folds' tests; and each fold's discrepancy sd per output."""
    var = {t: {k: weighted_var(*o[k]) for k in KEYS} for t, o in outcomes.items()}
    sds: dict[int, dict[str, float]] = {}
    for k in sorted(set(fold_of[t] for t in outcomes)):
        others = [t for t in outcomes if fold_of[t] != k]
        sds[k] = {key: discrepancy_sd([errors[t].get(ERROR_OF[key], float("nan")) for t in others], [var[t][key] for t in others])
                  for key in KEYS}
    iv = {t: {key: mixture_interval(*o[key], sds[fold_of[t]][key]) for key in KEYS} for t, o in outcomes.items()}
    return iv, sds


def describe(draws: int = N_DRAWS) -> str:
    """The report's line on the method, with ``draws`` parameter draws per fold."""
    return (f"5-95 % of each held-out test's predictive mixture: {draws} draws per fold of the shared parameters from the "
            "jackknife normal around the fold's optimum, importance-weighted by the fold's quasi-likelihood over the proposal "
            "(exp(-dV / 2 kappa) / q, population profiled at each draw; effective sample size per fold in interval_draws), alpha "
            "from that draw's population, plus a model discrepancy N(0, s^2) per output, s^2 the part of the other folds' "
            "held-out squared errors that their draws do not explain")


def fold_summary(draws: Sequence[FoldDraws], sds: Mapping[int, Mapping[str, float]]) -> list[dict[str, Any]]:
    """Per fold: the effective sample size of its draws and its discrepancy sds."""
    return [{"fold": k + 1, "draws": len(fd.points), "effective_sample_size": fd.ess,
             "discrepancy_sd": dict(sds.get(k, {}))} for k, fd in enumerate(draws)]
