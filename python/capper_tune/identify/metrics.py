"""Comparing a simulation with a measured test (DESIGN.md, "Measured data: alignment and
metrics"). Every error is simulation minus measurement, with its unit in the key.

Both sides are first put on one footing, a *comparison frame* on the simulation's time
axis (cam angle 0 at t = 0) with the columns ``t_s, wrap_deg, speed_rpm, torque_Nm,
height_mm, vert_torque_Nm``, plus their events (contact, slowing, stop, final wrap).

Metrics:

``final_angle_error_deg``
    final wrap angle (head angle since contact).
``closure_time_error_ms``
    time from slowing (the reference leaving the head speed) to the head stopping (the
    wrap angle within 0.5 deg of its final value).
``torque_angle_rms_Nm``
    RMS difference of the rotational torque against the wrap angle, each curve smoothed
    by averaging it in 5-degree bins while the head turns (contact to stop), over the bins
    both curves cover.
``vertical_position_rms_mm``
    RMS height difference over the capping window (measured contact to measured stop).
``speed_rms_rpm``
    RMS head-speed difference from rotation start to the later of the two stops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from capper_tune.identify.align import Alignment, aligned_frame
from capper_tune.io.trace import Trace
from capper_tune.twin.sim import SimResult

__all__ = ["Events", "METRICS", "compare", "measured_comparison", "sim_comparison", "torque_angle_curve"]



METRICS = (
    "final_angle_error_deg",
    "closure_time_error_ms",
    "torque_angle_rms_Nm",
    "vertical_position_rms_mm",
    "speed_rms_rpm",
)
BIN_DEG = 5.0
_R2D = 180.0 / math.pi
_RPM = 60.0 / (2.0 * math.pi)


@dataclass(frozen=True)
class Events:
    """Event times on the simulation time axis [s] and the final wrap angle [deg]."""

    t_rot_start_s: float
    t_contact_s: float
    t_slowing_s: float
    t_stop_s: float
    final_wrap_deg: float

    @property
    def closure_time_ms(self) -> float:
        return (self.t_stop_s - self.t_slowing_s) * 1e3


def measured_comparison(trace: Trace, al: Alignment) -> tuple[pd.DataFrame, Events]:
    """Comparison frame and events of a measured test."""
    f = aligned_frame(trace, al)
    cf = pd.DataFrame(
        {
            "t_s": f["t_sim_s"].to_numpy(),
            "wrap_deg": f["wrap_angle_rad"].to_numpy() * _R2D,
            "speed_rpm": f["rot_speed_rad_s"].to_numpy() * _RPM,
            "torque_Nm": f["rot_torque_Nm"].to_numpy(),
            "height_mm": f["height_m"].to_numpy() * 1e3,
            "vert_torque_Nm": f["vert_torque_Nm"].to_numpy(),
            "iq_ref_rot_A": f["iq_ref_rot_A"].to_numpy(),
        }
    )
    ev = Events(al.t_rot_start_sim_s, al.t_contact_sim_s, al.t_slowing_sim_s, al.t_stop_sim_s, al.final_wrap_angle_rad * _R2D)
    return cf, ev


def sim_comparison(res: SimResult) -> tuple[pd.DataFrame, Events]:
    """Comparison frame and events of a simulation run."""
    t = res.si("time_s")
    head = res.si("head_angle_rad")
    # head angle since contact, negative before it, as for a measured trace
    wrap = head - np.interp(res.summary["t_contact_s"], t, head)
    cf = pd.DataFrame(
        {
            "t_s": t,
            "wrap_deg": wrap * _R2D,
            # the speed sensor's output, as the measured channel is (sensor error included)
            "speed_rpm": res.si("head_speed_meas_rad_s") * _RPM,
            "torque_Nm": res.si("rot_torque_Nm"),
            "height_mm": res.si("height_m") * 1e3,
            "vert_torque_Nm": res.si("vert_torque_Nm"),
            "iq_ref_rot_A": res.si("iq_ref_rot_A"),
        }
    )
    s = res.summary
    t_rot = res.config.recipe.rotation_start_cam_deg / res.config.recipe.cam_speed_deg_s
    ev = Events(t_rot, s["t_contact_s"], s["t_slowing_s"], s["t_stop_s"], s["final_wrap_angle_deg"])
    return cf, ev


def torque_angle_curve(cf: pd.DataFrame, ev: Events) -> pd.Series:
    """Mean torque per 5-degree wrap-angle bin while the head turns (contact to stop)."""
    t_end = ev.t_stop_s if math.isfinite(ev.t_stop_s) else cf["t_s"].iloc[-1]
    m = (cf["t_s"] >= ev.t_contact_s) & (cf["t_s"] <= t_end) & (cf["wrap_deg"] >= 0)
    b = np.floor(cf["wrap_deg"][m].to_numpy() / BIN_DEG).astype(int)
    return pd.Series(cf["torque_Nm"][m].to_numpy()).groupby(b).mean()


def _rms_on(t_meas: np.ndarray, y_meas: np.ndarray, t_sim: np.ndarray, y_sim: np.ndarray, lo: float, hi: float) -> float:
    m = (t_meas >= lo) & (t_meas <= hi)
    if not m.any():
        return float("nan")
    d = np.interp(t_meas[m], t_sim, y_sim) - y_meas[m]
    return float(np.sqrt(np.mean(d * d)))


def compare(sim: tuple[pd.DataFrame, Events], meas: tuple[pd.DataFrame, Events]) -> dict[str, float]:
    """The five metrics, simulation minus measurement (RMS values are >= 0)."""
    (cs, es), (cm, em) = sim, meas
    ts, tm = cs["t_s"].to_numpy(), cm["t_s"].to_numpy()
    ca, cb = torque_angle_curve(cs, es), torque_angle_curve(cm, em)
    common = ca.index.intersection(cb.index)
    tq = float(np.sqrt(np.mean((ca[common] - cb[common]) ** 2))) if len(common) else float("nan")
    t_hi = max(em.t_stop_s, es.t_stop_s if math.isfinite(es.t_stop_s) else ts[-1])
    return {
        "final_angle_error_deg": es.final_wrap_deg - em.final_wrap_deg,
        "closure_time_error_ms": es.closure_time_ms - em.closure_time_ms,
        "torque_angle_rms_Nm": tq,
        "vertical_position_rms_mm": _rms_on(tm, cm["height_mm"].to_numpy(), ts, cs["height_mm"].to_numpy(), em.t_contact_s, em.t_stop_s),
        "speed_rms_rpm": _rms_on(tm, cm["speed_rpm"].to_numpy(), ts, cs["speed_rpm"].to_numpy(), em.t_rot_start_s, t_hi),
    }
