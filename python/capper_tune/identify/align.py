"""Automatic alignment of a measured drive trace to the cycle.

The traces start at random points of the cycle and the angle counter carries an
arbitrary offset. Every event is estimated from the data itself, in the trace's own time
base, without latency bias:

``t_cam0_s``
    The time of cam angle 0. The measured cam reference ``ref_height_m`` is matched against
    the cam table h(phi): the objective is the mean squared difference between the trace
    (linearly interpolated) at ``t0 + phi_k / omega_cam`` and h(phi_k) over the table points
    phi_k of the whole descent (from the last top point to the first bottom point). It is
    evaluated on a grid of one sample and refined with ``scipy.optimize.minimize_scalar``.
    Only shifts within one cam revolution before the rotation start are considered, which
    picks the descent of this capping when a trace holds more than one.
``t_rot_start_s``
    The reference rotational speed is a steep rate-limited ramp: a straight line is
    fitted to the samples strictly inside the ramp and extrapolated back to 0 (for a true
    step, the midpoint between the last 0 and the first non-zero sample).
``t_contact_s``
    The first downward crossing of the contact height by the measured cam reference,
    linearly interpolated between samples.
``angle_offset_rad``
    The measured angle at ``t_contact_s``; wrap angle = rot_angle - angle_offset.
``engagement_angle_rad``
    The measured rotational torque is taken against the wrap angle on a window from up
    to two head revolutions before contact (once the start transient has settled) to the
    slowing. The speed sensor's angle-locked disturbance reaches the torque through the
    speed loop as a ripple at the same harmonics of the counter angle; that ripple is
    fitted on the no-load part of the window (harmonics 1..4, least squares) and
    subtracted, then :func:`capper_tune.io.onset.detect_onset` finds where the torque
    leaves its baseline (hinge least-squares fit, back-extrapolated to the baseline; a
    second pass refits the ripple on everything before the first estimate). Working in
    the angle domain, the estimate does not grow with the head speed. The hinge fit is
    itself the smoother: a zero-phase pre-smoothing (Savitzky-Golay, 7 samples) was
    tried and moved the estimate ~0.5-1 ms early on synthetic traces with a 3 ms torque
    rise, so the torque enters the fit unsmoothed. On synthetic traces with the measured
    noise (0.012 Nm) and a stiff speed loop the error is unbiased to within 0.2 ms with
    ~0.5 ms rms at 300 and 600 rpm. With the lab's own soft speed PI the torque rises
    more slowly after the onset, and the estimate comes late by about 0.75 ms: +1.35 deg
    at 300 rpm and +2.2 deg at 500 rpm on a synthetic campaign with that controller
    (scatter +-0.2 deg). The fits' engagement offset takes up the part at the reference
    test's speed. When the slowing comes within half a revolution of contact (a drag
    that trips the slowing torque right at engagement), the settling of the start
    transient is judged on the samples before the slowing only, so the engagement is
    found on the data at head speed that exists (:func:`_baseline_start`).

    A torque periodic in the wrap angle that acts from contact (an eccentric cap or head)
    swings the torque before the thread engages, and the detector would take its first
    rise for the onset. It is seen through over a campaign (:func:`align_lab`): each
    test's run-down (120 deg past the engagement to the slowing) gives its harmonics of
    the wrap angle; per series, harmonic k is taken as acting from contact when its mean
    is nonzero (Hotelling's T^2, p < 0.01) and its phase is more consistent across the
    tests as locked to contact than as locked to the engagement. The thread torque's own
    harmonics move with the engagement angle, which differs from test to test, so they
    are refused. The series is then aligned again with that torque removed from contact
    on. On synthetic campaigns with 0.05 Nm at 3 or 4/rev, or 0.03 Nm at 2/rev, this brings
    the mean engagement error from 20, 14 and 4.6 deg to 1.8, 1.5 and 2.4 deg. On six
    synthetic campaigns without one, and on the bundled lab, it finds nothing and changes
    nothing.
``t_slowing_s``
    The start of the ramp of the reference from the head speed towards the closure
    speed, back-extrapolated like the rotation start.
``t_stop_s`` and ``final_wrap_angle_rad``
    The final wrap angle is the median of the settled tail; the head stops at the last
    time the wrap angle is below final - 0.5 deg (linearly interpolated), which relies on
    the angle counter rather than on the noisy speed channel. Both are taken while the
    drive is on: when the head turns on after the drive has switched the spindle off
    (seen on a machine whose head is driven by something other than its motor once the
    drive lets go), the search ends at the switch-off and the motion after it is kept
    as ``moved_after_switch_off_deg``.
``closure_torque_Nm``
    The median measured torque while stalled, between ``t_stop_s`` and the reference
    returning to 0 (or the end of the trace).

:func:`speed_disturbance` characterises the known disturbance of the rotational speed
sensor: at constant reference speed, the measured speed minus its one-revolution moving
average, analysed against the counter angle (harmonics per revolution) and in time (FFT).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import minimize_scalar

from capper_tune.errors import InputError
from capper_tune.identify._detect import _crossing_down, _fail, _fit_cam0, _levels, _ramp_time
from capper_tune.identify.periodic import (
    _moving_average,
    _periodic_torque,
    _ripple_model,
    _rundown_harmonics,
    _smooth,
    contact_periodic,
)
from capper_tune.io.cam import Cam
from capper_tune.io.campaign import Lab
from capper_tune.io.machine import Machine
from capper_tune.io.onset import detect_onset
from capper_tune.io.plan import TestRow
from capper_tune.io.trace import Trace

__all__ = ["Alignment", "STOP_TOLERANCE_RAD", "align_trace", "aligned_frame", "speed_disturbance"]



#: the head counts as stopped once it is within this angle of its final wrap angle [rad]
STOP_TOLERANCE_RAD = math.radians(0.5)
#: relative speed error below which the start transient counts as settled
SETTLE_TOLERANCE = 0.03
#: head revolutions of no-load baseline before contact used for the engagement detection
BASELINE_REVS = 2.0


@dataclass(frozen=True)
class Alignment:
    """Events of one capping test, in SI units.

    Times are in the trace's own time base (``t_sim = t - t_cam0_s``); angles are wrap
    angles (head angle since contact) unless stated otherwise.

    Attributes
    ----------
    t_cam0_s
        Trace time of cam angle 0 [s].
    t_rot_start_s
        Rotation start: the reference speed ramp extrapolated back to 0 [s].
    t_contact_s
        The cam reference crosses the contact height [s].
    angle_offset_rad
        Measured counter angle at contact [rad].
    engagement_angle_rad
        Wrap angle at which the thread engages (torque leaves its baseline) [rad].
    t_engage_s
        Time of the engagement [s].
    t_slowing_s
        Start of the reference ramp from head speed to closure speed [s].
    slowing_torque_measured_Nm
        Smoothed measured rotational torque at ``t_slowing_s`` [Nm].
    t_stop_s
        The head stops (last time the wrap is below final - 0.5 deg) [s].
    final_wrap_angle_rad
        Final wrap angle [rad].
    closure_time_s
        ``t_stop_s - t_slowing_s`` [s].
    closure_torque_Nm
        Measured torque plateau at stall [Nm].
    head_speed_rad_s
        Measured reference plateau before slowing [rad/s].
    closure_speed_rad_s
        Measured reference level after slowing [rad/s].
    cam_fit_rms_m
        RMS difference between the cam reference and the shifted cam table [m].
    moved_after_switch_off_deg
        How far the head turned on after the drive switched the spindle off (0 when it
        stayed within the stop tolerance); the stop and final angle are taken before the
        switch-off [deg].
    """

    t_cam0_s: float
    t_rot_start_s: float
    t_contact_s: float
    angle_offset_rad: float
    engagement_angle_rad: float
    t_engage_s: float
    t_slowing_s: float
    slowing_torque_measured_Nm: float
    t_stop_s: float
    final_wrap_angle_rad: float
    closure_time_s: float
    closure_torque_Nm: float
    head_speed_rad_s: float = float("nan")
    closure_speed_rad_s: float = float("nan")
    cam_fit_rms_m: float = float("nan")
    moved_after_switch_off_deg: float = 0.0

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if k in ("head_speed_rad_s", "closure_speed_rad_s", "cam_fit_rms_m"):
                continue
            if not math.isfinite(v):
                raise InputError(f"alignment quantity {k} is not finite", key=k)

    def to_sim(self, t_s: float | np.ndarray) -> float | np.ndarray:
        """Convert trace time(s) to simulation time (cam angle 0 at t = 0) [s]."""
        return t_s - self.t_cam0_s

    @property
    def t_rot_start_sim_s(self) -> float:
        """Rotation start in simulation time [s]."""
        return self.t_rot_start_s - self.t_cam0_s

    @property
    def t_contact_sim_s(self) -> float:
        """Contact in simulation time [s]."""
        return self.t_contact_s - self.t_cam0_s

    @property
    def t_engage_sim_s(self) -> float:
        """Engagement in simulation time [s]."""
        return self.t_engage_s - self.t_cam0_s

    @property
    def t_slowing_sim_s(self) -> float:
        """Slowing in simulation time [s]."""
        return self.t_slowing_s - self.t_cam0_s

    @property
    def t_stop_sim_s(self) -> float:
        """Head stop in simulation time [s]."""
        return self.t_stop_s - self.t_cam0_s

    def as_dict(self) -> dict[str, float]:
        """All fields as a plain dict."""
        return asdict(self)


# --------------------------------------------------------------------------------------
# alignment
# --------------------------------------------------------------------------------------


def align_trace(trace: Trace, row: TestRow, machine: Machine, cam: Cam, periodic: Mapping[int, complex] | None = None) -> Alignment:
    """Align one measured test (see the module docstring for the methods).

    Parameters
    ----------
    trace
        The drive trace.
    row
        Its test-plan row (cam speed, recipe).
    machine
        The data sheet (contact height).
    cam
        The cam sheet of the test.
    periodic
        A torque periodic in the wrap angle that acts from contact, {k: a_k + i b_k} of
        a_k cos(k theta) + b_k sin(k theta) [Nm], removed before the engagement is
        detected (:func:`contact_periodic`, found over a series by :func:`align_lab`).

    Returns
    -------
    Alignment

    Raises
    ------
    InputError
        Naming the trace file, when an event cannot be found or the events are
        inconsistent (e.g. no slowing, no engagement, torque rising before contact).
    """
    return _align(trace, row, machine, cam, periodic)[0]


def _align(trace: Trace, row: TestRow, machine: Machine, cam: Cam, periodic: Mapping[int, complex] | None) -> tuple[Alignment, dict[int, complex]]:
    """:func:`align_trace`, and the run-down harmonics of the ripple-corrected torque."""
    f = trace.frame
    t = f["time_s"].to_numpy()
    r = f["ref_rot_speed_rad_s"].to_numpy()
    rh = f["ref_height_m"].to_numpy()
    angle = f["rot_angle_rad"].to_numpy()
    torque = f["rot_torque_Nm"].to_numpy()
    speed = f["rot_speed_rad_s"].to_numpy()
    omega_cam = row.cam_speed_rad_s
    dt = float(np.median(np.diff(t)))

    # rotation start and slowing from the reference speed
    i0, i_head, head, i_last_head, i_closure, closure = _levels(trace)
    t_rot = _ramp_time(t, r, i0, i_head, 0.0, head)
    t_slow = _ramp_time(t, r, i_last_head, i_closure, head, closure)

    # cam angle 0 from the cam reference
    t_cam0, cam_rms = _fit_cam0(trace, cam, omega_cam, t_rot)

    # contact
    h_c = machine.container.contact_height_m
    i_from = int(np.searchsorted(t, t_cam0))
    t_contact = _crossing_down(t, rh, h_c, max(i_from - 1, 0))
    if t_contact is None:
        raise _fail(
            trace,
            f"the cam reference never crosses the contact height {h_c * 1e3:g} mm",
            "ref_height_m",
        )
    offset = float(np.interp(t_contact, t, angle))
    wrap = angle - offset

    if not (t_cam0 < t_rot < t_contact < t_slow):
        raise _fail(
            trace,
            "inconsistent events: expected cam 0 < rotation start < contact < "
            f"slowing, got {t_cam0:.4f}, {t_rot:.4f}, {t_contact:.4f}, {t_slow:.4f} s",
        )

    # engagement: torque against wrap angle, from the settled head speed to the slowing
    period_head = 2.0 * math.pi / head
    i_ct = int(np.searchsorted(t, t_contact))
    i_end = int(np.searchsorted(t, t_slow))  # samples before the slowing
    i_start = _baseline_start(t, speed, head, round(period_head / dt), i_head, i_ct, i_end, t_contact - BASELINE_REVS * period_head)
    if i_end - i_start < 20 or i_ct - i_start < 5:
        raise _fail(
            trace,
            "too little data at head speed around contact to find the engagement",
            "rot_torque_Nm",
        )
    sm_torque = _smooth(torque)
    idx = np.arange(i_start, i_end)
    w_all = wrap[idx]
    keep = np.concatenate([[True], np.diff(np.maximum.accumulate(w_all)) > 0])
    idx = idx[keep]
    w_win = wrap[idx]
    dw = float(np.median(np.diff(w_win)))
    eng = float("nan")
    i_base_end = i_ct  # baseline (no load) until contact; after a first pass, until engagement
    for _ in range(2):
        base = np.arange(i_start, max(i_base_end, i_start + 5))
        ripple = _ripple_model(angle[base], torque[base], angle[idx])
        y_win = torque[idx] - ripple
        try:
            eng = detect_onset(w_win, y_win - _periodic_torque(w_win, periodic or {}))
        except InputError as e:
            raise _fail(
                trace, f"thread engagement not found: {e.message}", "rot_torque_Nm"
            ) from None
        i_eng = int(idx[min(int(np.searchsorted(w_win, eng)), len(idx) - 1)])
        margin = max(2, round(0.002 / dt))
        if i_eng - margin <= i_base_end:
            break
        i_base_end = i_eng - margin
    if eng < 0:
        if eng < -2.0 * dw:
            raise _fail(
                trace,
                f"the torque rises {math.degrees(-eng):.1f} deg before contact: "
                "check the contact height",
                "rot_torque_Nm",
            )
        eng = 0.0
    if eng >= 2.0 * math.pi:
        raise _fail(
            trace,
            f"thread engagement {math.degrees(eng):.0f} deg after contact, more than one turn",
            "rot_torque_Nm",
        )
    t_engage = float(np.interp(eng, w_win, t[idx]))

    slowing_torque = float(np.interp(t_slow, t, sm_torque))

    # stop and final angle
    i_s = int(np.searchsorted(t, t_slow))
    final, t_stop = _stop(trace, t, wrap, i_s, len(t))
    moved_after_off = 0.0
    if abs(r[min(int(np.searchsorted(t, t_stop)), len(t) - 1)]) <= 1e-6 * head:
        # the head turned on (by more than the stop tolerance) after the drive switched
        # the spindle off: no longer driven, that is not the closure the twin makes (its
        # drive holds the stalled head). The stop and the final angle are those before the
        # switch-off, and the motion after it is recorded.
        off = np.nonzero(np.abs(r[i_s:]) <= 1e-6 * head)[0]
        i_sw = i_s + int(off[0])
        final_all = final
        final, t_stop = _stop(trace, t, wrap, i_s, i_sw)
        moved_after_off = math.degrees(final_all - final)

    # closure torque: stalled, while the reference is still on
    i_stop = int(np.searchsorted(t, t_stop))
    off = np.nonzero(np.abs(r[i_stop:]) <= 1e-6 * head)[0]
    i_off = i_stop + int(off[0]) if len(off) else len(t)
    # leave out the samples around the end of the motion and the switch-off
    margin = max(1, round(0.005 / dt))
    plateau = torque[min(i_stop + margin, i_off) : max(i_off - margin, i_stop)]
    if len(plateau) < 3:
        plateau = torque[i_stop:i_off]
    if len(plateau) == 0:
        raise _fail(trace, "no stalled samples to measure the closure torque", "rot_torque_Nm")
    closure_torque = float(np.median(plateau))

    if not (t_engage <= t_slow + 1e-9 and t_slow < t_stop):
        raise _fail(
            trace,
            "inconsistent events: expected engagement <= slowing < stop, got "
            f"{t_engage:.4f}, {t_slow:.4f}, {t_stop:.4f} s",
        )
    al = Alignment(
        t_cam0_s=t_cam0,
        t_rot_start_s=t_rot,
        t_contact_s=t_contact,
        angle_offset_rad=offset,
        engagement_angle_rad=float(eng),
        t_engage_s=t_engage,
        t_slowing_s=t_slow,
        slowing_torque_measured_Nm=slowing_torque,
        t_stop_s=t_stop,
        final_wrap_angle_rad=final,
        closure_time_s=t_stop - t_slow,
        closure_torque_Nm=closure_torque,
        head_speed_rad_s=head,
        closure_speed_rad_s=closure,
        cam_fit_rms_m=cam_rms,
        moved_after_switch_off_deg=moved_after_off,
    )
    return al, _rundown_harmonics(w_win, y_win, float(eng))


def _stop(trace: Trace, t: np.ndarray, wrap: np.ndarray, i_s: int, i_lim: int) -> tuple[float, float]:
    """Final wrap angle (median of the settled tail) and stop time (last time the wrap is
    below final - STOP_TOLERANCE_RAD, interpolated), on the samples ``i_s:i_lim``."""
    post = wrap[i_s:i_lim]
    final = float(np.max(post))
    t_stop = float("nan")
    for _ in range(3):
        below = np.nonzero(post < final - STOP_TOLERANCE_RAD)[0]
        if len(below) == 0:
            raise _fail(trace, "the head does not turn after the slowing", "rot_angle_rad")
        j = int(below[-1])
        if j + 1 >= len(post):
            raise _fail(trace, "the head is still turning at the end of the trace", "rot_angle_rad")
        tail = post[j + 1 :]
        new_final = float(np.median(tail))
        level = new_final - STOP_TOLERANCE_RAD
        k = i_s + j
        frac = (level - wrap[k]) / (wrap[k + 1] - wrap[k]) if wrap[k + 1] != wrap[k] else 1.0
        t_stop = float(t[k] + min(max(frac, 0.0), 1.0) * (t[k + 1] - t[k]))
        if new_final == final:
            break
        final = new_final
    return final, t_stop


def _baseline_start(t: np.ndarray, speed: np.ndarray, head: float, n_rev: int, i_head: int, i_ct: int, i_end: int, t_from: float) -> int:
    """First sample of the engagement window: the start transient settled (the speed's
    one-revolution moving average within SETTLE_TOLERANCE of the head speed), and no
    earlier than ``t_from``.

    The moving average is centred, so near contact it reaches half a revolution ahead.
    When the slowing comes within that half revolution (a drag that trips the slowing
    torque right at engagement), the head's drop to the closure speed would leak into it
    and make the transient look unsettled up to contact. It is then taken again on the
    samples before the slowing only (the data at head speed that exists).
    """
    i_from = int(np.searchsorted(t, t_from))
    for sm in (_moving_average(speed, n_rev), None):
        if sm is None:
            if i_end >= len(speed) or i_end <= i_head:
                break
            sm = _moving_average(speed[:i_end], n_rev)
        err = np.abs(sm[i_head:i_ct] - head) > SETTLE_TOLERANCE * head
        i_settle = i_head + (int(np.nonzero(err)[0][-1]) + 1 if err.any() else 0)
        i_start = max(i_settle, i_from)
        if i_ct - i_start >= 5 and i_end - i_start >= 20:
            break
    return i_start


def align_lab(lab: Lab) -> dict[int, Alignment | InputError]:
    """Align every test of a campaign, seeing through a torque periodic from contact.

    Each test is aligned on its own first; then, per series (one head speed, so one
    response of the speed loop), :func:`contact_periodic` decides from all its tests
    whether a periodic torque acts from contact, and if so the series is aligned again with
    it removed before the engagement is detected. A test whose trace cannot be aligned
    keeps its InputError (raised by whoever asks for that test) and takes no part. The
    result is cached on the Lab.
    """
    cached = lab.derived.get("alignments")
    if cached is not None:
        return cached
    for s in dict.fromkeys(lab.plan.row(n).series for n in lab.tests):
        align_series(lab, s)
    done = lab.derived["series_alignments"]
    out = {n: done[lab.plan.row(n).series][n] for n in lab.tests}
    lab.derived["alignments"] = out
    return out


def _or_error(f: Any, row: Any) -> Any:
    """``f(row)``, or the InputError it raises (a test that cannot be aligned keeps its reason)."""
    try:
        return f(row)
    except InputError as e:
        return e


def align_series(lab: Lab, series: str) -> dict[int, Alignment | InputError]:
    """The alignments of the tests of one series, as :func:`align_lab` gives them.

    A test's alignment depends on the tests of its own series only (the contact-periodic
    decision is taken per series), so a job that needs one test (the sweep's twin) aligns
    its series, not the campaign. Cached on the Lab; ``lab.derived["contact_periodic"]``
    gets the series' decision.
    """
    by_series = lab.derived.setdefault("series_alignments", {})
    cached = by_series.get(series)
    if cached is not None:
        return cached
    tests = [n for n in lab.tests if lab.plan.row(n).series == series]
    first: dict[int, tuple[Alignment, dict[int, complex]] | InputError] = {}
    for n in tests:
        first[n] = _or_error(lambda row, n=n: _align(lab.trace(n), row, lab.machine, lab.cams[row.cam_sheet], None), lab.plan.row(n))
    out: dict[int, Alignment | InputError] = {n: v if isinstance(v, InputError) else v[0] for n, v in first.items()}
    ok = [n for n in tests if not isinstance(first[n], InputError)]
    per = contact_periodic([first[n][1] for n in ok], [first[n][0].engagement_angle_rad for n in ok])
    lab.derived.setdefault("contact_periodic", {})[series] = per
    if per:
        for n in ok:
            out[n] = _or_error(lambda row, n=n: align_trace(lab.trace(n), row, lab.machine, lab.cams[row.cam_sheet], per), lab.plan.row(n))
    by_series[series] = out
    return out


def aligned_frame(trace: Trace, alignment: Alignment) -> pd.DataFrame:
    """The trace frame plus ``t_sim_s`` (= time - t_cam0) [s] and ``wrap_angle_rad`` [rad]."""
    df = trace.frame.copy()
    df["t_sim_s"] = df["time_s"] - alignment.t_cam0_s
    df["wrap_angle_rad"] = df["rot_angle_rad"] - alignment.angle_offset_rad
    return df


def speed_disturbance(trace: Trace, alignment: Alignment, max_harmonic: int = 8) -> dict[str, Any]:
    """Characterise the rotational speed sensor's disturbance at constant reference speed.

    Window: the reference at the head speed, the start transient settled, and no thread
    load yet (before the engagement; extended to the slowing when that gives less than one
    revolution). The measured speed minus the reference is fitted by least squares with a
    constant, a linear trend (slow load changes) and harmonics k = 1..``max_harmonic`` of
    the raw counter angle. Independently, a single sinusoid of free frequency is fitted in
    time around the dominant harmonic, to check that the disturbance is locked to the angle
    (its frequency scales with the speed) rather than to time.

    Returns
    -------
    dict
        ``window_s`` (t0, t1) [s], ``revolutions`` in the window, ``head_speed_rad_s``,
        ``rms_rad_s`` (of the de-trended residual), ``harmonic_amplitudes_rad_s``
        {k: amplitude}, ``dominant_harmonic_per_rev``, ``amplitude_rad_s``,
        ``amplitude_rpm``, ``relative_amplitude`` (of the head speed), ``phase_rad``
        (A cos(k theta + phase) against the raw counter angle), ``expected_Hz`` (k x rev/s)
        and ``fitted_Hz`` (the free-frequency fit in time).
    """
    f = trace.frame
    t = f["time_s"].to_numpy()
    speed = f["rot_speed_rad_s"].to_numpy()
    angle = f["rot_angle_rad"].to_numpy()
    r = f["ref_rot_speed_rad_s"].to_numpy()
    head = alignment.head_speed_rad_s
    if not math.isfinite(head):
        head = float(np.max(r))
    dt = float(np.median(np.diff(t)))
    rev = 2.0 * math.pi / head
    n_rev = max(3, round(rev / dt))
    at_head = np.abs(r - head) <= 1e-6 * head
    sm = _moving_average(speed, n_rev)
    unsettled = np.nonzero(
        ~(np.abs(sm - head) <= SETTLE_TOLERANCE * head) & (t < alignment.t_engage_s)
    )[0]
    t_settle = float(t[unsettled[-1] + 1]) if len(unsettled) else float(t[0])
    base = at_head & (t >= max(t_settle, alignment.t_rot_start_s))
    win = base & (t < alignment.t_engage_s)
    if np.ptp(angle[win]) < 2.0 * math.pi if win.any() else True:
        win = base & (t < alignment.t_slowing_s)
    idx = np.nonzero(win)[0]
    if len(idx) < 4 * max_harmonic or np.ptp(angle[idx]) < 2.0 * math.pi:
        raise _fail(
            trace,
            "less than one revolution at constant reference speed: cannot "
            "analyse the speed disturbance",
            "rot_speed_rad_s",
        )
    res = speed[idx] - head
    th = angle[idx]
    tt = t[idx] - float(np.mean(t[idx]))
    cols = [np.ones_like(th), tt]
    for k in range(1, max_harmonic + 1):
        cols += [np.cos(k * th), np.sin(k * th)]
    c = np.linalg.lstsq(np.column_stack(cols), res, rcond=None)[0]
    amps = {k: float(math.hypot(c[2 * k], c[2 * k + 1])) for k in range(1, max_harmonic + 1)}
    k_dom = max(amps, key=lambda k: amps[k])
    a_c, a_s = c[2 * k_dom], c[2 * k_dom + 1]
    phase = float(math.atan2(-a_s, a_c))  # a_c cos + a_s sin = A cos(k th + phase)
    detr = res - np.column_stack(cols[:2]) @ c[:2]
    expected = k_dom * head / (2.0 * math.pi)

    def sse(freq: float) -> float:
        x = np.column_stack(
            [np.ones_like(tt), tt, np.cos(2 * math.pi * freq * tt), np.sin(2 * math.pi * freq * tt)]
        )
        e = res - x @ np.linalg.lstsq(x, res, rcond=None)[0]
        return float(e @ e)

    grid = np.linspace(0.5 * expected, 1.5 * expected, 201)
    g = grid[int(np.argmin([sse(x) for x in grid]))]
    step = grid[1] - grid[0]
    fit = minimize_scalar(sse, bounds=(g - step, g + step), method="bounded")
    amp = amps[k_dom]
    return {
        "window_s": (float(t[idx[0]]), float(t[idx[-1]])),
        "revolutions": float(np.ptp(th) / (2.0 * math.pi)),
        "head_speed_rad_s": head,
        "rms_rad_s": float(np.sqrt(np.mean(detr**2))),
        "harmonic_amplitudes_rad_s": amps,
        "dominant_harmonic_per_rev": int(k_dom),
        "amplitude_rad_s": amp,
        "amplitude_rpm": amp * 60.0 / (2.0 * math.pi),
        "relative_amplitude": amp / head,
        "phase_rad": phase,
        "expected_Hz": expected,
        "fitted_Hz": float(fit.x),
    }
