"""Characteristic torque: thread-onset detection and the polynomial load f(theta).

Onset detection (:func:`detect_onset`)
--------------------------------------
The torque is flat (no-load baseline plus noise) until the thread engages at theta0, then
rises. A plain threshold crossing lags the true onset by (threshold - baseline) / slope,
which depends on the noise level and on the slope (i.e. on the sample, and for drive
traces on the speed). Instead:

1. Estimate the noise sigma robustly (MAD of first differences) and the baseline as the
   median of the first samples.
2. Locate the rise coarsely: the first point from which a 5-point running median stays
   above ``baseline + max(8 sigma, 2 % of the total rise)`` for 5 samples.
3. Fit a hinge model by least squares on a window that runs from the start to a little
   past that crossing (three times the span of the early rise, at least 10 samples)::

       y = b                                          theta <  theta0
       y = b + d + c1 (theta - theta0) + c2 (theta - theta0)^2   theta >= theta0

   with d >= 0 (a torque step at engagement, as the tester shows) and c1 >= 0
   (bounded linear least squares, ``scipy.optimize.lsq_linear``). theta0 is scanned over
   the samples up to the crossing and refined between samples with
   ``scipy.optimize.minimize_scalar``; the estimate is the centre of the set of theta0
   whose SSE is within one residual variance of the minimum (for a step between two
   samples, where the SSE is flat, that is the middle of the interval). The fit
   back-extrapolates the early rise to the baseline, so it has no threshold-latency bias;
   a jump onset is located to within half a sample.

Characteristic (:func:`fit_characteristic`)
-------------------------------------------
Each tester curve is shifted to its onset (theta = angle - onset) and cut to the common
range [0, theta_max], theta_max being the shortest curve's measured span. The curves are
modelled as F_i(theta) = alpha_i f(theta) (eq. 6.1) with the polynomial
f(theta) = sum_{k=1..n} c_k theta^k (no constant term: f(0) = 0). f and the alphas are
fitted jointly by alternating least squares: c by ``numpy.linalg.lstsq`` given the
alphas, each alpha as the least-squares scale given f, then mean(alpha) renormalised to 1.
The degree is chosen by leave-one-curve-out cross-validation: fit on the other curves,
give the held-out curve its own best alpha, and score the RMS shape error; the smallest
degree within 2 % of the best CV error wins.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from capper_tune.errors import InputError

if TYPE_CHECKING:
    from capper_tune.lab import TesterCurve

__all__ = [
    "Characteristic",
    "alpha_spread",
    "detect_onset",
    "fit_characteristic",
    "noise_sigma",
]

#: onset threshold above baseline, in noise sigmas
ONSET_SIGMAS = 8.0
#: minimum rise above baseline, in noise sigmas, for an onset to exist at all
MIN_RISE_SIGMAS = 12.0
#: onset threshold as a fraction of the total rise (guards against tiny sigma)
ONSET_RISE_FRACTION = 0.02
#: degrees whose CV error is within this factor of the best are "as good"
CV_TOLERANCE = 1.02
#: minimum number of samples after the threshold crossing in the hinge-fit window
MIN_POST_SAMPLES = 4


def noise_sigma(y: np.ndarray) -> float:
    """Robust white-noise sigma of a signal [same unit as y].

    The MAD of first differences, divided by sqrt(2), is insensitive to slow trends and to
    a few steps.
    """
    d = np.diff(np.asarray(y, dtype=np.float64))
    if len(d) == 0:
        return 0.0
    mad = float(np.median(np.abs(d - np.median(d))))
    return 1.4826 * mad / math.sqrt(2.0)


def _hinge_design(theta: np.ndarray, theta0: float, jump: bool, width: float) -> np.ndarray:
    u = np.clip(theta - theta0, 0.0, None)
    cols = [np.ones_like(theta)]
    if jump:
        # the step as seen by a sample that integrates over one sample width: 0 before,
        # 1 after, a fraction for the sample straddling theta0 (sub-sample resolution)
        cols.append(np.clip((theta - theta0) / width + 0.5, 0.0, 1.0))
    cols += [u, u * u]
    return np.column_stack(cols)


def _hinge_sse(
    theta: np.ndarray, y: np.ndarray, theta0: float, scale: float, jump: bool, width: float
) -> float:
    """SSE of the hinge model at a given theta0, least squares with jump >= 0, slope >= 0.

    The bounds are at zero on (at most) two coefficients, so the constrained optimum is the
    best feasible unconstrained ``numpy.linalg.lstsq`` solution over the subsets of those
    coefficients that are left free (the others held at 0): exact, and much cheaper than a
    general bounded solver for this tiny problem.
    """
    x = _hinge_design(theta / scale, theta0 / scale, jump, width / scale)
    bounded = [1, 2] if jump else [1]
    c = np.linalg.lstsq(x, y, rcond=None)[0]
    if all(c[j] >= 0 for j in bounded):  # the unconstrained optimum is feasible
        r = x @ c - y
        return float(r @ r)
    best = math.inf
    for mask in range(1, 1 << len(bounded)):
        fixed = [bounded[i] for i in range(len(bounded)) if mask >> i & 1]
        free = [j for j in range(x.shape[1]) if j not in fixed]
        c = np.linalg.lstsq(x[:, free], y, rcond=None)[0]
        if any(c[free.index(j)] < 0 for j in bounded if j in free):
            continue
        r = x[:, free] @ c - y
        best = min(best, float(r @ r))
    return best


def detect_onset(angle_rad: np.ndarray, torque_Nm: np.ndarray) -> float:
    """Angle at which the thread engages and the torque starts to rise [rad].

    See the module docstring for the method (robust threshold to locate the rise, then a
    least-squares hinge fit with an optional step that back-extrapolates to the baseline).

    Parameters
    ----------
    angle_rad
        Strictly increasing angle [rad].
    torque_Nm
        Torque [Nm], same length.

    Returns
    -------
    float
        Onset angle [rad], within the data range.

    Raises
    ------
    InputError
        Arrays of different length or fewer than 10 points, or no onset: the torque never
        rises clearly above the noise of its baseline.
    """
    # scipy is imported here so that importing the data layer stays fast
    from scipy.ndimage import median_filter
    from scipy.optimize import minimize_scalar

    a = np.asarray(angle_rad, dtype=np.float64)
    y = np.asarray(torque_Nm, dtype=np.float64)
    if a.ndim != 1 or a.shape != y.shape:
        raise InputError("angle and torque must be 1-D arrays of the same length")
    n = len(a)
    if n < 10:
        raise InputError(f"too few points to detect an onset ({n})")
    if not (np.isfinite(a).all() and np.isfinite(y).all()):
        raise InputError("angle and torque must be finite")
    m0 = max(5, n // 40)
    base0 = float(np.median(y[:m0]))
    ys = median_filter(y, size=5, mode="nearest")
    rise = float(np.max(ys) - base0)
    # floor: quantised or noise-free data must not make round-off look like a rise
    sigma = max(noise_sigma(y), 1e-6 * float(np.max(np.abs(y))), 1e-12)
    if not rise > MIN_RISE_SIGMAS * sigma or not rise > 0:
        raise InputError(
            f"torque never rises above the noise (rise {rise:.3g} Nm, noise {sigma:.3g} Nm): "
            "no thread onset"
        )
    thr = base0 + max(ONSET_SIGMAS * sigma, ONSET_RISE_FRACTION * rise)
    above = ys > thr
    persist = min(5, n)
    run = np.convolve(above.astype(np.int64), np.ones(persist, dtype=np.int64), mode="valid")
    hits = np.nonzero(run == persist)[0]
    if len(hits) == 0:
        raise InputError("torque never stays above the noise: no thread onset")
    k = int(hits[0])
    if k == 0:
        raise InputError(
            "torque is already rising at the first sample: no baseline before the onset"
        )
    # start of the early rise: last sample at or below baseline + 2 sigma before k
    low = np.nonzero(ys[:k] <= base0 + 2.0 * sigma)[0]
    k_pre = int(low[-1]) if len(low) else 0
    end = min(n, k + max(MIN_POST_SAMPLES, 3 * (k - k_pre)) + 1)
    th, yy = a[:end], y[:end]
    scale = max(float(th[-1] - th[0]), 1e-12)
    # the onset lies before the crossing, and not much before the end of the flat part: a
    # rise that is convex like u^p needs about p times longer to reach 2 sigma than to go
    # on from 2 to 8 sigma
    cand = np.arange(max(1, k_pre - 4 * (k - k_pre) - 10), k + 1)
    dx = float(np.median(np.diff(a)))
    fits: dict[bool, tuple[float, float]] = {}
    for jump in (False, True):
        sse = np.array([_hinge_sse(th, yy, float(a[i]), scale, jump, dx) for i in cand])
        ib = int(cand[int(np.argmin(sse))])
        lo, hi = float(a[max(ib - 1, 0)]), float(a[min(ib + 1, end - 1)])
        res = minimize_scalar(
            lambda t0, j=jump: _hinge_sse(th, yy, t0, scale, j, dx),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-4 * dx},
        )
        ok = res.fun <= sse.min()
        fits[jump] = (float(res.x), float(res.fun)) if ok else (float(a[ib]), float(sse.min()))
    # keep the step only when it is significant (BIC: one more parameter)
    m = len(th)
    sse_c, sse_j = fits[False][1], fits[True][1]
    jump = sse_j > 0 and m * math.log(max(sse_c, 1e-300) / sse_j) > math.log(m)
    return fits[jump][0]


# --------------------------------------------------------------------------------------
# Characteristic
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Characteristic:
    """The characteristic torque f(theta) fitted to the tester curves.

    Attributes
    ----------
    coeffs
        c_1..c_n of f(theta) = c_0 + sum c_k theta^k for theta >= 0, ascending powers of
        theta [rad], f in Nm (so c_k is in Nm/rad^k).
    degree
        n.
    theta_max_rad
        End of the common, reliably measured range [rad from onset].
    alphas
        Per tester sample, F_i = alpha_i f (eq. 6.1), normalised to mean 1.
    alpha_std
        Sample standard deviation of the alphas (0 for a single curve).
    cv_rmse_by_degree
        Cross-validation RMS shape error per candidate degree [Nm].
    rmse_Nm
        In-sample RMS error of the final fit [Nm].
    onsets_rad
        Per tester sample, the detected onset [rad from the instrument's start].
    c0
        The torque step at the onset [Nm] (f = 0 below the onset, c_0 just after it).
    """

    coeffs: tuple[float, ...]
    degree: int
    theta_max_rad: float
    alphas: dict[str, float]
    alpha_std: float
    cv_rmse_by_degree: dict[int, float]
    rmse_Nm: float = float("nan")
    onsets_rad: dict[str, float] = field(default_factory=dict)
    c0: float = 0.0

    def __post_init__(self) -> None:
        c = tuple(float(x) for x in self.coeffs)
        object.__setattr__(self, "coeffs", c)
        if len(c) != self.degree or self.degree < 1:
            raise InputError(
                f"degree {self.degree} does not match {len(c)} coefficients", key="coeffs"
            )
        if not all(math.isfinite(x) for x in c):
            raise InputError("coefficients must be finite", key="coeffs")
        if not (math.isfinite(self.theta_max_rad) and self.theta_max_rad > 0):
            raise InputError("theta_max_rad must be positive", key="theta_max_rad")

    def _poly(self, theta: np.ndarray) -> np.ndarray:
        return np.asarray(np.polynomial.polynomial.polyval(theta, (self.c0, *self.coeffs)))

    def _dpoly(self, theta: np.ndarray) -> np.ndarray:
        d = [k * c for k, c in enumerate(self.coeffs, start=1)]
        return np.asarray(np.polynomial.polynomial.polyval(theta, d))

    @property
    def value_at_max(self) -> float:
        """f(theta_max) [Nm]."""
        return float(self._poly(np.array(self.theta_max_rad)))

    @property
    def slope_at_max(self) -> float:
        """df/dtheta at theta_max [Nm/rad]."""
        return float(self._dpoly(np.array(self.theta_max_rad)))

    def evaluate(self, theta_rad: np.ndarray | float) -> np.ndarray:
        """f(theta) [Nm] for theta [rad from onset].

        0 below 0, the polynomial on [0, theta_max], and beyond theta_max the tangent line
        from f(theta_max) with slope max(f'(theta_max), 0), so it never turns down or blows
        up past the measured range.
        """
        th = np.asarray(theta_rad, dtype=np.float64)
        tm = self.theta_max_rad
        inner = self._poly(np.clip(th, 0.0, tm))
        slope = max(self.slope_at_max, 0.0)
        out = np.where(th > tm, self.value_at_max + slope * (th - tm), inner)
        return np.where(th < 0.0, 0.0, out)

    def as_dict(self) -> dict[str, Any]:
        """Plain-data summary (for configs and reports)."""
        return {
            "c0": self.c0,
            "coeffs": list(self.coeffs),
            "degree": self.degree,
            "theta_max_rad": self.theta_max_rad,
            "alphas": dict(self.alphas),
            "alpha_std": self.alpha_std,
            "cv_rmse_by_degree": {int(k): float(v) for k, v in self.cv_rmse_by_degree.items()},
            "rmse_Nm": self.rmse_Nm,
            "onsets_rad": dict(self.onsets_rad),
        }


def _shifted(
    curves: Sequence[TesterCurve],
) -> tuple[list[tuple[np.ndarray, np.ndarray]], float, list[float]]:
    onsets = [
        float(c.onset_rad) if c.onset_rad is not None else detect_onset(c.angle_rad, c.torque_Nm)
        for c in curves
    ]
    spans = [float(c.angle_rad[-1]) - o for c, o in zip(curves, onsets, strict=True)]
    theta_max = min(spans)
    if not theta_max > 0:
        raise InputError("a tester curve ends at its onset: no measured range")
    data = []
    for c, o in zip(curves, onsets, strict=True):
        th = np.asarray(c.angle_rad, dtype=np.float64) - o
        m = (th >= 0.0) & (th <= theta_max)
        data.append((th[m], np.asarray(c.torque_Nm, dtype=np.float64)[m]))
    return data, theta_max, onsets


def _powers(x: np.ndarray, degree: int) -> np.ndarray:
    """Columns x^0..x^degree on theta >= 0: the constant is the torque step at the onset
    (the thread flanks meet), which a curve through f(0) = 0 would smear over the rise."""
    return np.column_stack([x**k for k in range(0, degree + 1)])


def _joint_fit(
    data: Sequence[tuple[np.ndarray, np.ndarray]], degree: int, scale: float, iters: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """Alternating LS for y_i = alpha_i f(theta). Returns (c in scaled x, alphas)."""
    xs = [_powers(th / scale, degree) for th, _ in data]
    ys = [y for _, y in data]
    # initial alphas: relative mean level of each curve on its range
    means = np.array([max(float(np.mean(y)), 1e-12) for y in ys])
    alpha = means / means.mean()
    c = np.zeros(degree + 1)
    for _ in range(iters):
        a_mat = np.vstack([al * x for al, x in zip(alpha, xs, strict=True)])
        c = np.linalg.lstsq(a_mat, np.concatenate(ys), rcond=None)[0]
        new = np.empty_like(alpha)
        for i, (x, y) in enumerate(zip(xs, ys, strict=True)):
            f = x @ c
            ff = float(f @ f)
            new[i] = float(f @ y) / ff if ff > 0 else 1.0
        m = float(new.mean())
        if not m > 0:
            raise InputError("characteristic fit failed: non-positive mean alpha")
        new /= m
        c = c * m
        done = float(np.max(np.abs(new - alpha))) < 1e-12
        alpha = new
        if done:
            break
    return c, alpha


def _to_theta_coeffs(c_scaled: np.ndarray, scale: float) -> tuple[float, ...]:
    """c_1..c_n in theta [rad] from the scaled fit (the constant c_0 is returned apart)."""
    return tuple(float(ck) / scale**k for k, ck in enumerate(c_scaled) if k > 0)


def _cv_rmse(data: Sequence[tuple[np.ndarray, np.ndarray]], degree: int, scale: float) -> float:
    if len(data) >= 2:
        sq = []
        for i in range(len(data)):
            train = [d for j, d in enumerate(data) if j != i]
            c, _ = _joint_fit(train, degree, scale)
            th, y = data[i]
            f = _powers(th / scale, degree) @ c
            ff = float(f @ f)
            al = float(f @ y) / ff if ff > 0 else 1.0
            sq.append(float(np.mean((y - al * f) ** 2)))
        return math.sqrt(float(np.mean(sq)))
    # a single curve: 5 interleaved folds
    th, y = data[0]
    x = _powers(th / scale, degree)
    idx = np.arange(len(th))
    sq = []
    for k in range(5):
        test = idx % 5 == k
        c = np.linalg.lstsq(x[~test], y[~test], rcond=None)[0]
        sq.append(float(np.mean((y[test] - x[test] @ c) ** 2)))
    return math.sqrt(float(np.mean(sq)))


def fit_characteristic(
    curves: Sequence[TesterCurve] | Mapping[str, TesterCurve],
    degrees: Iterable[int] = range(1, 11),
) -> Characteristic:
    """Fit the characteristic f(theta) and the per-sample alphas to tester curves.

    Parameters
    ----------
    curves
        Tester curves (a sequence, or a mapping sample -> curve such as ``lab.tester``).
    degrees
        Candidate polynomial degrees (>= 1).

    Returns
    -------
    Characteristic
        With the degree chosen by leave-one-curve-out CV (smallest degree within 2 % of the
        best CV RMS error).

    Raises
    ------
    InputError
        No curves, duplicate samples, or no valid degree.
    """
    cs = list(curves.values()) if isinstance(curves, Mapping) else list(curves)
    if not cs:
        raise InputError("no tester curves to fit")
    names = [c.sample for c in cs]
    if len(set(names)) != len(names):
        raise InputError(f"duplicate tester samples: {names}")
    degs = sorted({int(d) for d in degrees})
    if not degs or degs[0] < 1:
        raise InputError(f"degrees must be >= 1, got {degs}")
    data, theta_max, onsets = _shifted(cs)
    scale = theta_max
    cv = {d: _cv_rmse(data, d, scale) for d in degs}
    best = min(cv.values())
    degree = min(d for d in degs if cv[d] <= CV_TOLERANCE * best)
    c, alpha = _joint_fit(data, degree, scale)
    resid = np.concatenate(
        [
            y - al * (_powers(th / scale, degree) @ c)
            for (th, y), al in zip(data, alpha, strict=True)
        ]
    )
    std = float(np.std(alpha, ddof=1)) if len(alpha) > 1 else 0.0
    return Characteristic(
        coeffs=_to_theta_coeffs(c, scale),
        c0=float(c[0]),
        degree=degree,
        theta_max_rad=float(theta_max),
        alphas={n: float(a) for n, a in zip(names, alpha, strict=True)},
        alpha_std=std,
        cv_rmse_by_degree=cv,
        rmse_Nm=float(np.sqrt(np.mean(resid**2))),
        onsets_rad={n: o for n, o in zip(names, onsets, strict=True)},
    )


def alpha_spread(ch: Characteristic) -> dict[str, Any]:
    """Summary of the alphas for reports.

    Returns
    -------
    dict
        ``mean``, ``std`` (sample), ``min``, ``max``, ``cv`` (std/mean), ``n`` and
        ``per_sample`` (sample -> alpha).
    """
    a = np.array(list(ch.alphas.values()), dtype=np.float64)
    mean = float(a.mean())
    return {
        "mean": mean,
        "std": ch.alpha_std,
        "min": float(a.min()),
        "max": float(a.max()),
        "cv": ch.alpha_std / mean if mean else float("nan"),
        "n": len(a),
        "per_sample": dict(ch.alphas),
    }
