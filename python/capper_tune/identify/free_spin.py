"""What the free spin before contact says the twin lacks: the campaign diagnose's residual
check on the spindle's own friction.

Before contact the spindle turns at its recipe's head speed with no cap on it, so the
measured mean torque over :func:`~capper_tune.identify.campaign_loss.free_spin_window` is
the spindle's friction at that speed alone (the drive's estimate K_t i_q; no load, no
acceleration). Each test gives the twin's error there, sim minus measured, e_i [Nm], at
its head speed omega_i [rad/s]. The torque the twin lacks, -e, is regressed on the speed
over the tests by least squares:

    -e_i = T_c + b omega_i + eps_i,

T_c [Nm] a dry friction whenever the spindle turns and b [Nm s/rad] a viscous drag, with a
t interval of 95 % from the tests' own scatter (n - 2 degrees of freedom). With one speed
only the mean is given: a constant and a drag look alike there (issue 13, "one test, one
speed"). A campaign with both series tells them apart.

This is a check printed and written with the report (``free_spin``), not part of the
search: the effect library's ``coulomb_friction`` and ``viscous_friction`` compete for this
torque in the rounds with everything else. It says where the final model still leaves the
free spin off, and what shape the missing torque has.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats

__all__ = ["free_spin_check", "read_free_spin"]

#: the speeds must differ by at least this fraction of their mean to split T_c from b
MIN_SPEED_SPREAD = 0.05


def free_spin_check(errors_Nm: Sequence[float], speeds_rad_s: Sequence[float]) -> dict[str, Any]:
    """The torque the twin lacks in the free spin, by speed.

    Parameters
    ----------
    errors_Nm : (n,) each test's mean free-spin torque error, sim minus measured [Nm]
        (NaN where a test has no free-spin window; those tests are left out)
    speeds_rad_s : (n,) each test's head speed in the free spin [rad/s]

    Returns
    -------
    ``{"tests", "mean_missing_Nm", "by_speed": [{"speed_rad_s", "tests", "missing_Nm"}],
    "coulomb_Nm", "viscous_Nms_per_rad", "reading"}``: the coefficients as
    ``{"value", "lo95", "hi95"}`` (None with fewer than two speeds or three tests), and a
    sentence naming what the interval excludes (:func:`read_free_spin`).
    """
    e = np.asarray(errors_Nm, dtype=np.float64)
    w = np.asarray(speeds_rad_s, dtype=np.float64)
    if e.shape != w.shape or e.ndim != 1:
        raise ValueError(f"errors and speeds must be 1-D of one length, got {e.shape} and {w.shape}")
    ok = np.isfinite(e) & np.isfinite(w)
    m, w = -e[ok], w[ok]  # the torque the twin lacks
    out: dict[str, Any] = {"tests": int(m.size), "mean_missing_Nm": float(m.mean()) if m.size else float("nan"), "by_speed": [],
                           "coulomb_Nm": None, "viscous_Nms_per_rad": None}
    for s in np.unique(np.round(w, 6)):
        at = np.isclose(w, s, rtol=0.0, atol=1e-6)
        out["by_speed"].append({"speed_rad_s": float(s), "tests": int(at.sum()), "missing_Nm": float(m[at].mean())})
    spread = (w.max() - w.min()) / max(abs(w.mean()), 1e-12) if m.size else 0.0
    if m.size >= 3 and spread >= MIN_SPEED_SPREAD:
        a = np.column_stack([np.ones_like(w), w])
        coef, *_ = np.linalg.lstsq(a, m, rcond=None)
        dof = m.size - 2
        r = m - a @ coef
        s2 = float(r @ r) / dof if dof > 0 else float("nan")
        cov = s2 * np.linalg.inv(a.T @ a)
        q = float(stats.t.ppf(0.975, dof)) if dof > 0 else float("nan")
        for i, key in enumerate(("coulomb_Nm", "viscous_Nms_per_rad")):
            half = q * math.sqrt(max(float(cov[i, i]), 0.0))
            out[key] = {"value": float(coef[i]), "lo95": float(coef[i] - half), "hi95": float(coef[i] + half)}
    out["reading"] = read_free_spin(out)
    return out


def _excludes_zero(c: dict[str, float] | None) -> bool:
    return c is not None and (c["lo95"] > 0.0 or c["hi95"] < 0.0)


def read_free_spin(chk: dict[str, Any]) -> str:
    """One sentence on :func:`free_spin_check`'s result: which of the dry friction and the
    drag the 95 % intervals pin away from zero, and their sign."""
    c, b = chk["coulomb_Nm"], chk["viscous_Nms_per_rad"]
    if c is None or b is None:
        if not chk["tests"]:
            return "no test has a free-spin window"
        return (f"one head speed only: the twin lacks {chk['mean_missing_Nm']:+.4f} Nm on average in the free spin "
                "(a dry friction and a drag look alike at one speed)")
    parts = []
    if _excludes_zero(b):
        parts.append(f"a viscous drag of {b['value']:+.3g} Nm s/rad [{b['lo95']:+.3g}, {b['hi95']:+.3g}]")
    if _excludes_zero(c):
        parts.append(f"a dry friction of {c['value']:+.4f} Nm [{c['lo95']:+.4f}, {c['hi95']:+.4f}]")
    if not parts:
        return "nothing: neither a dry friction nor a drag is pinned away from zero in the free spin (95 %)"
    return "the twin lacks " + " and ".join(parts) + " whenever the spindle turns (- where it has too much)"
