"""Settings read off a drive trace rather than fitted: the speed sensor's disturbance,
the drive's own speed-PI gains (from its logged i_q reference) and the drive switch-off
after a stall. They are the same for every test of a machine.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from capper_tune.identify.align import Alignment
from capper_tune.identify.cases import _RPM
from capper_tune.io.trace import Trace

__all__ = ["measured_settings"]



def sensor_disturbance(trace: Trace, al: Alignment, max_harmonic: int = 4) -> dict[str, float] | None:
    """The speed sensor's error, measured as the sensor's speed minus the derivative of the
    angle counter, against the head angle since rotation start, on the constant-speed
    stretch before engagement: the dominant harmonic k, amplitude [rpm] and phase [rad] of
    A sin(k theta + phase). The difference of two measurements of one speed, so the speed
    loop's reaction to the disturbance cancels out."""
    f = trace.frame
    t = f["time_s"].to_numpy()
    th = f["rot_angle_rad"].to_numpy()
    w = f["rot_speed_rad_s"].to_numpy()
    m = (t > al.t_rot_start_s + 0.08) & (t < al.t_engage_s - 0.005)
    if m.sum() < 50:
        return None
    x = th[m] - np.interp(al.t_rot_start_s, t, th)
    if x[-1] - x[0] < 2 * math.pi:
        return None
    d = w[m] - np.gradient(th, t)[m]
    cols = [np.ones_like(x)] + [g(k * x) for k in range(1, max_harmonic + 1) for g in (np.sin, np.cos)]
    c, *_ = np.linalg.lstsq(np.column_stack(cols), d, rcond=None)
    amps = [math.hypot(c[2 * k - 1], c[2 * k]) for k in range(1, max_harmonic + 1)]
    k = int(np.argmax(amps)) + 1
    resid = d - np.column_stack(cols) @ c
    if amps[k - 1] < 3.0 * float(np.std(resid)) / math.sqrt(len(d) / 2):  # not significant
        return None
    return {"speed_dist_amp_rpm": amps[k - 1] * _RPM, "speed_dist_per_rev": float(k), "speed_dist_phase_rad": math.atan2(c[2 * k], c[2 * k - 1])}


def speed_pi_gains(trace: Trace, al: Alignment, pole_pairs: float, i_lim: float) -> dict[str, float] | None:
    """The drive's own rotational speed PI, identified from its logged current reference:
    i_q* = K_p e + K_i int(e) dt + c, with e = P (omega_ref - omega_meas) the electrical speed
    error the controller sees, by least squares over the turning phase where the output is
    not at its limit. Returned only when the law explains the log (R^2 > 0.98)."""
    f = trace.frame
    t = f["time_s"].to_numpy()
    e = pole_pairs * (f["ref_rot_speed_rad_s"].to_numpy() - f["rot_speed_rad_s"].to_numpy())
    iq = f["iq_ref_rot_A"].to_numpy()
    ie = np.concatenate([[0.0], np.cumsum(0.5 * (e[1:] + e[:-1]) * np.diff(t))])
    m = (t > al.t_rot_start_s + 0.05) & (t < al.t_stop_s - 0.003) & (np.abs(iq) < 0.95 * i_lim)
    if m.sum() < 50:
        return None
    x = np.column_stack([e[m], ie[m], np.ones(m.sum())])
    c, *_ = np.linalg.lstsq(x, iq[m], rcond=None)
    r2 = 1.0 - float(np.var(iq[m] - x @ c)) / max(float(np.var(iq[m])), 1e-12)
    if r2 < 0.98 or c[0] <= 0 or c[1] < 0:
        return None
    return {"rot_kp": float(c[0]), "rot_ki": float(c[1])}


def drive_release(trace: Trace, al: Alignment) -> float | None:
    """How long after the head stops the drive ends the closure [s]: the reference leaves
    the closure speed towards zero (the drive switches the spindle off)."""
    f = trace.frame
    t, ref = f["time_s"].to_numpy(), f["ref_rot_speed_rad_s"].to_numpy()
    lvl = al.closure_speed_rad_s if math.isfinite(al.closure_speed_rad_s) else None
    if not lvl:
        return None
    after = (t > al.t_stop_s) & (ref < 0.98 * lvl)
    if not after.any():
        return None
    i = int(np.argmax(after))
    return float(t[max(i - 1, 0)] - al.t_stop_s) if t[i] - al.t_stop_s > 0 else None


def measured_settings(trace: Trace, al: Alignment, machine: Any = None, i_lim: float | None = None) -> dict[str, float]:
    """Model settings the trace records directly: the reference rate limit [rpm/s] (fitted
    on the rotation-start ramp), the speed-sensor disturbance (:func:`sensor_disturbance`)
    and the drive's speed PI gains (:func:`speed_pi_gains`)."""
    f = trace.frame
    t, ref = f["time_s"].to_numpy(), f["ref_rot_speed_rad_s"].to_numpy()
    top = al.head_speed_rad_s if math.isfinite(al.head_speed_rad_s) else np.nanmax(ref)
    i0 = int(np.searchsorted(t, al.t_rot_start_s))
    seg = slice(max(i0 - 2, 0), i0 + 200)
    ts, rs = t[seg], ref[seg]
    m = (rs > 0.05 * top) & (rs < 0.95 * top)
    out: dict[str, float] = {}
    if m.sum() >= 3:
        slope = float(np.polyfit(ts[m], rs[m], 1)[0])
        if slope > 0:
            out["rot_ref_ramp_rpm_per_s"] = slope * _RPM
    d = sensor_disturbance(trace, al)
    if d:
        out.update(d)
    rel = drive_release(trace, al)
    if rel is not None:
        out["stall_release_s"] = rel
    if machine is not None and i_lim is not None:
        g = speed_pi_gains(trace, al, machine.rotational.motor.pole_pairs, i_lim)
        if g:
            out.update(g)
    return out
