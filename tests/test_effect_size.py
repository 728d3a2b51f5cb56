"""The size of an effect (capper_tune.identify.effect_size) on closed forms: runs made by
hand (a head turning at constant speed from contact, held after a known angle), so the
engaged window and every law's mean and RMS over it are known exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from capper_tune.identify.effect_size import effect_size, engaged_window, law_torque, library_law
from capper_tune.twin.reference import OUTPUT_NAMES

C = {n: i for i, n in enumerate(OUTPUT_NAMES)}
DT = 1e-3


def _run(omega: float = 20.0, t_contact: float = 0.2, theta_eng: float = 0.5, turn_rad: float = 30.0, force: float = 80.0,
         t_end: float = 3.0) -> tuple[np.ndarray, dict]:
    """Rows of a head turning at ``omega`` from ``t_contact`` until the wrap angle reaches
    ``turn_rad``, then held; the axial force ``force`` from contact."""
    t = np.arange(0.0, t_end + DT / 2, DT)
    wrap = np.clip(omega * (t - t_contact), 0.0, turn_rad)
    d = np.zeros((len(t), len(OUTPUT_NAMES)))
    d[:, C["time_s"]] = t
    d[:, C["wrap_angle_rad"]] = wrap
    d[:, C["head_speed_rad_s"]] = np.where((t > t_contact) & (wrap < turn_rad), omega, 0.0)
    d[:, C["axial_force_N"]] = np.where(t >= t_contact, force, 0.0)
    return d, {"params": {"theta_eng": theta_eng, "t_rot_start": 0.1, "out_dt": DT}}


def test_engaged_window_runs_from_engagement_to_the_stop() -> None:
    d, run = _run(omega=20.0, t_contact=0.2, theta_eng=0.5, turn_rad=30.0)
    win, times = engaged_window(d, run)
    assert times["t_contact_s"] == pytest.approx(0.2, abs=1.5 * DT)
    assert times["t_engaged_s"] == pytest.approx(0.2 + 0.5 / 20.0, abs=1.5 * DT)
    # the stop: the wrap angle reaches its final value less 0.5 deg
    assert times["t_stop_s"] == pytest.approx(0.2 + (30.0 - math.radians(0.5)) / 20.0, abs=1.5 * DT)
    t = d[:, C["time_s"]]
    assert t[win].min() == pytest.approx(times["t_engaged_s"]) and t[win].max() == pytest.approx(times["t_stop_s"])


def test_a_constant_friction_has_the_constant_as_its_size() -> None:
    runs = [_run(omega=w, theta_eng=e) for w, e in ((15.0, 0.4), (30.0, 1.2))]
    s = effect_size(runs, library_law("coulomb_friction", {"torque_Nm": 0.07}))
    assert s["mean_Nm"] == pytest.approx(0.07, rel=1e-12)
    assert s["rms_Nm"] == pytest.approx(0.07, rel=1e-12)
    assert [r["rows"] > 100 for r in s["tests"]] == [True, True]


def test_a_zero_mean_sine_has_mean_zero_and_rms_a_over_sqrt2() -> None:
    # 30 rad of wrap at 2 periods per radian... k = 3 per rev over ~4.7 revolutions
    runs = [_run(omega=20.0, theta_eng=0.5, turn_rad=0.5 + 40 * math.pi / 3.0)]
    s = effect_size(runs, library_law("angle_periodic_torque", {"amplitude_Nm": 0.1, "harmonic_per_rev": 3.0, "phase_rad": 0.3}))
    assert abs(s["mean_Nm"]) < 0.002
    assert s["rms_Nm"] == pytest.approx(0.1 / math.sqrt(2.0), rel=0.01)


def test_speed_and_force_laws_read_the_run_channels() -> None:
    d, run = _run(omega=25.0, force=90.0)
    assert effect_size([(d, run)], library_law("viscous_friction", {"b_Nms_per_rad": 0.004}))["mean_Nm"] == pytest.approx(0.1, rel=0.01)
    tl = library_law("top_load_friction", {"mu_r_m": 1e-3})
    # mu_r F with the run's own force channel, whatever the effect's spring
    assert effect_size([(d, run)], tl)["mean_Nm"] == pytest.approx(0.09, rel=1e-9)


def test_a_foreign_form_is_sized_by_its_callable() -> None:
    from capper_tune.twin.synthetic.foreign import ForeignForm

    d, run = _run(omega=16.0, force=50.0)
    s = effect_size([(d, run)], ForeignForm("viscous_engaged_sqrt", {"c_Nm_per_sqrt_rad_s": 0.02}))
    # sqrt(16) = 4 while turning; the window ends at the stop, one row past the last turning row at most
    assert s["mean_Nm"] == pytest.approx(0.08, rel=0.01)
    s2 = effect_size([(d, run)], ForeignForm("force_squared_friction", {"c_Nm_per_N2": 1e-5}))
    assert s2["mean_Nm"] == pytest.approx(0.025, rel=1e-9)
    tri = ForeignForm("periodic_mean_engaged", {"mean_Nm": 0.05, "amp_Nm": 0.12, "periods_per_rev": 3.0})
    long = _run(omega=20.0, theta_eng=0.5, turn_rad=0.5 + 40 * math.pi / 3.0)
    st = effect_size([long], tri)
    assert st["mean_Nm"] == pytest.approx(0.05, abs=0.002)
    # triangle of peak A: RMS of the swing A / sqrt(3)
    assert st["rms_Nm"] == pytest.approx(math.sqrt(0.05**2 + 0.12**2 / 3.0), rel=0.01)


def test_laws_act_only_where_they_should() -> None:
    d, run = _run(theta_eng=2.0)
    tau = law_torque(d, run, library_law("coulomb_friction", {"torque_Nm": 0.05}))
    t = d[:, C["time_s"]]
    assert np.all(tau[t < 0.1] == 0.0) and np.all(tau[t >= 0.1] == 0.05)  # from the rotation start
    from capper_tune.twin.synthetic.foreign import ForeignForm

    eng = law_torque(d, run, ForeignForm("force_squared_friction", {}))
    assert np.all(eng[d[:, C["wrap_angle_rad"]] < 2.0] == 0.0) and np.all(eng[d[:, C["wrap_angle_rad"]] >= 2.0] > 0.0)
    with pytest.raises(Exception, match="data-driven"):
        library_law("data_driven_term", {})


def test_a_run_that_never_engages_has_no_size() -> None:
    d, run = _run(theta_eng=100.0)
    s = effect_size([(d, run), _run()], library_law("coulomb_friction", {"torque_Nm": 0.05}))
    assert s["tests"][0]["rows"] == 0 and math.isnan(s["tests"][0]["mean_Nm"])
    assert s["mean_Nm"] == pytest.approx(0.05)


def test_the_engaged_library_forms() -> None:
    d, run = _run(omega=20.0, theta_eng=0.5, turn_rad=0.5 + 40 * math.pi / 3.0)
    ev = effect_size([(d, run)], library_law("engaged_viscous_friction", {"b_Nms_per_rad": 0.005}))
    assert ev["mean_Nm"] == pytest.approx(0.1, rel=0.01)
    ef = effect_size([(d, run)], library_law("engaged_friction", {"torque_Nm": 0.04}))
    assert ef["mean_Nm"] == pytest.approx(0.04, rel=1e-12)
    # m + A sin(k (theta - theta_eng) + phi) over whole periods since engagement
    ep = effect_size([(d, run)], library_law("engagement_periodic_torque",
                                             {"mean_Nm": 0.05, "amplitude_Nm": 0.1, "harmonic_per_rev": 3.0, "phase_rad": 0.0}))
    assert ep["mean_Nm"] == pytest.approx(0.05, abs=0.002)
    assert ep["rms_Nm"] == pytest.approx(math.sqrt(0.05**2 + 0.1**2 / 2.0), rel=0.01)


def test_twin_runs_of_a_report_carry_its_effects() -> None:
    """The fitted twin's runs of a (hand-made) campaign report: its base, effects and each
    test's alpha reach the config; the law's size is read off those runs."""
    from capper_tune.identify.effect_size import twin_runs
    from capper_tune.io.campaign import load_lab

    rep = {"tests_fitted": [6], "measured_settings": {},
           "final_model": {"base": {"slowing_torque_Nm": 0.6, "engagement_offset_deg": 0.0},
                           "effects": {"engaged_friction": {"torque_Nm": 0.05}}, "samples": {"6": {"alpha": 1.1}}}}
    runs = twin_runs(load_lab(), rep)
    assert len(runs) == 1
    data, run = runs[0]
    assert run["params"]["alpha"] == 1.1 and run["params"]["engaged_coulomb_T"] == 0.05
    assert effect_size(runs, library_law("engaged_friction", {"torque_Nm": 0.05}))["mean_Nm"] == pytest.approx(0.05)
    win, times = engaged_window(data, run)
    assert times["t_engaged_s"] < times["t_stop_s"] and win.sum() > 50
