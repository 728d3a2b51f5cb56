"""identify.metrics.compare, the five terms behind every loss, on hand-built comparison
frames whose answers are known in closed form.

The frames are constructed so that each metric's answer follows from the construction
alone (a constant offset, a known time shift of a linear signal, piecewise-constant
differences with counted samples), never from re-running the metric's own arithmetic.
Event times sit half-way between samples so that no window edge depends on float
equality. The simulation grid holds every measured sample time exactly (the measured grid
interleaved with mid-points), so np.interp returns node values and the expected RMS is
exact: the tolerances are float64 round-off (rel 1e-12), not physics.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from capper_tune.identify.metrics import (
    METRICS,
    Events,
    compare,
    sim_comparison,
    torque_angle_curve,
)

DT = 1e-3
TM = np.arange(1001) * DT  # measured grid, 0..1 s
TS = np.sort(np.concatenate([TM, TM[:-1] + 0.5 * DT]))  # simulation grid: every measured instant, and mid-points

# events half-way between measured samples
EM = Events(t_rot_start_s=0.1005, t_contact_s=0.2005, t_slowing_s=0.5005, t_stop_s=0.6955, final_wrap_deg=30.0)
ES = Events(t_rot_start_s=0.1005, t_contact_s=0.2505, t_slowing_s=0.5205, t_stop_s=0.7955, final_wrap_deg=31.5)
ROUND_OFF = 1e-12  # float64 round-off on sums of ~1000 terms of order 1


def _frame(t: np.ndarray, **cols: np.ndarray) -> pd.DataFrame:
    base = {"t_s": t, "wrap_deg": np.zeros_like(t), "speed_rpm": np.zeros_like(t), "torque_Nm": np.zeros_like(t),
            "height_mm": np.zeros_like(t), "vert_torque_Nm": np.zeros_like(t), "iq_ref_rot_A": np.zeros_like(t)}
    base.update(cols)
    return pd.DataFrame(base)


def _count(t: np.ndarray, lo: float, hi: float) -> int:
    return int(((t >= lo) & (t <= hi)).sum())


def test_event_metrics_are_sim_minus_measured():
    r = compare((_frame(TS), ES), (_frame(TM), EM))
    assert set(r) == set(METRICS)
    assert r["final_angle_error_deg"] == pytest.approx(31.5 - 30.0, rel=ROUND_OFF)
    # closure time: slowing to stop, (795.5 - 520.5) - (695.5 - 500.5) ms = 275 - 195 = 80 ms
    assert r["closure_time_error_ms"] == pytest.approx(80.0, rel=1e-9)
    # swapped roles: the sign flips (errors are simulation minus measurement)
    s = compare((_frame(TM), EM), (_frame(TS), ES))
    assert s["final_angle_error_deg"] == pytest.approx(-1.5, rel=ROUND_OFF)
    assert s["closure_time_error_ms"] == pytest.approx(-80.0, rel=1e-9)


def test_vertical_rms_of_a_time_shifted_ramp():
    """A height ramp of slope v shifted by tau differs by v tau everywhere: RMS = |v| tau."""
    v, tau = -20.0, 0.005  # mm/s, s
    meas = _frame(TM, height_mm=10.0 + v * TM)
    sim = _frame(TS, height_mm=10.0 + v * (TS - tau))
    r = compare((sim, ES), (meas, EM))
    assert r["vertical_position_rms_mm"] == pytest.approx(abs(v) * tau, rel=1e-9)  # round-off of 10 + v t


def test_vertical_rms_window_is_measured_contact_to_measured_stop():
    """Differences a on [measured contact, simulated contact), b to the measured stop, and a
    huge 5 mm outside: only the measured window counts, whatever the simulation's events."""
    a, b = 0.3, 0.1
    d = np.where((TS >= EM.t_contact_s) & (TS < ES.t_contact_s), a, b)
    d = np.where((TS < EM.t_contact_s) | (TS > EM.t_stop_s), 5.0, d)
    meas = _frame(TM, height_mm=np.full_like(TM, 12.0))
    sim = _frame(TS, height_mm=12.0 + d)
    n_a = _count(TM, EM.t_contact_s, ES.t_contact_s)  # 200.5..250.5 ms: samples 201..250
    n_b = _count(TM, ES.t_contact_s, EM.t_stop_s)  # 251..695
    assert (n_a, n_b) == (50, 445)
    want = math.sqrt((n_a * a * a + n_b * b * b) / (n_a + n_b))
    assert compare((sim, ES), (meas, EM))["vertical_position_rms_mm"] == pytest.approx(want, rel=ROUND_OFF)


