"""identify.drive: the settings read off a drive trace (speed-sensor disturbance, the
drive's own speed PI, the drive switch-off), each recovered from traces built with known
values: hand-made traces where every channel is a closed form, then a synthetic campaign
of the project's own model with planted values.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from capper_tune.identify.align import Alignment, align_trace
from capper_tune.identify.drive import (
    drive_release,
    measured_settings,
    sensor_disturbance,
    speed_pi_gains,
)
from capper_tune.io.trace import FRAME_COLUMNS, Trace

RPM = 2.0 * math.pi / 60.0  # rad/s per rpm
DT = 1e-3  # the lab's 1 kHz logging
T = np.arange(1200) * DT
T_ROT, T_ENG, T_SLOW, T_STOP = 0.1005, 0.6005, 0.7005, 0.9005  # half-way between samples


def _trace(**cols: np.ndarray) -> Trace:
    f = pd.DataFrame({c: np.zeros_like(T) for c in FRAME_COLUMNS})
    f["time_s"] = T
    for k, v in cols.items():
        f[k] = v
    return Trace(path=None, test=None, meta={}, frame=f, channels={})


def _al(closure_speed_rad_s: float = 60.0 * RPM) -> Alignment:
    return Alignment(t_cam0_s=0.0, t_rot_start_s=T_ROT, t_contact_s=0.55, angle_offset_rad=0.0, engagement_angle_rad=0.3,
                     t_engage_s=T_ENG, t_slowing_s=T_SLOW, slowing_torque_measured_Nm=0.6, t_stop_s=T_STOP,
                     final_wrap_angle_rad=5.0, closure_time_s=T_STOP - T_SLOW, closure_torque_Nm=1.8,
                     head_speed_rad_s=300.0 * RPM, closure_speed_rad_s=closure_speed_rad_s)


# --- the speed sensor's disturbance --------------------------------------------------------


def _sensor_trace(amp_rpm: float, k: int, phase: float, sigma: float, seed: int, w0_rpm: float = 300.0,
                  minor_rpm: float = 0.0) -> Trace:
    """The head turns at w0 from the rotation start (counter with an offset of 1.234 rad);
    the sensor reads w0 + A sin(k x + phase) + a minor 1-per-rev term + white noise, x the
    head angle since rotation start."""
    w0 = w0_rpm * RPM
    x = w0 * (T - T_ROT)  # linear through the rotation start, so interpolating the counter there is exact
    rng = np.random.default_rng(seed)
    meas = np.where(T > T_ROT, w0 + amp_rpm * RPM * np.sin(k * x + phase) + minor_rpm * RPM * np.sin(x + 0.3), 0.0)
    return _trace(rot_angle_rad=1.234 + x, rot_speed_rad_s=meas + sigma * rng.standard_normal(len(T)))


def test_sensor_disturbance_recovers_amplitude_harmonic_and_phase():
    amp, k, ph, sigma = 11.6, 2, 0.7, 0.3  # the lab's 11.6 rpm at 2/rev; sigma [rad/s]
    d = sensor_disturbance(_sensor_trace(amp, k, ph, sigma, seed=1, minor_rpm=3.0), _al())
    assert d is not None
    # window (t_rot + 0.08, t_eng - 0.005): 415 samples; least-squares standard error of a
    # harmonic amplitude is sigma sqrt(2/N) = 0.021 rad/s = 0.20 rpm; phase sigma sqrt(2/N)/A
    n = int(((T > T_ROT + 0.08) & (T < T_ENG - 0.005)).sum())
    se_amp = sigma * math.sqrt(2.0 / n) / RPM
    assert d["speed_dist_per_rev"] == 2.0  # the dominant harmonic, not the 3 rpm 1/rev one
    assert d["speed_dist_amp_rpm"] == pytest.approx(amp, abs=4 * se_amp)
    assert d["speed_dist_phase_rad"] == pytest.approx(ph, abs=4 * se_amp / amp)


def test_sensor_disturbance_harmonic_and_phase_across_values():
    for amp, k, ph in ((2.3, 2, 0.0), (8.0, 1, -1.2), (5.0, 3, 2.5)):
        d = sensor_disturbance(_sensor_trace(amp, k, ph, 0.0, seed=0), _al())
        assert d is not None
        assert d["speed_dist_per_rev"] == float(k)
        # noise-free: exact up to np.gradient of a linear counter (exact) and round-off
        assert d["speed_dist_amp_rpm"] == pytest.approx(amp, rel=1e-9)
        assert math.remainder(d["speed_dist_phase_rad"] - ph, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_sensor_disturbance_none_without_a_significant_harmonic_or_a_revolution():
    # pure noise: the largest of 4 harmonic amplitudes passes 3 standard errors with
    # probability 4 exp(-4.5) = 4.4 % (chi-square with 2 dof per harmonic); the seed is fixed
    assert sensor_disturbance(_sensor_trace(0.0, 2, 0.0, 0.3, seed=2), _al()) is None
    # less than one revolution in the window (10 rpm for ~0.4 s = 0.07 rev)
    assert sensor_disturbance(_sensor_trace(11.6, 2, 0.0, 0.0, seed=0, w0_rpm=10.0), _al()) is None


# --- the drive's speed PI ------------------------------------------------------------------


P = 5.0  # pole pairs
I_LIM = 2.3


def _pi_trace(kp: float, ki: float, c: float, sigma: float, seed: int) -> Trace:
    """e = P (omega_ref - omega) a smooth closed form (a decaying start transient and a 3 Hz
    oscillation of the load), its integral in closed form, and the logged
    i_q* = clip(Kp e + Ki int e + c + noise, +-I_lim). Outside the PI's window (before
    rotation start + 50 ms, after the stop) the log follows another law (disabled drive)."""
    s = np.clip(T - T_ROT, 0.0, None)
    tau, f, a0, a1 = 0.01, 3.0, 150.0, 9.0
    e = np.where(T > T_ROT, a0 * np.exp(-s / tau) + a1 * np.sin(2 * math.pi * f * s), 0.0)  # electrical rad/s
    ie = np.where(T > T_ROT, a0 * tau * (1 - np.exp(-s / tau)) + a1 / (2 * math.pi * f) * (1 - np.cos(2 * math.pi * f * s)), 0.0)
    rng = np.random.default_rng(seed)
    iq = np.clip(kp * e + ki * ie + c + sigma * rng.standard_normal(len(T)), -I_LIM, I_LIM)
    iq = np.where(T > T_STOP, 0.0, iq)
    ref = np.where(T > T_ROT, 300.0 * RPM, 0.0)
    return _trace(ref_rot_speed_rad_s=ref, rot_speed_rad_s=ref - e / P, iq_ref_rot_A=iq)


def test_speed_pi_gains_recovered():
    kp, ki, c = 0.0177, 1.12, -0.4  # the real lab's drive; c: the integrator's state at t = 0
    tr = _pi_trace(kp, ki, c, sigma=0.0, seed=0)
    iq = tr.frame["iq_ref_rot_A"].to_numpy()
    # the 3 Hz peaks saturate inside the window (~200 samples): those must be left out (with
    # them, least squares gives K_i 2.7 % low)
    assert ((np.abs(iq) >= 0.95 * I_LIM) & (T > T_ROT + 0.05) & (T < T_STOP - 0.003)).sum() > 100
    g = speed_pi_gains(tr, _al(), P, I_LIM)
    assert g is not None
    # noise-free: the only error is the trapezoidal integral of e against the closed form,
    # about e'' dt^2 / 12 per step: (dt/tau)^2 / 12 = 1e-3 relative on the transient
    assert g["rot_kp"] == pytest.approx(kp, rel=1e-3)
    assert g["rot_ki"] == pytest.approx(ki, rel=1e-3)


def test_speed_pi_gains_with_noise_within_the_least_squares_error():
    kp, ki, c, sigma = 0.0177, 1.12, -0.4, 0.01  # 10 mA of noise on the logged reference
    g = speed_pi_gains(_pi_trace(kp, ki, c, sigma, seed=4), _al(), P, I_LIM)
    assert g is not None
    # tolerance: 5 standard errors of the least-squares coefficients, sigma^2 (X'X)^-1 on
    # the closed-form regressors over the same window
    tr = _pi_trace(kp, ki, c, 0.0, seed=0).frame
    e = P * (tr["ref_rot_speed_rad_s"] - tr["rot_speed_rad_s"]).to_numpy()
    ie = np.concatenate([[0.0], np.cumsum(0.5 * (e[1:] + e[:-1]) * DT)])
    m = (T > T_ROT + 0.05) & (T < T_STOP - 0.003) & (np.abs(tr["iq_ref_rot_A"].to_numpy()) < 0.95 * I_LIM)
    x = np.column_stack([e[m], ie[m], np.ones(m.sum())])
    se = sigma * np.sqrt(np.diag(np.linalg.inv(x.T @ x)))
    assert g["rot_kp"] == pytest.approx(kp, abs=5 * se[0])
    assert g["rot_ki"] == pytest.approx(ki, abs=5 * se[1])


def test_speed_pi_gains_none_when_the_law_does_not_explain_the_log():
    tr = _pi_trace(0.0177, 1.12, -0.4, 0.0, seed=0)
    rng = np.random.default_rng(5)
    noisy = _trace(**{**{c: tr.frame[c].to_numpy() for c in FRAME_COLUMNS if c != "time_s"},
                      "iq_ref_rot_A": rng.uniform(-1.0, 1.0, len(T))})
    assert speed_pi_gains(noisy, _al(), P, I_LIM) is None  # R^2 ~ 0
    # a negative gain is not a PI
    assert speed_pi_gains(_pi_trace(-0.0177, 1.12, -0.4, 0.0, seed=0), _al(), P, I_LIM) is None


# --- the drive switch-off ------------------------------------------------------------------


def _release_trace(release_s: float, ramp: float = 3000.0) -> Trace:
    """Reference: head speed, the slowing ramp to the closure speed, held until
    t_stop + release, then the drive's ramp to 0 at ``ramp`` rad/s^2."""
    hs, cs = 300.0 * RPM, 60.0 * RPM
    ref = np.where(T < T_SLOW, hs, np.maximum(hs - ramp * (T - T_SLOW), cs))
    t_rel = T_STOP + release_s
    ref = np.where(T > t_rel, np.maximum(cs - ramp * (T - t_rel), 0.0), ref)
    ref = np.where(T < T_ROT, 0.0, ref)
    return _trace(ref_rot_speed_rad_s=ref)


