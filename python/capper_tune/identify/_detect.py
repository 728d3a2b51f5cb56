"""Event detection for the alignment: the command levels of a trace, ramp times, the
fit of cam angle 0 against the cam table, and downward crossings.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize_scalar

from capper_tune.errors import InputError
from capper_tune.io.cam import Cam
from capper_tune.io.trace import Trace

# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _fail(trace: Trace, msg: str, column: str | None = None) -> InputError:
    col = trace.channels.get(column) if column else None
    return InputError(msg, path=trace.path, column=col)


def _ramp_time(t: np.ndarray, y: np.ndarray, i0: int, i1: int, y_from: float, y_to: float) -> float:
    """Back-extrapolated start of a ramp of ``y`` from ``y_from`` to ``y_to``.

    ``i0`` is the last sample at ``y_from`` and ``i1`` the first sample at ``y_to``; the
    samples strictly between them lie on the ramp. A line is fitted to them (time against
    value) and evaluated at ``y_from``. With one ramp sample the line goes through that
    sample and the mid-point of the step; with none, the mid-point between i0 and i1 is
    returned.
    """
    inner = np.arange(i0 + 1, i1)
    if len(inner) >= 2:
        p = np.polyfit(y[inner], t[inner], 1)
        return float(np.polyval(p, y_from))
    if len(inner) == 1:
        k = int(inner[0])
        frac = (y[k] - y_from) / (y_to - y_from)
        dt = t[i1] - t[i0]
        # assume the ramp spans [i0, i1] linearly through sample k
        return float(t[k] - frac * dt) if 0 < frac < 1 else float(0.5 * (t[i0] + t[i1]))
    return float(0.5 * (t[i0] + t[i1]))


def _levels(trace: Trace) -> tuple[int, int, float, int, int, float]:
    """Segment the reference speed: rotation start ramp and slowing ramp.

    Returns (i_last_zero, i_first_head, head_level, i_last_head, i_first_closure,
    closure_level) as sample indices and rad/s.
    """
    f = trace.frame
    r = f["ref_rot_speed_rad_s"].to_numpy()
    rmax = float(np.max(np.abs(r)))
    tol = 1e-6 * rmax
    moving = np.abs(r) > tol
    i_first = int(np.argmax(moving))
    if i_first == 0:
        raise _fail(
            trace,
            "the reference rotational speed is already non-zero at the start; "
            "the trace does not show the rotation start",
            "ref_rot_speed_rad_s",
        )
    i_last_zero = i_first - 1
    head = float(np.median(r[r >= 0.98 * rmax]))
    reached = np.nonzero(r[i_first:] >= head - tol)[0]
    if len(reached) == 0:
        raise _fail(
            trace, "the reference rotational speed never reaches its plateau", "ref_rot_speed_rad_s"
        )
    i_head = i_first + int(reached[0])
    below = np.nonzero(r[i_head:] < head - max(tol, 1e-3 * head))[0]
    if len(below) == 0:
        raise _fail(
            trace,
            "the reference speed never slows down to the closure speed",
            "ref_rot_speed_rad_s",
        )
    i_last_head = i_head + int(below[0]) - 1
    # the ramp ends where the reference stops changing
    d = np.abs(np.diff(r))
    flat = np.nonzero(d[i_last_head + 1 :] <= tol)[0]
    if len(flat) == 0:
        raise _fail(
            trace, "the reference speed never settles at the closure speed", "ref_rot_speed_rad_s"
        )
    i_closure = i_last_head + 1 + int(flat[0])
    closure = float(r[i_closure])
    if not (0 < closure < head):
        raise _fail(
            trace,
            f"closure speed level {closure:.4g} rad/s is not between 0 and the "
            f"head speed {head:.4g} rad/s",
            "ref_rot_speed_rad_s",
        )
    return i_last_zero, i_head, head, i_last_head, i_closure, closure


def _descent(cam: Cam) -> tuple[np.ndarray, np.ndarray]:
    """Table points of the whole descent: last top point to the first bottom point."""
    h = cam.height_m
    i_bot = int(np.argmin(h))
    top = float(np.max(h[: i_bot + 1]))
    tops = np.nonzero(h[: i_bot + 1] >= top - 1e-9)[0]
    i_top = int(tops[-1])
    if i_bot - i_top < 2:
        raise InputError("the cam table has no descent", path=cam.path)
    return cam.angle_rad[i_top : i_bot + 1], h[i_top : i_bot + 1]


def _fit_cam0(trace: Trace, cam: Cam, omega: float, t_rot_start: float) -> tuple[float, float]:
    f = trace.frame
    t = f["time_s"].to_numpy()
    rh = f["ref_height_m"].to_numpy()
    phis, hs = _descent(cam)
    tau = phis / omega

    def obj(t0: float) -> float:
        return float(np.mean((np.interp(t0 + tau, t, rh) - hs) ** 2))

    dt = float(np.median(np.diff(t)))
    period = 2.0 * math.pi / omega
    lo = max(t[0] - tau[0], t_rot_start - period)
    hi = min(t[-1] - tau[-1], t_rot_start + 0.05 * period)
    if not hi > lo:
        raise _fail(
            trace,
            "the trace does not cover the cam descent before the rotation start",
            "ref_height_m",
        )
    grid = np.arange(lo, hi + 0.5 * dt, dt)
    grid = grid[grid <= hi]
    if len(grid) == 0:
        grid = np.array([lo])
    vals = np.array([obj(g) for g in grid])
    ib = int(np.argmin(vals))
    a, b = max(grid[ib] - dt, lo), min(grid[ib] + dt, hi)
    if b > a:
        res = minimize_scalar(obj, bounds=(a, b), method="bounded", options={"xatol": 1e-7})
        t0, v = (
            (float(res.x), float(res.fun)) if res.fun <= vals[ib] else (float(grid[ib]), vals[ib])
        )
    else:
        t0, v = float(grid[ib]), float(vals[ib])
    rms = math.sqrt(v)
    stroke = float(np.max(hs) - np.min(hs))
    if rms > 0.05 * stroke:
        raise _fail(
            trace,
            f"the cam reference does not match the cam sheet {cam.name} "
            f"(RMS {rms * 1e3:.3g} mm over the descent)",
            "ref_height_m",
        )
    return t0, rms


def _crossing_down(t: np.ndarray, y: np.ndarray, level: float, i_from: int) -> float | None:
    above = y >= level
    idx = np.nonzero(above[i_from:-1] & ~above[i_from + 1 :])[0]
    if len(idx) == 0:
        return None
    i = i_from + int(idx[0])
    frac = (y[i] - level) / (y[i] - y[i + 1])
    return float(t[i] + frac * (t[i + 1] - t[i]))