def test_speed_rms_runs_from_rotation_start_to_the_later_stop():
    """Speed differences d inside [rotation start, measured stop], c between the measured and
    the (later) simulated stop, 100 rpm outside: the window reaches the later stop."""
    c, d = 4.0, 2.0
    diff = np.where(TS <= EM.t_stop_s, d, c)
    diff = np.where((TS < EM.t_rot_start_s) | (TS > ES.t_stop_s), 100.0, diff)
    meas = _frame(TM, speed_rpm=300.0 * np.sin(TM))
    sim = _frame(TS, speed_rpm=300.0 * np.sin(TS) + diff)
    n_d = _count(TM, EM.t_rot_start_s, EM.t_stop_s)  # samples 101..695
    n_c = _count(TM, EM.t_stop_s, ES.t_stop_s)  # 696..795
    assert (n_d, n_c) == (595, 100)
    want = math.sqrt((n_d * d * d + n_c * c * c) / (n_d + n_c))
    assert compare((sim, ES), (meas, EM))["speed_rms_rpm"] == pytest.approx(want, rel=1e-9)
    # the measured head stopping later instead: the window ends at the measured stop
    em_late = Events(EM.t_rot_start_s, EM.t_contact_s, EM.t_slowing_s, 0.8505, EM.final_wrap_deg)
    es_early = Events(ES.t_rot_start_s, ES.t_contact_s, ES.t_slowing_s, 0.3005, ES.final_wrap_deg)
    diff2 = np.where(TS <= 0.8505, d, 100.0)
    diff2 = np.where(TS < EM.t_rot_start_s, 100.0, diff2)
    sim2 = _frame(TS, speed_rpm=300.0 * np.sin(TS) + diff2)
    assert compare((sim2, es_early), (meas, em_late))["speed_rms_rpm"] == pytest.approx(d, rel=1e-9)


def test_speed_rms_of_a_simulation_that_never_stops_runs_to_its_end():
    c = 3.0
    es = Events(ES.t_rot_start_s, ES.t_contact_s, ES.t_slowing_s, math.inf, ES.final_wrap_deg)
    diff = np.where(TS < EM.t_rot_start_s, 100.0, c)
    r = compare((_frame(TS, speed_rpm=diff), es), (_frame(TM), EM))
    assert r["speed_rms_rpm"] == pytest.approx(c, rel=ROUND_OFF)
    assert math.isinf(r["closure_time_error_ms"])


def _wrap_profile(t: np.ndarray, t_contact: float, slow_until: float, t_stop: float, final: float) -> np.ndarray:
    """Wrap angle: 25 deg slowly (contact to slow_until), then fast to ``final`` at t_stop,
    then held; negative before contact (the head turns towards it at the same slow rate)."""
    r1 = 25.0 / (slow_until - t_contact)
    r2 = (final - 25.0) / (t_stop - slow_until)
    return np.where(t < slow_until, r1 * (t - t_contact), np.minimum(25.0 + r2 * (t - slow_until), final))


