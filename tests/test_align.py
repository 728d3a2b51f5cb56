"""Tests of the automatic alignment: the 20 bundled tests and synthetic traces."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from capper_tune.errors import InputError
from capper_tune.identify.align import (
    STOP_TOLERANCE_RAD,
    Alignment,
    align_lab,
    align_trace,
    aligned_frame,
    speed_disturbance,
)
from capper_tune.identify.periodic import contact_periodic
from capper_tune.io.cam import Cam
from capper_tune.io.campaign import Lab, load_lab
from capper_tune.io.machine import Machine
from capper_tune.io.onset import noise_sigma
from capper_tune.io.plan import TestRow
from capper_tune.io.trace import parse_trace


@pytest.fixture(scope="module")
def lab() -> Lab:
    return load_lab()


@pytest.fixture(scope="module")
def alignments(lab: Lab) -> dict[int, Alignment]:
    return {t: align_trace(lab.trace(t), lab.row(t), lab.machine, lab.cam(t)) for t in lab.tests}


# ---------------------------------------------------------------------------------------
# the bundled campaign
# ---------------------------------------------------------------------------------------


def test_all_tests_align(lab: Lab, alignments: dict[int, Alignment]) -> None:
    assert sorted(alignments) == list(range(1, 21))
    for test, al in alignments.items():
        d = al.as_dict()
        assert all(math.isfinite(v) for v in d.values()), (test, d)
        assert (
            al.t_cam0_s
            < al.t_rot_start_s
            < al.t_contact_s
            < al.t_engage_s
            <= al.t_slowing_s
            < al.t_stop_s
        ), (test, d)
        row = lab.row(test)
        # the rotation starts at the recipe's cam angle: within 2 ms
        assert al.t_rot_start_sim_s == pytest.approx(row.rotation_start_time_s, abs=2e-3)
        # the contact is where the cam table crosses the contact height
        cam = lab.cam(test)
        tc = cam.contact_time_s(lab.machine.container.contact_height_m, row.cam_speed_rad_s)
        assert al.t_contact_sim_s == pytest.approx(tc, abs=1e-4)
        assert 0.0 <= al.engagement_angle_rad < 2 * math.pi
        assert al.closure_time_s > 0
        assert al.closure_time_s == pytest.approx(al.t_stop_s - al.t_slowing_s)
        # the reference levels are the recipe's
        assert al.head_speed_rad_s == pytest.approx(row.head_speed_rad_s, rel=1e-6)
        assert al.closure_speed_rad_s == pytest.approx(row.closure_speed_rad_s, rel=1e-6)
        # stalled at the current limit: T = Kt * i_max
        kt = lab.machine.rotational.motor.torque_constant_Nm_per_A
        assert al.closure_torque_Nm == pytest.approx(kt * row.current_limit_rot_A, rel=0.02)
        # the slowing fires after the torque passed the slowing torque
        assert al.slowing_torque_measured_Nm >= row.slowing_torque_Nm
        assert al.slowing_torque_measured_Nm < 2 * row.slowing_torque_Nm
        # the cam reference matches the cam sheet to micrometres
        assert al.cam_fit_rms_m < 5e-6


def test_final_angle_consistent_within_series(lab: Lab, alignments: dict[int, Alignment]) -> None:
    # The engagement happens at a random thread phase (8..90 deg after contact here), and
    # the cap then always needs the same turn to seat: the angle from engagement to the
    # final position is the consistent quantity (measured std ~2.5 deg). The final wrap
    # angle itself inherits the spread of the engagement angle (std ~20 deg).
    for series in ("low", "high"):
        tests = [t for t in lab.tests if lab.series(t) == series]
        eng = np.degrees([alignments[t].engagement_angle_rad for t in tests])
        fin = np.degrees([alignments[t].final_wrap_angle_rad for t in tests])
        seat = fin - eng
        assert np.std(seat, ddof=1) < 5.0, (series, seat)
        assert np.ptp(seat) < 15.0
        # everything the spread of the final angle shows is explained by the engagement
        assert np.std(fin, ddof=1) > 3 * np.std(seat, ddof=1)
        # between one and two thread turns from contact to the seat
        assert np.all((fin > 360.0) & (fin < 720.0))
        # closure times form one population per speed
        ct = np.array([alignments[t].closure_time_s for t in tests])
        assert np.all(ct > 0.005) and np.all(ct < 0.5)


def test_aligned_frame(lab: Lab, alignments: dict[int, Alignment]) -> None:
    tr = lab.trace(6)
    al = alignments[6]
    df = aligned_frame(tr, al)
    assert {"t_sim_s", "wrap_angle_rad"} <= set(df.columns)
    np.testing.assert_allclose(df["t_sim_s"], df["time_s"] - al.t_cam0_s)
    w_contact = np.interp(al.t_contact_s, df["time_s"], df["wrap_angle_rad"])
    assert w_contact == pytest.approx(0.0, abs=1e-9)
    tail = df["wrap_angle_rad"][df["time_s"] > al.t_stop_s + 0.01]
    assert np.abs(tail - al.final_wrap_angle_rad).max() < STOP_TOLERANCE_RAD
    assert "t_sim_s" not in tr.frame.columns  # the trace is not modified


def test_speed_disturbance_real(lab: Lab, alignments: dict[int, Alignment]) -> None:
    for test in (1, 6, 11, 16):
        d = speed_disturbance(lab.trace(test), alignments[test])
        assert d["dominant_harmonic_per_rev"] == 2
        assert d["fitted_Hz"] == pytest.approx(d["expected_Hz"], rel=0.03)
        assert 0.002 < d["relative_amplitude"] < 0.03
        assert d["revolutions"] >= 1.0


def test_inconsistent_cam_raises(lab: Lab) -> None:
    # a trace against the wrong cam speed cannot be aligned
    row = lab.row(11)
    bad = TestRow(**{**row.__dict__, "cam_speed_deg_s": 90.0})
    with pytest.raises(InputError, match="test_11.csv"):
        align_trace(lab.trace(11), bad, lab.machine, lab.cam(11))


# ---------------------------------------------------------------------------------------
# synthetic traces with known events
# ---------------------------------------------------------------------------------------

COUNTS = 1048576


@dataclass
class Truth:
    t_cam0: float
    t_rot_start: float
    t_contact: float
    offset: float
    eng: float
    t_engage: float
    t_slowing: float
    t_stop: float
    final: float
    closure_torque: float


def _synthetic(
    machine: Machine,
    cam: Cam,
    *,
    cam_speed_deg_s: float,
    gearing: float,
    closure_rpm: float,
    t0: float,
    offset_deg: float,
    eng_deg: float,
    seed: int,
    torque_ripple_Nm: float = 0.03,
    torque_noise_Nm: float = 0.012,
) -> tuple[str, TestRow, Truth]:
    """Trace CSV text of an analytic capping cycle with known events.

    Kinematics at 20 kHz, exported at 1 kHz: a rate-limited speed reference
    (3000 rad/s^2), the head following it with a 4 ms lag, a thread load that steps up at
    the engagement angle and rises with the wrap angle, seen through a 3 ms drive lag (the
    rise time of the measured torque at engagement in the bundled traces),
    a 2/rev angle-locked disturbance on the speed sensor and torque, noise everywhere.
    """
    rng = np.random.default_rng(seed)
    wc = math.radians(cam_speed_deg_s)
    head = gearing * wc
    low = closure_rpm * math.pi / 30
    rate = 3000.0
    hc = machine.container.contact_height_m
    t_rs = t0 + math.radians(45.0) / wc
    t_c = t0 + cam.contact_time_s(hc, wc)
    dtf = 5e-5
    tf = np.arange(0.0, t0 + 2 * math.pi / wc * 0.75, dtf)
    n = len(tf)
    ref = np.zeros(n)
    omega = np.zeros(n)
    theta = np.zeros(n)
    torque_load = np.zeros(n)
    eng = math.radians(eng_deg)
    slow_wrap = eng + math.radians(500.0)
    final = eng + math.radians(550.0)
    state = "idle"
    t_slow = t_stop = t_off = math.nan
    theta_c = math.nan
    r = 0.0
    for i in range(1, n):
        t = tf[i]
        wrap = theta[i - 1] - theta_c if not math.isnan(theta_c) else -math.inf
        if state == "idle" and t >= t_rs:
            state = "up"
            # the reference ramps from exactly t_rs
            r = rate * (t - t_rs)
        elif state == "up":
            r = min(head, rate * (t - t_rs))
            if wrap >= slow_wrap:
                state, t_slow = "down", t
        if state == "down":
            r = max(low, head - rate * (t - t_slow))
            if wrap >= final:
                state, t_stop = "stall", t
        if state == "stall":
            r = low
            if t >= t_stop + 0.1:
                state, t_off = "off", t
        if state == "off":
            r = max(0.0, low - rate * (t - t_off))
        ref[i] = r
        if state in ("stall", "off"):
            omega[i] = 0.0
        else:
            omega[i] = omega[i - 1] + dtf / 4e-3 * (r - omega[i - 1])
        theta[i] = theta[i - 1] + omega[i] * dtf
        if math.isnan(theta_c) and t >= t_c:
            theta_c = theta[i - 1] + (theta[i] - theta[i - 1]) * (t_c - tf[i - 1]) / dtf
        w = theta[i] - theta_c if not math.isnan(theta_c) else -1.0
        if state in ("stall",):
            target = 1.89
        elif state == "off":
            target = 0.0
        elif w >= eng:
            target = 0.05 + 0.25 + 0.02 * (w - eng)
        else:
            target = 0.05
        torque_load[i] = torque_load[i - 1] + dtf / 3e-3 * (target - torque_load[i - 1])
    # the exact engagement and stop times on the fine grid
    wrap_f = theta - theta_c
    t_eng = float(np.interp(eng, wrap_f[tf > t_c], tf[tf > t_c]))
    moving = tf < t_stop
    t_stop_tol = float(np.interp(final - STOP_TOLERANCE_RAD, wrap_f[moving], tf[moving]))
    final_true = float(wrap_f[-1])
    # export at 1 kHz
    k = np.arange(0, n, 20)
    ts = tf[k]
    phase = float(rng.uniform(0, 2 * math.pi))
    ripple = np.cos(2 * (theta[k] + math.radians(offset_deg)) + phase)
    spin = omega[k] > 0.5 * low
    rh = cam.height_at(ts - t0, wc)
    # torque noise 0.012 Nm: the level measured on the bundled traces
    tq = torque_load[k] + np.where(spin, torque_ripple_Nm * ripple, 0.0)
    tq = tq + rng.normal(0.0, torque_noise_Nm, len(k))
    spd = omega[k] * (1 + 0.008 * ripple) + rng.normal(0, 0.1, len(k))
    ang = np.degrees(theta[k]) + offset_deg
    lead = machine.vertical.mechanics.screw_lead_m
    vs = np.gradient(rh, ts)
    df = pd.DataFrame(
        {
            "time [s]": np.round(ts, 5),
            "ref vertical position [mm]": np.round(rh * 1e3, 5),
            "ref vertical speed [count/s]": np.round(vs / lead * COUNTS),
            "ref iq vertical [A]": np.round(rng.normal(0.1, 0.01, len(k)), 4),
            "vertical position [mm]": np.round(rh * 1e3 + rng.normal(0, 1e-3, len(k)), 4),
            "vertical speed [mm/s]": np.round(vs * 1e3, 3),
            "vertical torque [Nm]": np.round(rng.normal(0.1, 0.01, len(k)), 4),
            "ref rotational speed [count/s]": np.round(ref[k] / (2 * math.pi) * COUNTS, 3),
            "ref iq rotational [A]": np.round(tq / 0.9, 4),
            "rotational torque [Nm]": np.round(tq, 4),
            "rotational speed [rpm]": np.round(spd * 30 / math.pi, 2),
            "rotational angle [deg]": np.round(ang, 3),
        }
    )
    text = "# synthetic trace\n# test: 1\n# sample_period_s: 0.001\n" + df.to_csv(index=False)
    row = TestRow(
        test=1,
        series="synthetic",
        sample="S1",
        cam_sheet=cam.name,
        cam_speed_deg_s=cam_speed_deg_s,
        gearing_factor=gearing,
        closure_speed_rpm=closure_rpm,
        slowing_torque_Nm=0.6,
        rotation_start_cam_deg=45.0,
        current_limit_rot_A=2.1,
    )
    truth = Truth(
        t_cam0=t0,
        t_rot_start=t_rs,
        t_contact=t_c,
        offset=theta_c + math.radians(offset_deg),
        eng=eng,
        t_engage=t_eng,
        t_slowing=t_slow,
        t_stop=t_stop_tol,
        final=final_true,
        closure_torque=1.89,
    )
    return text, row, truth


def _align_synthetic(lab: Lab, **kw: float) -> tuple[Alignment, TestRow, Truth, object]:
    cam = lab.cams["cam_low.xlsx"]
    text, row, truth = _synthetic(lab.machine, cam, **kw)  # type: ignore[arg-type]
    tr = parse_trace(text.encode(), lab.machine, path="runs/test_01.csv")
    return align_trace(tr, row, lab.machine, cam), row, truth, tr


@pytest.mark.parametrize(
    ("cam_speed", "gearing", "closure_rpm", "eng_deg", "seed"),
    [
        (180.0, 10.0, 60.0, 40.0, 1),  # 300 rpm, like the low series
        (360.0, 10.0, 90.0, 40.0, 2),  # 600 rpm
        (240.0, 12.5, 90.0, 3.0, 3),  # engagement right after contact
        (180.0, 10.0, 60.0, 300.0, 4),  # late engagement, almost a turn
    ],
)
def test_synthetic_recovery(
    lab: Lab, cam_speed: float, gearing: float, closure_rpm: float, eng_deg: float, seed: int
) -> None:
    al, row, truth, tr = _align_synthetic(
        lab,
        cam_speed_deg_s=cam_speed,
        gearing=gearing,
        closure_rpm=closure_rpm,
        t0=0.1234567,
        offset_deg=12345.678,
        eng_deg=eng_deg,
        seed=seed,
    )
    head = row.head_speed_rad_s
    ms = 1e-3
    # the reference-driven events are exact to microseconds
    assert al.t_cam0_s == pytest.approx(truth.t_cam0, abs=0.02 * ms)
    assert al.t_rot_start_s == pytest.approx(truth.t_rot_start, abs=0.02 * ms)
    assert al.t_contact_s == pytest.approx(truth.t_contact, abs=0.02 * ms)
    assert al.t_slowing_s == pytest.approx(truth.t_slowing, abs=0.02 * ms)
    assert al.angle_offset_rad == pytest.approx(truth.offset, abs=math.radians(0.05))
    # engagement from the noisy torque: noise-limited, ~0.5 ms rms (see the statistical
    # test below); each single estimate within 4 of those
    eng_err_ms = (al.engagement_angle_rad - truth.eng) / head / ms
    assert abs(eng_err_ms) < 2.0, eng_err_ms
    assert al.t_engage_s == pytest.approx(truth.t_engage, abs=2.0 * ms)
    # stop and final angle (the counter is exported with 0.001 deg resolution)
    assert al.final_wrap_angle_rad == pytest.approx(truth.final, abs=math.radians(0.01))
    assert al.t_stop_s == pytest.approx(truth.t_stop, abs=0.1 * ms)
    assert al.closure_time_s == pytest.approx(truth.t_stop - truth.t_slowing, abs=0.1 * ms)
    assert al.closure_torque_Nm == pytest.approx(truth.closure_torque, abs=0.01)
    # the disturbance put on the speed sensor: 2/rev, 0.8 % of the speed
    d = speed_disturbance(tr, al)
    assert d["dominant_harmonic_per_rev"] == 2
    assert d["relative_amplitude"] == pytest.approx(0.008, rel=0.15)


def _threshold_time(tr: object, al: Alignment) -> float:
    """Naive engagement time: torque above baseline + 8 sigma for 3 samples after contact."""
    f = tr.frame  # type: ignore[attr-defined]
    t, q = f["time_s"].to_numpy(), f["rot_torque_Nm"].to_numpy()
    pre = (t > al.t_contact_s - 0.05) & (t < al.t_contact_s)
    thr = np.median(q[pre]) + 8 * noise_sigma(q[pre])
    above = (q > thr) & (t > al.t_contact_s)
    run = np.convolve(above, np.ones(3), mode="valid") == 3
    return float(t[int(np.argmax(run))])


def test_synthetic_engagement_has_no_latency_bias(lab: Lab) -> None:
    # 20 random cycles at 300 rpm and 20 at 600 rpm (random engagement angle, trigger
    # point, counter offset and noise at the measured 0.012 Nm). A threshold detector lags
    # by a roughly constant time, i.e. by an angle that grows with the speed. Expressed in
    # time, our error must be unbiased at both speeds to within 0.4 ms (under half a
    # sample; a Monte-Carlo of 24 cycles per speed gives means of -0.16 and -0.02 ms,
    # standard errors 0.1 ms, noise-free +0.3 ms from the sub-sample phase), sub-ms rms
    # (0.4-0.5 ms), and well below the threshold detector's lag.
    rng = np.random.default_rng(2024)
    errors: dict[float, list[float]] = {}
    naive: dict[float, list[float]] = {}
    for cam_speed, closure in ((180.0, 60.0), (360.0, 90.0)):
        errs, lags = [], []
        for i in range(20):
            al, row, truth, tr = _align_synthetic(
                lab,
                cam_speed_deg_s=cam_speed,
                gearing=10.0,
                closure_rpm=closure,
                t0=float(rng.uniform(0.05, 0.2)),
                offset_deg=float(rng.uniform(0, 1e4)),
                eng_deg=float(rng.uniform(2.0, 340.0)),
                seed=1000 + i,
            )
            errs.append((al.engagement_angle_rad - truth.eng) / row.head_speed_rad_s * 1e3)
            lags.append((_threshold_time(tr, al) - truth.t_engage) * 1e3)
        errors[cam_speed], naive[cam_speed] = errs, lags
    means = {k: float(np.mean(v)) for k, v in errors.items()}
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in errors.items()}
    for k in errors:
        assert abs(means[k]) < 0.4, (k, errors[k])
        assert rms[k] < 0.8, (k, errors[k])
        assert np.mean(naive[k]) > 2.0 * abs(means[k]) + 0.5, (k, naive[k])
    assert abs(means[360.0] - means[180.0]) < 0.5


def test_synthetic_errors(lab: Lab) -> None:
    cam = lab.cams["cam_low.xlsx"]
    text, row, _ = _synthetic(
        lab.machine,
        cam,
        cam_speed_deg_s=180.0,
        gearing=10.0,
        closure_rpm=60.0,
        t0=0.15,
        offset_deg=0.0,
        eng_deg=40.0,
        seed=5,
    )
    df = pd.read_csv(pd.io.common.StringIO(text), comment="#")
    col = "ref rotational speed [count/s]"
    # never slows down
    head = df[col].max()
    d2 = df.copy()
    i_max = int(np.argmax(df[col].to_numpy() >= head))
    d2.loc[i_max:, col] = head
    t2 = "# test: 1\n" + d2.to_csv(index=False)
    tr = parse_trace(t2.encode(), lab.machine, path="runs/test_01.csv")
    with pytest.raises(InputError, match="never slows down") as ei:
        align_trace(tr, row, lab.machine, cam)
    assert "test_01.csv" in str(ei.value)
    # no thread load: the torque stays flat
    d3 = df.copy()
    rng = np.random.default_rng(0)
    for noise in (0.0, 0.012):
        d3["rotational torque [Nm]"] = 0.05 + rng.normal(0, noise, len(d3))
        t3 = "# test: 1\n" + d3.to_csv(index=False)
        tr = parse_trace(t3.encode(), lab.machine, path="runs/test_01.csv")
        with pytest.raises(InputError, match="engagement not found") as ei:
            align_trace(tr, row, lab.machine, cam)
        assert "test_01.csv" in str(ei.value)



def _coeffs(rng: np.random.Generator, n: int, k: int, locked_to: str, amp: float = 0.04, noise: float = 0.005):
    """Run-down harmonics of n tests: a periodic torque of ``amp`` locked to contact (the
    same phase in every test) or to the engagement (its phase moves by k theta_e), plus
    measurement noise, and the tests' engagement angles (20-90 deg, as on the lab)."""
    th = np.radians(rng.uniform(20.0, 90.0, n))
    phase = 0.7 + (k * th if locked_to == "engagement" else 0.0)
    z = amp * np.exp(1j * phase) + noise * (rng.normal(size=n) + 1j * rng.normal(size=n))
    return [{k: complex(v)} for v in z], th