def test_drive_release_recovered_to_one_sample():
    for rel in (0.115, 0.05, 0.2):
        got = drive_release(_release_trace(rel), _al())
        assert got is not None
        # the last sample at the closure level is at most one sample period (1 ms) before the
        # release instant: the log's resolution
        assert rel - DT <= got <= rel, (rel, got)


def test_drive_release_none_without_a_release_or_a_closure_level():
    assert drive_release(_release_trace(5.0), _al()) is None  # never leaves the level in the trace
    assert drive_release(_release_trace(0.115), _al(closure_speed_rad_s=float("nan"))) is None


# --- a synthetic campaign with planted values ------------------------------------------------


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    from capper_tune.io.campaign import load_lab
    from capper_tune.twin.synthetic.campaign import SWITCH_OFF_DELAY_S, generate_campaign

    d = tmp_path_factory.mktemp("drive_syn")
    planted = {"rot_kp": 0.0177, "rot_ki": 1.12, "speed_dist_amp_rpm": 11.6, "speed_dist_phase_rad": 0.0}
    truth = generate_campaign(d, seed=1, n_low=1, n_high=1, model_overrides=planted)
    return load_lab(d), truth, planted, SWITCH_OFF_DELAY_S


@pytest.mark.parametrize("test", [1, 2])  # one test of each series
def test_measured_settings_of_a_synthetic_campaign(campaign, test):
    lab, truth, planted, switch_off = campaign
    assert truth["model_settings"]["rot_kp"] == planted["rot_kp"]
    tr, row = lab.trace(test), lab.row(test)
    al = align_trace(tr, row, lab.machine, lab.cam(test))
    s = measured_settings(tr, al, lab.machine, row.current_limit_rot_A)
    # the drive's PI. The synthetic log holds i_q* as its mean over the preceding 1 ms (as a
    # drive logs it) against the instantaneous speed error, a lag the estimator does not
    # model: measured on these traces (seed 1, low-series tests and a 2x K_p variant, and the
    # high series) K_p reads 5.4-8.3 % low and K_i -0.7 to +3.2 %. Tolerances: K_p 10 %,
    # K_i 5 % (the measured bias plus a margin).
    assert s["rot_kp"] == pytest.approx(planted["rot_kp"], rel=0.10)
    assert s["rot_kp"] < planted["rot_kp"]  # the lag's bias has this sign
    assert s["rot_ki"] == pytest.approx(planted["rot_ki"], rel=0.05)
    # the sensor's error is read as sensor speed minus the counter's derivative, so the loop's
    # reaction cancels: amplitude within 5 % (counter quantisation and speed-channel noise),
    # the planted 2 per revolution, phase 0 within 0.1 rad
    assert s["speed_dist_per_rev"] == 2.0
    assert s["speed_dist_amp_rpm"] == pytest.approx(planted["speed_dist_amp_rpm"], rel=0.05)
    assert math.remainder(s["speed_dist_phase_rad"], 2 * math.pi) == pytest.approx(0.0, abs=0.1)
    # the stall timer: held for SWITCH_OFF_DELAY_S. The detected stop is the last time the wrap
    # is 0.5 deg short of its final value, which precedes the hold the timer starts from, so
    # the release reads long: measured +4.7 to +6.2 ms on four traces. Bound: [0, +8 ms].
    assert switch_off <= s["stall_release_s"] <= switch_off + 0.008
    assert s["rot_ref_ramp_rpm_per_s"] == pytest.approx(truth["model_settings"]["rot_ref_ramp_rpm_per_s"], rel=1e-3)