def test_torque_angle_rms_is_over_common_bins_not_samples():
    """The simulation's torque is the measured torque (a function of the wrap angle) + c on
    wrap < 25 deg and + 0 on 25-48 deg, and + 10 Nm beyond the measured range (48 deg). The
    two heads reach each angle at different times (the simulation is 20 ms late and turns
    at other rates). Over the 10 common 5-degree bins the RMS is c sqrt(5/10), whatever the
    number of samples per bin (the slow first half holds ~4x the samples per bin of the second)."""
    c = 0.2
    # a staircase torque, constant on each 5-degree bin, so every bin mean is exact
    f = lambda w: 1.0 + 0.1 * np.floor(w / 5.0)  # noqa: E731
    wm = _wrap_profile(TM, EM.t_contact_s, 0.6005, EM.t_stop_s, 48.0)
    ws = _wrap_profile(TS, ES.t_contact_s, 0.5705, ES.t_stop_s, 74.0)
    tq_m = np.where(TM < EM.t_contact_s, 5.0, f(wm))  # ignored: before contact
    tq_m = np.where(TM > EM.t_stop_s, 3.0, tq_m)  # ignored: after the stop (wrap held at 48 deg, bin 9)
    tq_s = f(ws) + np.where(ws < 25.0, c, 0.0) + np.where(ws >= 50.0, 10.0, 0.0)
    tq_s = np.where(TS > ES.t_stop_s, -7.0, tq_s)  # held at 74 deg: ignored
    meas = _frame(TM, wrap_deg=wm, torque_Nm=tq_m)
    sim = _frame(TS, wrap_deg=ws, torque_Nm=tq_s)
    em = Events(EM.t_rot_start_s, EM.t_contact_s, EM.t_slowing_s, EM.t_stop_s, 48.0)
    es = Events(ES.t_rot_start_s, ES.t_contact_s, ES.t_slowing_s, ES.t_stop_s, 74.0)
    cm = torque_angle_curve(meas, em)
    assert list(cm.index) == list(range(10))
    assert np.allclose(cm.to_numpy(), 1.0 + 0.1 * np.arange(10), rtol=0, atol=ROUND_OFF)
    assert list(torque_angle_curve(sim, es).index) == list(range(15))
    n_per_bin = np.bincount(np.floor(wm[(TM >= EM.t_contact_s) & (TM <= EM.t_stop_s)] / 5.0).astype(int))
    assert n_per_bin[:5].mean() > 2.5 * n_per_bin[5:].mean()  # a sample-weighted RMS would differ
    r = compare((sim, es), (meas, em))
    assert r["torque_angle_rms_Nm"] == pytest.approx(c * math.sqrt(0.5), rel=ROUND_OFF)
    # and the head's pre-contact turning (negative wrap) with the 5 Nm is outside the curve:
    pre = meas.assign(wrap_deg=np.where(TM < EM.t_contact_s, 2.0, wm))  # a wrap >= 0 read before contact
    assert compare((sim, es), (pre, em))["torque_angle_rms_Nm"] == pytest.approx(c * math.sqrt(0.5), rel=ROUND_OFF)


def test_torque_angle_rms_of_a_constant_offset_and_of_no_overlap():
    w = _wrap_profile(TM, EM.t_contact_s, 0.5005, EM.t_stop_s, 48.0)
    meas = _frame(TM, wrap_deg=w, torque_Nm=1.0 + 0.03 * w)
    sim = _frame(TM, wrap_deg=w, torque_Nm=1.0 + 0.03 * w - 0.125)
    assert compare((sim, EM), (meas, EM))["torque_angle_rms_Nm"] == pytest.approx(0.125, rel=1e-9)
    # a simulation that never reaches the contact: no common bin, NaN (not 0)
    never = _frame(TM, wrap_deg=np.full_like(TM, -1.0), torque_Nm=np.ones_like(TM))
    assert math.isnan(compare((never, EM), (meas, EM))["torque_angle_rms_Nm"])


def test_rms_outside_any_sample_is_nan():
    em = Events(0.1005, 2.0005, 2.5005, 2.6005, 30.0)  # contact and stop after the last sample
    assert math.isnan(compare((_frame(TS), ES), (_frame(TM), em))["vertical_position_rms_mm"])


@pytest.fixture(scope="module")
def sim6():
    import capper_tune as ct

    lab = ct.load_lab()
    return ct.simulate(ct.config_for_test(lab, 6), fidelity="averaged")


