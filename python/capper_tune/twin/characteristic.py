"""The cap's characteristic torque f(theta): the polynomial fitted to the tester curves.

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
from capper_tune.io.onset import detect_onset

if TYPE_CHECKING:
    from capper_tune.io.tester import TesterCurve

__all__ = ["Characteristic", "alpha_spread", "fit_characteristic"]



# --------------------------------------------------------------------------------------
# Characteristic
# --------------------------------------------------------------------------------------


#: degrees whose CV error is within this factor of the best are "as good"
CV_TOLERANCE = 1.02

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
