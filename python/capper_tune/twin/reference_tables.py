"""The Rust core's floating-point helpers and its tables (``rust/src/tables.rs``) in plain
Python, for :mod:`capper_tune.twin.reference`: the cam profile (a natural cubic spline
on a uniform grid) and the cap's characteristic f(theta) (a polynomial up to theta_max,
its tangent line beyond, both clamped at zero). Each is the core's operations in the
core's order, so that the reference agrees with the core bit for bit."""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["MAX_CAM_POINTS", "CamProfile", "Characteristic"]

#: the core's bound on the cam grid (``rust/src/tables.rs``, ``MAX_CAM_POINTS``)
MAX_CAM_POINTS = 200_001


def _fmax(a: float, b: float) -> float:
    """Rust ``a.max(b)``: the non-NaN operand if one is NaN."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a >= b else b


def _fmin(a: float, b: float) -> float:
    """Rust ``a.min(b)``."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a <= b else b


def _clamp(x: float, lo: float, hi: float) -> float:
    """Rust ``x.clamp(lo, hi)`` (NaN passes through)."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def _round(x: float) -> int:
    """Rust ``x.round() as usize`` for x >= 0: half away from zero, exact."""
    f = math.floor(x)
    return int(f + 1 if x - f >= 0.5 else f)


# --- tables (tables.rs) -------------------------------------------------------------------


def _natural_spline(y: Sequence[float]) -> list[tuple[float, float, float, float]]:
    """Per-interval coefficients of the natural cubic spline through equally spaced values
    (unit spacing): Thomas algorithm for the second derivatives m, then
    h(i + w) = c0 + w (c1 + w (c2 + w c3))."""
    n = len(y)
    m = [0.0] * n
    if n > 2:
        k = n - 2
        cp = [0.0] * k
        dp = [0.0] * k
        for j in range(k):
            rhs = 6.0 * (y[j + 2] - 2.0 * y[j + 1] + y[j])
            a = 1.0 if j > 0 else 0.0
            denom = 4.0 - a * (cp[j - 1] if j > 0 else 0.0)
            cp[j] = 1.0 / denom
            dp[j] = (rhs - a * (dp[j - 1] if j > 0 else 0.0)) / denom
        for j in reversed(range(k)):
            m[j + 1] = dp[j] - (cp[j] * m[j + 2] if j + 1 < k else 0.0)
    out = []
    for i in range(n - 1):
        y0, y1, m0, m1 = y[i], y[i + 1], m[i], m[i + 1]
        out.append((y0, (y1 - y0) - (2.0 * m0 + m1) / 6.0, m0 / 2.0, (m1 - m0) / 6.0))
    return out


class CamProfile:
    """The cam table resampled on a uniform angle grid (linear interpolation of the
    table, step = its smallest angle step) and interpolated by a natural cubic spline."""

    def __init__(self, angle: Sequence[float], height: Sequence[float]) -> None:
        angle = [float(a) for a in angle]
        height = [float(h) for h in height]
        if len(angle) != len(height) or len(angle) < 2:
            raise ValueError("cam: needs at least 2 points and equal lengths")
        if any(not math.isfinite(v) for v in angle + height):
            raise ValueError("cam: contains NaN or inf")
        if any(b <= a for a, b in zip(angle, angle[1:], strict=False)) or angle[0] < 0.0:
            raise ValueError("cam: angles must increase strictly from >= 0")
        min_step = math.inf
        for a, b in zip(angle, angle[1:], strict=False):
            min_step = _fmin(min_step, b - a)
        span = angle[-1]
        intervals = max(math.ceil(span / min_step - 1e-9), 1.0)  # as the core: counted in floats
        if intervals >= MAX_CAM_POINTS:
            raise ValueError(f"cam: its finest step needs {intervals + 1:e} grid points, more than {MAX_CAM_POINTS}")
        n = int(intervals) + 1
        d_phi = span / (n - 1)
        h = []
        j = 0
        for i in range(n):
            phi = i * d_phi
            while j + 2 < len(angle) and angle[j + 1] < phi:
                j += 1
            if phi <= angle[0]:
                h.append(height[0])
            else:
                w = _clamp((phi - angle[j]) / (angle[j + 1] - angle[j]), 0.0, 1.0)
                h.append(height[j] + w * (height[j + 1] - height[j]))
        self.d_phi = d_phi
        self.inv_d_phi = 1.0 / d_phi
        self.h = h
        self.coef = _natural_spline(h)

    def height(self, phi: float) -> float:
        """Height at cam angle phi [rad], held constant beyond the table ends [m]."""
        x = phi * self.inv_d_phi
        if x <= 0.0:
            return self.h[0]
        i = int(x)
        if i + 1 >= len(self.h):
            return self.h[-1]
        w = x - i
        c = self.coef[i]
        return c[0] + w * (c[1] + w * (c[2] + w * c[3]))

    def first_down_crossing(self, y: float) -> float | None:
        """First cam angle where the spline goes below y [rad]: the first grid interval
        that does (sampled at 17 points), then 60 bisections."""
        i = None
        for idx, c in enumerate(self.coef):
            for k in range(17):
                w = k / 16.0
                if c[0] + w * (c[1] + w * (c[2] + w * c[3])) <= y:
                    i = idx
                    break
            if i is not None:
                break
        if i is None or self.h[i] <= y:
            return None
        lo, hi = i * self.d_phi, (i + 1) * self.d_phi
        if self.height(hi) > y:
            k = 1
            while k < 16 and self.height(lo + k / 16.0 * self.d_phi) > y:
                k += 1
            hi = lo + k / 16.0 * self.d_phi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if self.height(mid) > y:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)


class Characteristic:
    """f(theta) [Nm]: the polynomial (ascending coefficients) on [0, theta_max], 0 before
    the onset, the tangent line beyond theta_max, never negative."""

    def __init__(self, coeffs: Sequence[float], theta_max: float) -> None:
        self.coeffs = [float(c) for c in coeffs]
        if not self.coeffs or len(self.coeffs) > 16 or not all(math.isfinite(c) for c in self.coeffs):
            raise ValueError("poly: needs 1 to 16 finite coefficients")
        self.theta_max = theta_max
        self.f_max = self._poly(theta_max)
        self.slope_max = _fmax(self._dpoly(theta_max), 0.0)

    def _poly(self, x: float) -> float:
        acc = 0.0
        for c in reversed(self.coeffs):
            acc = acc * x + c
        return acc

    def _dpoly(self, x: float) -> float:
        acc = 0.0
        for k in range(len(self.coeffs) - 1, 0, -1):
            acc = acc * x + k * self.coeffs[k]
        return acc

    def eval(self, theta: float) -> float:
        if theta <= 0.0:
            return 0.0
        if theta <= self.theta_max:
            return _fmax(self._poly(theta), 0.0)
        return _fmax(self.f_max + self.slope_max * (theta - self.theta_max), 0.0)


# --- controllers (control.rs) --------------------------------------------------------------