def test_a_run_against_itself_and_against_its_shifted_copy(sim6):
    """Real simulation frames: against itself every metric is 0; against a copy whose
    height is 0.2 mm lower and whose final angle reads 2 deg more, exactly those terms move."""
    cf, ev = sim_comparison(sim6)
    r = compare((cf, ev), (cf, ev))
    assert all(r[k] == 0.0 for k in METRICS), r
    assert ev.t_contact_s < ev.t_slowing_s < ev.t_stop_s  # the run stopped: the windows are not empty
    cm = cf.assign(height_mm=cf["height_mm"] - 0.2)
    em = Events(ev.t_rot_start_s, ev.t_contact_s, ev.t_slowing_s, ev.t_stop_s + 0.004, ev.final_wrap_deg + 2.0)
    r = compare((cf, ev), (cm, em))
    assert r["vertical_position_rms_mm"] == pytest.approx(0.2, rel=1e-9)
    assert r["final_angle_error_deg"] == pytest.approx(-2.0, rel=ROUND_OFF)
    assert r["closure_time_error_ms"] == pytest.approx(-4.0, rel=1e-6)
    # the simulated wrap is the head angle since contact: 0 at the contact instant
    assert np.interp(ev.t_contact_s, cf["t_s"], cf["wrap_deg"]) == pytest.approx(0.0, abs=1e-9)
    assert cf["wrap_deg"].iloc[-1] == pytest.approx(ev.final_wrap_deg, abs=0.5)  # within the stop criterion (0.5 deg)


def test_windows_are_closed_intervals_on_exact_sample_times():
    """Events that fall exactly on samples: contact and stop are inside every window (the
    metrics are defined on [contact, stop] and [rotation start, stop]), and the contact
    sample with wrap exactly 0 is in the first bin."""
    em = Events(t_rot_start_s=TM[100], t_contact_s=TM[200], t_slowing_s=TM[500], t_stop_s=TM[700], final_wrap_deg=30.0)
    es = Events(TM[100], TM[200], TM[500], TM[700], 30.0)
    inside = (TM >= TM[200]) & (TM <= TM[700])
    # heights: sim - meas = 1 at the two edge samples, 0 between, 9 outside
    d = np.where(inside, 0.0, 9.0)
    d[[200, 700]] = 1.0
    dts = np.interp(TS, TM, d)
    r = compare((_frame(TS, height_mm=dts, speed_rpm=np.interp(TS, TM, np.where((TM >= TM[100]) & (TM <= TM[700]), 0.0, 9.0) + (np.arange(1001) == 100) + (np.arange(1001) == 700))), es),
                (_frame(TM), em))
    assert r["vertical_position_rms_mm"] == pytest.approx(math.sqrt(2.0 / 501.0), rel=ROUND_OFF)
    assert r["speed_rms_rpm"] == pytest.approx(math.sqrt(2.0 / 601.0), rel=ROUND_OFF)
    # torque-angle: wrap 0 exactly at the contact sample, 0.1 deg per sample after it; the
    # measured torque is 1 in bin 0 except 2 at the contact sample (wrap 0.0) and at wrap
    # 0.5 deg (sample 205), so bin 0 (samples 200-249) has the mean 1 + 2/50
    w = np.where(TM >= TM[200], (np.arange(1001) - 200) * 0.1, -1.0)
    tq = np.ones_like(TM)
    tq[[200, 205]] = 2.0
    c = torque_angle_curve(_frame(TM, wrap_deg=w, torque_Nm=tq), em)
    assert c[0] == pytest.approx(1.0 + 2.0 / 50.0, rel=ROUND_OFF)
    # the stop sample (wrap 50.0 exactly: bin 10) is in the curve, alone in its bin
    assert c.index[-1] == 10 and c[10] == 1.0


