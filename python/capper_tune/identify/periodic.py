"""Torque periodic in the wrap angle: the harmonics of a test's run-down, and the
campaign test of a harmonic locked to contact rather than to the thread engagement
(see :mod:`capper_tune.identify.align`, ``engagement_angle_rad``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter

#: highest harmonic (per revolution) of the angle-locked torque ripple that is removed
RIPPLE_HARMONICS = 4

def _smooth(y: np.ndarray, window: int = 7) -> np.ndarray:
    """Light zero-phase smoothing (Savitzky-Golay, order 2)."""
    w = min(window, len(y) - (1 - len(y) % 2))
    if w < 5:
        return y.copy()
    return savgol_filter(y, w, 2, mode="interp")


def _ripple_model(theta_base: np.ndarray, y_base: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Angle-locked ripple (zero mean) fitted on a no-load baseline, evaluated at ``theta``.

    The speed sensor's disturbance is locked to the shaft angle and the speed loop turns it
    into a torque ripple at the same harmonics. Harmonics k = 1..RIPPLE_HARMONICS of the
    counter angle are fitted by least squares on the baseline (together with a constant
    and a linear trend); only harmonics with at least one full period in the baseline are
    used.
    """
    span = float(np.ptp(theta_base)) if len(theta_base) else 0.0
    ks = [k for k in range(1, RIPPLE_HARMONICS + 1) if k * span >= 2.0 * math.pi]
    if not ks or len(theta_base) < 2 * len(ks) + 4:
        return np.zeros_like(theta)
    mid = float(np.mean(theta_base))
    cols = [np.ones_like(theta_base), theta_base - mid]
    for k in ks:
        cols += [np.cos(k * theta_base), np.sin(k * theta_base)]
    c = np.linalg.lstsq(np.column_stack(cols), y_base, rcond=None)[0]
    out = np.zeros_like(theta)
    for j, k in enumerate(ks):
        out += c[2 + 2 * j] * np.cos(k * theta) + c[3 + 2 * j] * np.sin(k * theta)
    return out


#: start of the run-down window in which the harmonics of the wrap angle are measured,
#: past the engagement [rad]
PERIODIC_FROM_RAD = math.radians(120.0)
#: a series' contact-locked harmonic must have a mean that is nonzero at this level
#: (Hotelling's T^2 over the tests of the series)
PERIODIC_P = 0.01
#: fewest tests in a series for the decision
PERIODIC_MIN_TESTS = 4


def _rundown_harmonics(w: np.ndarray, y: np.ndarray, eng: float) -> dict[int, complex]:
    """Harmonics of the torque ``y`` against the wrap angle ``w`` [rad] on the run-down,
    from ``eng`` + PERIODIC_FROM_RAD to the end: k = 1..RIPPLE_HARMONICS with at least two
    periods there, fitted by least squares with a cubic trend, as a_k + i b_k of
    a_k cos(k w) + b_k sin(k w) [Nm]. Empty when the run-down is too short."""
    m = w >= eng + PERIODIC_FROM_RAD
    if m.sum() < 50:
        return {}
    wm = w[m]
    span = float(np.ptp(wm))
    ks = [k for k in range(1, RIPPLE_HARMONICS + 1) if k * span >= 4.0 * math.pi]
    if not ks:
        return {}
    u = (wm - wm.mean()) / span
    x = np.column_stack([u**j for j in range(4)] + [f(k * wm) for k in ks for f in (np.cos, np.sin)])
    c = np.linalg.lstsq(x, y[m], rcond=None)[0]
    return {k: complex(c[4 + 2 * j], c[5 + 2 * j]) for j, k in enumerate(ks)}


def _periodic_torque(w: np.ndarray, harmonics: Mapping[int, complex]) -> np.ndarray:
    """sum_k a_k cos(k w) + b_k sin(k w) from contact on (w >= 0), zero before [Nm]."""
    out = np.zeros_like(w)
    for k, z in harmonics.items():
        out += z.real * np.cos(k * w) + z.imag * np.sin(k * w)
    return np.where(w >= 0.0, out, 0.0)


def contact_periodic(rundown: Sequence[Mapping[int, complex]], engagement_rad: Sequence[float]) -> dict[int, complex]:
    """The torque periodic in the wrap angle that a series of tests shares from contact on.

    Each test's run-down harmonics (:func:`_rundown_harmonics`) hold two kinds of periodic
    torque. One acts from contact (an eccentric cap or head): it has the same phase in the
    wrap angle in every test. The other is part of the thread torque (the characteristic's
    own wiggles): it is locked to the engagement, whose angle after contact differs from
    test to test, so its phase in the wrap angle moves by k times the engagement angle.
    Harmonic k is taken as acting from contact when both
    - its mean over the tests is nonzero (Hotelling's T^2, p < PERIODIC_P), and
    - it is more consistent across the tests as locked to contact than as locked to the
      engagement: sum |z_i - mean z|^2 < sum |u_i - mean u|^2, u_i = z_i exp(-i k theta_e,i).

    Each harmonic is judged on the tests whose run-down holds it, at least
    PERIODIC_MIN_TESTS of them. Returns {k: mean z_k} of the harmonics that pass.
    """
    from scipy.stats import f as f_dist

    out: dict[int, complex] = {}
    theta = np.asarray(engagement_rad, dtype=float)
    for k in sorted(set().union(*rundown)):
        has = [i for i, r in enumerate(rundown) if k in r]  # a short run-down lacks some k
        n = len(has)
        if n < PERIODIC_MIN_TESTS:
            continue
        z = np.array([rundown[i][k] for i in has])
        u = z * np.exp(-1j * k * theta[has])
        if np.sum(np.abs(z - z.mean()) ** 2) >= np.sum(np.abs(u - u.mean()) ** 2):
            continue
        x = np.column_stack([z.real, z.imag])
        cov = np.cov(x.T)
        if np.linalg.det(cov) <= 0:
            continue
        mu = x.mean(axis=0)
        t2 = n * float(mu @ np.linalg.solve(cov, mu))
        if f_dist.sf((n - 2) / (2 * (n - 1)) * t2, 2, n - 2) < PERIODIC_P:
            out[k] = complex(z.mean())
    return out


def _moving_average(y: np.ndarray, n: int) -> np.ndarray:
    n = max(1, min(int(n), len(y)))
    s = pd.Series(y).rolling(n, center=True, min_periods=1).mean()
    return s.to_numpy()
