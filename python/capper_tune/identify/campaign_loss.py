"""The loss terms of one run of the campaign fit and diagnose, with numpy only (the
fast twins of :func:`capper_tune.identify.metrics.compare` and of the diagnose's vertical
residual, checked against them in the tests), and the free spin before contact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from capper_tune.identify.cases import Case
from capper_tune.identify.metrics import BIN_DEG, torque_angle_curve
from capper_tune.twin.sim import SimResult

__all__ = ["FREE_SPIN_FRACTION", "FREE_SPIN_GUARD_S", "SPIN_SCALE", "VERT_SCALE", "fast_free_spin_error", "fast_loss_metrics",
           "fast_vert_rms", "free_spin_window", "spin_term", "vert_term"]

#: scale of the vertical torque residual in the campaign diagnose's loss [Nm] (that of
#: the single-test diagnose, :data:`capper_tune.identify.diagnose.scoring.DIAG_SCALES`)
VERT_SCALE = 0.03
#: scale of the free-spin torque error [Nm] (the measured mean over the window has a
#: standard error of about 0.003 Nm on 120-160 samples of 0.02-0.04 Nm noise), and the window
SPIN_SCALE = 0.01
FREE_SPIN_FRACTION = 0.4
FREE_SPIN_GUARD_S = 0.005


@dataclass
class _Measured:
    """What the loss needs of a measured test, computed once."""

    final_deg: float
    closure_ms: float
    bins: np.ndarray  # the measured torque-angle curve's bins
    curve: np.ndarray  # its mean torque per bin
    vt_t: np.ndarray | None = None  # the vertical channel's times, 50 ms before contact to the stop [s]
    vt_y: np.ndarray | None = None  # its measured vertical torque there [Nm]
    vt_pre: np.ndarray | None = None  # the 50 ms before contact (the reference level)
    vt_win: np.ndarray | None = None  # contact to the stop
    fs_window: tuple[float, float] | None = None  # the free spin before contact [s]
    fs_torque: float = float("nan")  # the measured mean torque there [Nm]
    #: the measured curve by bin number (0 to the last bin; NaN where it has none) and
    #: where it has one: :func:`fast_loss_metrics`' lookup of the bins both curves have
    dense: np.ndarray = field(default_factory=lambda: np.zeros(0))
    has: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __post_init__(self) -> None:
        if len(self.bins) and self.bins.min() >= 0:
            self.dense = np.full(int(self.bins.max()) + 1, np.nan)
            self.dense[self.bins] = self.curve
            self.has = np.zeros(len(self.dense), dtype=bool)
            self.has[self.bins] = True


def _measured(case: Case) -> _Measured:
    cm, em = case.measured
    cb = torque_angle_curve(cm, em)
    t = cm["t_s"].to_numpy()
    keep = (t >= em.t_contact_s - 0.05) & (t <= em.t_stop_s)
    tk = t[keep]
    win = free_spin_window(case)
    fs = (t >= win[0]) & (t <= win[1])
    fs_tq = float(cm["torque_Nm"].to_numpy()[fs].mean()) if fs.any() else float("nan")
    return _Measured(em.final_wrap_deg, em.closure_time_ms, cb.index.to_numpy(dtype=np.int64), cb.to_numpy(dtype=np.float64),
                     tk, cm["vert_torque_Nm"].to_numpy()[keep], tk < em.t_contact_s, tk >= em.t_contact_s, win, fs_tq)


def free_spin_window(case: Case) -> tuple[float, float]:
    """The spindle's free spin before contact [s]: the last :data:`FREE_SPIN_FRACTION` of
    the time from the rotation start to the measured contact, ending
    :data:`FREE_SPIN_GUARD_S` before contact (past the spin-up ramp: the head turns at its
    speed, no cap on it). Its mean torque is the spindle's friction whenever it turns (and
    a torque-constant or inertia error shows differently there than under load)."""
    _, em = case.measured
    t_rot = case.config.recipe.rotation_start_cam_deg / case.config.recipe.cam_speed_deg_s
    t1 = em.t_contact_s - FREE_SPIN_GUARD_S
    return (t1 - FREE_SPIN_FRACTION * (em.t_contact_s - t_rot), t1)


def fast_free_spin_error(meas: _Measured, res: SimResult) -> float:
    """Mean rotational torque over the measured free-spin window, sim minus meas [Nm]."""
    assert meas.fs_window is not None
    t = res.si("time_s")  # ascending: the window's rows are one slice
    lo, hi = np.searchsorted(t, meas.fs_window[0], "left"), np.searchsorted(t, meas.fs_window[1], "right")
    if hi <= lo:
        return float("nan")
    return float(res.si("rot_torque_Nm")[lo:hi].mean()) - meas.fs_torque


def spin_term(v: float) -> float:
    """The free-spin torque's term of the diagnose loss: (error / SPIN_SCALE)^2, 1e4 when missing."""
    return 1e4 if not math.isfinite(v) else (v / SPIN_SCALE) ** 2


def fast_vert_rms(meas: _Measured, res: SimResult) -> float:
    """RMS of :func:`capper_tune.identify.diagnose.scoring.vert_residual` with numpy only
    [Nm]: the vertical torque's residual over contact to the measured stop, relative to its
    mean over the 50 ms before contact (the channel that shows an axial force)."""
    assert meas.vt_t is not None and meas.vt_y is not None and meas.vt_pre is not None and meas.vt_win is not None
    if not meas.vt_win.any():
        return float("nan")
    d = np.interp(meas.vt_t, res.si("time_s"), res.si("vert_torque_Nm")) - meas.vt_y
    r = d[meas.vt_win] - (d[meas.vt_pre].mean() if meas.vt_pre.any() else 0.0)
    return float(np.sqrt(np.mean(r * r)))


def vert_term(v: float) -> float:
    """The vertical channel's term of the diagnose loss: (rms / VERT_SCALE)^2, 1e4 when missing."""
    return 1e4 if not math.isfinite(v) else (v / VERT_SCALE) ** 2


def fast_loss_metrics(meas: _Measured, res: SimResult) -> dict[str, float]:
    """The three loss metrics of :func:`capper_tune.identify.metrics.compare` (final angle,
    closure time, torque-angle RMS) with numpy only; equal to theirs (``tests``)."""
    s = res.summary
    t = res.si("time_s")
    head = res.si("head_angle_rad")
    wrap_deg = (head - np.interp(s["t_contact_s"], t, head)) * (180.0 / math.pi)
    t_stop = s["t_stop_s"]
    t_end = t_stop if math.isfinite(t_stop) else t[-1]
    msk = (t >= s["t_contact_s"]) & (t <= t_end) & (wrap_deg >= 0)
    b = np.floor(wrap_deg[msk] / BIN_DEG).astype(np.int64)
    tq = res.si("rot_torque_Nm")[msk]
    tq_rms = float("nan")
    if len(b):
        cnt = np.bincount(b)
        sums = np.bincount(b, weights=tq)
        k = min(len(cnt), len(meas.has))
        both = (cnt[:k] > 0) & meas.has[:k]  # the bins both curves have, ascending
        if both.any():
            sim_c = sums[:k][both] / cnt[:k][both]
            meas_c = meas.dense[:k][both]
            tq_rms = float(np.sqrt(np.mean((sim_c - meas_c) ** 2)))
    closure = (t_stop - s["t_slowing_s"]) * 1e3
    return {
        "final_angle_error_deg": s["final_wrap_angle_deg"] - meas.final_deg,
        "closure_time_error_ms": closure - meas.closure_ms,
        "torque_angle_rms_Nm": tq_rms,
    }


