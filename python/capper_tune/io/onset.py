"""Thread-onset detection on a torque-angle record.

Used when a tester file is read (:mod:`capper_tune.io.tester`) and by the alignment of
drive traces (:mod:`capper_tune.identify.align`).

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
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from capper_tune.errors import InputError

if TYPE_CHECKING:
    pass

__all__ = ["detect_onset", "noise_sigma"]



#: onset threshold above baseline, in noise sigmas
ONSET_SIGMAS = 8.0
#: minimum rise above baseline, in noise sigmas, for an onset to exist at all
MIN_RISE_SIGMAS = 12.0
#: onset threshold as a fraction of the total rise (guards against tiny sigma)
ONSET_RISE_FRACTION = 0.02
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
