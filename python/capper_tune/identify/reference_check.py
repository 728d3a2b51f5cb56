"""How typical the reference test's cap sample is of its series: its seat angle and
run-down torque against the other tests, as z-scores (:func:`reference_check`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from capper_tune.identify.cases import Case

__all__ = ["reference_check", "reference_check_text"]



#: a reference sample farther than this many standard deviations from the other tests of
#: its series, in seat angle or run-down torque, is reported as atypical
TYPICAL_SD = 1.5


def _sample_signature(case: Case) -> tuple[float, float]:
    """What a test's sample itself shows, from the measurement alone: the angle its cap
    turns from thread engagement to seat [deg], and its run-down torque [Nm], the median
    measured torque over the middle half of the wrap angle between engagement and the
    slowing (the level that the torque-load rate alpha scales)."""
    al = case.alignment
    cm, em = case.measured
    seat = math.degrees(al.final_wrap_angle_rad - al.engagement_angle_rad)
    w = cm["wrap_deg"].to_numpy()
    e = math.degrees(al.engagement_angle_rad)
    w_slow = float(np.interp(em.t_slowing_s, cm["t_s"].to_numpy(), w)) if math.isfinite(em.t_slowing_s) else float("nan")
    m = (w >= e + 0.25 * (w_slow - e)) & (w <= e + 0.75 * (w_slow - e))
    level = float(np.median(cm["torque_Nm"].to_numpy()[m])) if m.any() else float("nan")
    return seat, level


def _mean_sd(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    return {"mean": float(np.mean(x)) if len(x) else float("nan"), "sd": float(np.std(x, ddof=1)) if len(x) > 1 else 0.0}


def reference_check(cases: Sequence[Case], ref_test: int) -> dict[str, Any]:
    """How typical the reference test's sample is of its series, from the measurements alone.

    A twin that reproduces its reference test carries that sample's own difference from the
    others into every prediction: caps and bottles differ from sample to sample in where
    the cap seats (thread and finish tolerances) and in their torque level. Each test's
    seat angle (engagement to seat) [deg] and run-down torque [Nm] (:func:`_sample_signature`)
    is compared with the *other* tests of its series: z = (x - mean) / sd over them, so an
    outlier does not widen its own yardstick. The reference is flagged when either |z|
    exceeds :data:`TYPICAL_SD` (with at least three tests in its series); the most typical
    test of each series (smallest z_seat^2 + z_torque^2) is named, as the reference a
    second fit could use.
    """
    sig = {c.test: (c.series, *_sample_signature(c)) for c in cases}
    if ref_test not in sig:
        raise KeyError(ref_test)
    stats: dict[str, dict[str, Any]] = {}
    z: dict[int, tuple[float, float]] = {}
    others: dict[int, list[dict[str, float]]] = {}  # mean and sd of the other tests
    for s in dict.fromkeys(v[0] for v in sig.values()):
        tests = [t for t, v in sig.items() if v[0] == s]
        cols = np.array([[sig[t][1], sig[t][2]] for t in tests])
        for i, t in enumerate(tests):
            rest = np.delete(cols, i, axis=0)
            others[t] = ms = [_mean_sd(rest[:, j]) for j in range(2)]
            if len(rest) < 2:
                z[t] = (0.0, 0.0)
                continue
            z[t] = tuple(float((x - m["mean"]) / m["sd"]) if m["sd"] > 0 and math.isfinite(x) else 0.0 for x, m in zip(cols[i], ms, strict=True))
        typical = min(tests, key=lambda t: z[t][0] ** 2 + z[t][1] ** 2)
        stats[s] = {"tests": len(tests),
                    "seat_angle_deg": _mean_sd(cols[:, 0]), "rundown_torque_Nm": _mean_sd(cols[:, 1]),
                    "most_typical_test": typical}
    series, seat, level = sig[ref_test]
    zs, zl = z[ref_test]
    return {
        "test": ref_test,
        "series": series,
        "seat_angle_deg": seat,
        "seat_angle_z": zs,
        "rundown_torque_Nm": level,
        "rundown_torque_z": zl,
        "others": {"tests": stats[series]["tests"] - 1, "seat_angle_deg": others[ref_test][0], "rundown_torque_Nm": others[ref_test][1]},
        "atypical": bool(max(abs(zs), abs(zl)) > TYPICAL_SD and stats[series]["tests"] >= 3),
        "series_stats": stats,
    }


def reference_check_text(chk: Mapping[str, Any]) -> str:
    """Two lines for the terminal: the reference sample against its series, and the verdict."""
    sa, rt = chk["others"]["seat_angle_deg"], chk["others"]["rundown_torque_Nm"]
    line = (f"reference check: test {chk['test']} seats {chk['seat_angle_deg']:.1f} deg after engagement "
            f"({chk['seat_angle_z']:+.1f} sd from the other {chk['series']} tests, {sa['mean']:.1f} +- {sa['sd']:.1f} deg), "
            f"run-down torque {chk['rundown_torque_Nm']:.3f} Nm ({chk['rundown_torque_z']:+.1f} sd; {rt['mean']:.3f} +- {rt['sd']:.3f} Nm)")
    typical = ", ".join(f"{s} test {v['most_typical_test']}" for s, v in chk["series_stats"].items())
    if chk["atypical"]:
        return line + f"\n  an atypical sample: its difference carries into every prediction; most typical: {typical}"
    return line + f"\n  a typical sample (most typical: {typical})"