def test_torque_curve_and_speed_window_of_a_run_that_never_stops_reach_its_last_sample():
    ts = TS[TS <= 0.9]  # the simulation ends at 0.9 s, the measurement at 1 s
    es = Events(ES.t_rot_start_s, ES.t_contact_s, ES.t_slowing_s, math.inf, ES.final_wrap_deg)
    # the last simulated sample alone reaches bin 20 (wrap 100 deg)
    w = np.where(ts >= ES.t_contact_s, np.minimum((ts - ES.t_contact_s) * 100.0, 95.0), -1.0)
    w[-1] = 100.0
    c = torque_angle_curve(_frame(ts, wrap_deg=w, torque_Nm=np.ones_like(ts)), es)
    assert c.index[-1] == 20
    # speed: window rotation start .. 0.9 s; the measured sample at 0.9 s reads 4 rpm less
    meas_speed = np.where(np.isclose(TM, 0.9, atol=1e-12), -4.0, 0.0)
    sim_speed = np.where(ts < EM.t_rot_start_s, 50.0, 0.0)
    n = _count(TM, EM.t_rot_start_s, ts[-1])
    r = compare((_frame(ts, speed_rpm=sim_speed), es), (_frame(TM, speed_rpm=meas_speed), EM))
    assert r["speed_rms_rpm"] == pytest.approx(math.sqrt(16.0 / n), rel=ROUND_OFF)


def test_measured_comparison_units_and_time_base():
    """A trace in SI: the comparison frame is on the simulation's time axis (t - t_cam0), the
    wrap is the counter minus its value at contact, in deg; speed in rpm, height in mm."""
    from capper_tune.identify.align import Alignment
    from capper_tune.identify.metrics import measured_comparison
    from capper_tune.io.trace import FRAME_COLUMNS, Trace

    t = np.arange(500) * 1e-3
    f = pd.DataFrame({c: np.zeros_like(t) for c in FRAME_COLUMNS})
    f["time_s"] = t
    f["rot_angle_rad"] = 2.0 + 3.0 * t
    f["rot_speed_rad_s"] = np.full_like(t, 2 * math.pi)  # 60 rpm
    f["height_m"] = 0.1 - 0.01 * t
    f["rot_torque_Nm"] = 0.5 + t
    tr = Trace(path=None, test=None, meta={}, frame=f, channels={})
    al = Alignment(t_cam0_s=0.1, t_rot_start_s=0.15, t_contact_s=0.2, angle_offset_rad=2.3, engagement_angle_rad=0.2,
                   t_engage_s=0.25, t_slowing_s=0.3, slowing_torque_measured_Nm=0.6, t_stop_s=0.4, final_wrap_angle_rad=math.pi,
                   closure_time_s=0.1, closure_torque_Nm=1.8)
    cf, ev = measured_comparison(tr, al)
    np.testing.assert_allclose(cf["t_s"], t - 0.1, rtol=0, atol=1e-15)
    np.testing.assert_allclose(cf["wrap_deg"], np.degrees(3.0 * t - 0.3), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cf["speed_rpm"], 60.0, rtol=1e-12)
    np.testing.assert_allclose(cf["height_mm"], 100.0 - 10.0 * t, rtol=1e-12)
    np.testing.assert_array_equal(cf["torque_Nm"], f["rot_torque_Nm"])
    assert ev == Events(pytest.approx(0.05), pytest.approx(0.1), pytest.approx(0.2), pytest.approx(0.3), pytest.approx(180.0))


def test_sim_comparison_units_match_the_result_frame(sim6):
    cf, ev = sim_comparison(sim6)
    fr = sim6.frame
    np.testing.assert_allclose(cf["speed_rpm"], fr["head_speed_meas_rpm"], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(cf["height_mm"], fr["head_height_mm"], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(cf["torque_Nm"], fr["rot_torque_Nm"], rtol=1e-12, atol=1e-12)
    # events: rotation start from the recipe (cam angle / cam speed), the rest from the summary
    rc = sim6.config.recipe
    assert ev.t_rot_start_s == pytest.approx(rc.rotation_start_cam_deg / rc.cam_speed_deg_s, rel=1e-12)
    assert ev.closure_time_ms == pytest.approx(sim6.summary["closure_time_ms"], rel=1e-9)