def test_contact_periodic_takes_a_torque_locked_to_contact() -> None:
    rng = np.random.default_rng(1)
    for k in (2, 3, 4):
        rd, th = _coeffs(rng, 8, k, "contact")
        found = contact_periodic(rd, th)
        assert set(found) == {k}
        assert abs(found[k] - 0.04 * np.exp(0.7j)) < 0.005


@pytest.mark.parametrize("case", ["engagement", "noise", "too_few"])
def test_contact_periodic_refuses_what_is_not_locked_to_contact(case: str) -> None:
    """Harmonics of the thread torque (locked to the engagement), noise alone, or fewer
    tests than the decision needs: nothing is taken as acting from contact."""
    rng = np.random.default_rng(2)
    for k in (2, 3, 4):
        if case == "engagement":
            rd, th = _coeffs(rng, 8, k, "engagement")
        elif case == "noise":
            rd, th = _coeffs(rng, 8, k, "contact", amp=0.0)
        else:
            rd, th = _coeffs(rng, 3, k, "contact")
        assert contact_periodic(rd, th) == {}


def test_contact_periodic_judges_each_harmonic_on_the_tests_that_hold_it() -> None:
    """A test whose run-down is too short for a harmonic does not veto it for the others."""
    rng = np.random.default_rng(3)
    rd, th = _coeffs(rng, 8, 3, "contact")
    rd[0] = {}
    assert set(contact_periodic(rd, th)) == {3}


def _engagement_errors(truth: dict, als: dict) -> np.ndarray:
    return np.array([abs(math.degrees(als[n].engagement_angle_rad) - truth["tests"][str(n)]["engagement_angle_deg"]) for n in sorted(als)])


def test_align_lab_sees_through_a_periodic_torque_from_contact(tmp_path: Path) -> None:
    """A 0.05 Nm torque at 3/rev from contact swings the torque before the thread engages
    by as much as the engagement step: aligned test by test, the onset is taken at its
    first rise; aligned as a campaign, the periodic torque is found in both series,
    removed, and the thread's onset found."""
    from capper_tune.twin.synthetic.campaign import generate_campaign

    d = tmp_path / "lab"
    truth = generate_campaign(d, effect="angle_periodic_torque", effect_params={"amplitude_Nm": 0.05, "harmonic_per_rev": 3.0, "phase_rad": 0.5},
                              seed=3, n_low=5, n_high=5, model_overrides={"rot_kp": 0.0177, "rot_ki": 1.12, "speed_dist_amp_rpm": 11.6})
    lab = load_lab(d)
    alone = {n: align_trace(lab.trace(n), lab.row(n), lab.machine, lab.cam(n)) for n in lab.tests}
    together = align_lab(lab)
    per = lab.derived["contact_periodic"]
    assert all(set(per[s]) == {3} for s in ("low", "high")), per
    # the measured torque's ripple is the applied one through the speed loop: same order
    assert all(0.025 < abs(per[s][3]) < 0.075 for s in ("low", "high")), per
    e_alone, e_together = _engagement_errors(truth, alone), _engagement_errors(truth, together)
    assert e_alone.mean() > 10.0  # the premise: test by test, the onset is fooled
    assert e_together.mean() < 3.0 and e_together.max() < 5.0, e_together


def test_align_series_is_align_lab_for_its_tests(tmp_path: Path) -> None:
    """A test's alignment depends on its own series only: aligning one series (what the
    sweep's twin lookup does) gives that series' alignments and its contact-periodic
    decision exactly as aligning the whole campaign does, on a campaign where the
    decision finds a periodic torque; and align_lab after one series is the same too."""
    from capper_tune.identify.align import align_series
    from capper_tune.twin.synthetic.campaign import generate_campaign

    d = tmp_path / "lab"
    generate_campaign(d, effect="angle_periodic_torque", effect_params={"amplitude_Nm": 0.05, "harmonic_per_rev": 3.0, "phase_rad": 0.5},
                      seed=3, n_low=5, n_high=5, model_overrides={"rot_kp": 0.0177, "rot_ki": 1.12, "speed_dist_amp_rpm": 11.6})
    whole = load_lab(d)
    together = align_lab(whole)
    for s in ("low", "high"):
        part = load_lab(d)
        got = align_series(part, s)
        assert sorted(got) == [n for n in part.tests if part.row(n).series == s]
        assert all(got[n] == together[n] for n in got)
        assert whole.derived["contact_periodic"][s]  # the periodic torque was found: the decision mattered
        assert part.derived["contact_periodic"] == {s: whole.derived["contact_periodic"][s]}
        assert "alignments" not in part.derived  # the other series was not aligned
        assert align_lab(part) == together


def test_align_lab_changes_nothing_without_a_periodic_torque(lab: Lab, tmp_path: Path) -> None:
    """On the bundled lab and on a synthetic campaign without a periodic torque, the
    thread's own harmonics (locked to the engagement) are not taken for one, and every
    alignment is the test-by-test one."""
    from capper_tune.twin.synthetic.campaign import generate_campaign

    generate_campaign(tmp_path / "lab", seed=4, n_low=5, n_high=5)
    for campaign in (lab, load_lab(tmp_path / "lab")):
        together = align_lab(campaign)
        assert all(v == {} for v in campaign.derived["contact_periodic"].values())
        for n in campaign.tests:
            assert together[n] == align_trace(campaign.trace(n), campaign.row(n), campaign.machine, campaign.cam(n))
