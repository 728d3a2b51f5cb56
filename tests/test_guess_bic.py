"""identify.diagnose: the start points traced from the residuals (``initial_guess``) and the
information criterion (``bic``), on cases with a known answer.

``initial_guess`` gets a "measurement" that is a noise-free run of the bundled test 6
with a planted effect, and the current model's run without it; it must return the planted
coefficient and the run's alpha. ``bic`` gets residual vectors of known size and sum of
squares.
"""

from __future__ import annotations

import math

import capper_tune as ct
import numpy as np
import pytest
from capper_tune.identify.cases import Case
from capper_tune.identify.diagnose import scoring
from capper_tune.identify.diagnose.residuals import initial_guess
from capper_tune.identify.metrics import sim_comparison


@pytest.fixture(scope="module")
def lab():
    return ct.load_lab()


@pytest.fixture(scope="module")
def base(lab):
    cfg = ct.config_for_test(lab, 6)
    return cfg, ct.simulate(cfg, fidelity="averaged")


def _case(cfg, planted: dict) -> Case:
    meas = ct.simulate(cfg.replace(effects=planted), fidelity="averaged")
    assert meas.summary["stalled"]
    return Case(test=6, series="low", alignment=None, measured=sim_comparison(meas), config=cfg)  # type: ignore[arg-type]


# The regression neglects the inertia torque J domega/dt on the steady stretches and reads
# the sensor's speed (with its disturbance) for omega. Measured errors on these runs:
# b +0.4 %, T_c +0.6 %, periodic amplitude +1.4 % and phase -0.045 rad (the inertia torque
# of a periodic load is in quadrature with it), alpha -0.7 to -0.8 % in every case (also
# with nothing planted: a bias of the regression itself), -1.1 % with a top load.
# Tolerances: 5 % on the coefficients, 0.1 rad on the phase, 1.5 % on alpha.
ALPHA_REL = 0.015
@pytest.mark.parametrize(
    ("name", "planted", "key", "rel"),
    [
        ("viscous_friction", {"b_Nms_per_rad": 0.006}, "b_Nms_per_rad", 0.05),
        ("coulomb_friction", {"torque_Nm": 0.12}, "torque_Nm", 0.05),
    ],
)
def test_initial_guess_recovers_a_planted_linear_term(lab, base, name, planted, key, rel):
    cfg, res = base
    g = initial_guess(_case(cfg, {name: planted}), res, lab, name, {})
    assert g is not None
    assert set(g) == {f"{name}.{key}", "base.alpha"}
    assert g[f"{name}.{key}"] == pytest.approx(planted[key], rel=rel)
    assert g["base.alpha"] == pytest.approx(cfg.cap.alpha, rel=ALPHA_REL)


def test_initial_guess_recovers_a_periodic_torque(lab, base):
    cfg, res = base
    planted = {"amplitude_Nm": 0.05, "harmonic_per_rev": 2.0, "phase_rad": 0.8}
    g = initial_guess(_case(cfg, {"angle_periodic_torque": planted}), res, lab, "angle_periodic_torque", {"harmonic_per_rev": 2.0})
    assert g is not None
    assert g["angle_periodic_torque.amplitude_Nm"] == pytest.approx(0.05, rel=0.05)
    assert math.remainder(g["angle_periodic_torque.phase_rad"] - 0.8, 2 * math.pi) == pytest.approx(0.0, abs=0.1)
    assert g["base.alpha"] == pytest.approx(cfg.cap.alpha, rel=ALPHA_REL)


def test_initial_guess_recovers_a_planted_top_load(lab, base):
    """The axial load's force is read off the vertical torque (F loads the screw with s F);
    then, with the axial load in the current model, the friction mu_r off the spindle
    torque. Measured: F0 and k within 0.01 %, mu_r -0.3 %, alpha -1.1 %. Tolerances: 1 % on
    F0 and k (noise-free; the screw's own inertia term is neglected), 5 % on mu_r,
    ALPHA_REL on alpha. The planted effect is the old three-parameter form (migrated)."""
    cfg, res = base
    planted = {"stiffness_N_per_m": 3.0e4, "mu_r_m": 2.0e-3, "preload_N": 60.0}
    case = _case(cfg, {"top_load_friction": planted})
    # the friction as diagnose first tries it, bringing the axial load along: both traced
    g = initial_guess(case, res, lab, "top_load_friction", {})
    assert g is not None
    assert set(g) == {"axial_load.preload_N", "axial_load.stiffness_N_per_m", "top_load_friction.mu_r_m", "base.alpha"}
    assert g["axial_load.preload_N"] == pytest.approx(60.0, rel=0.01)
    assert g["top_load_friction.mu_r_m"] == pytest.approx(2.0e-3, rel=0.05)
    g = initial_guess(case, res, lab, "axial_load", {})
    assert g is not None
    assert set(g) == {"axial_load.preload_N", "axial_load.stiffness_N_per_m", "base.alpha"}
    assert g["axial_load.preload_N"] == pytest.approx(60.0, rel=0.01)
    assert g["axial_load.stiffness_N_per_m"] == pytest.approx(3.0e4, rel=0.01)
    # the current model has the axial load (as accepted): the friction is what is left
    axial = {"stiffness_N_per_m": g["axial_load.stiffness_N_per_m"], "preload_N": g["axial_load.preload_N"]}
    res_ax = ct.simulate(cfg.replace(effects={"axial_load": axial}), fidelity="averaged")
    g = initial_guess(case, res_ax, lab, "top_load_friction", {})
    assert g is not None
    assert set(g) == {"top_load_friction.mu_r_m", "base.alpha"}
    assert g["top_load_friction.mu_r_m"] == pytest.approx(2.0e-3, rel=0.05)
    assert g["base.alpha"] == pytest.approx(cfg.cap.alpha, rel=ALPHA_REL)


@pytest.mark.parametrize(
    ("name", "planted", "rel"),
    [
        ("engaged_viscous_friction", {"b_Nms_per_rad": 0.006}, 0.05),
        ("engaged_friction", {"torque_Nm": 0.12}, 0.05),
        ("engagement_periodic_torque", {"amplitude_Nm": 0.05, "harmonic_per_rev": 2.0, "phase_rad": 0.8, "mean_Nm": 0.04}, 0.05),
    ],
)
def test_initial_guess_recovers_an_engaged_form(lab, base, name, planted, rel):
    """The engaged-only forms: their signature times "engaged" (wrap >= theta_eng); the
    engagement-locked sine in wrap - theta_eng. Test 6 with the thread engaging 90 deg
    after contact (its own angle is 0), in the measurement and the current model alike.
    Measured: b_e +0.15 %, T_e +0.4 %, mean +0.3 %, amplitude +0.5 %, phase -0.05 rad,
    alpha -0.7 to -0.8 % (the Coulomb guess on the engaged friction's run reads -17 %:
    the mask matters)."""
    cfg = base[0].replace(engagement_angle_deg=90.0)
    res = ct.simulate(cfg, fidelity="averaged")
    fixed = {"harmonic_per_rev": 2.0} if "harmonic_per_rev" in planted else {}
    g = initial_guess(_case(cfg, {name: planted}), res, lab, name, fixed)
    assert g is not None
    for k, v in planted.items():
        if k == "harmonic_per_rev":
            continue
        got = g[f"{name}.{k}"]
        if k == "phase_rad":
            assert math.remainder(got - v, 2 * math.pi) == pytest.approx(0.0, abs=0.1)
        else:
            assert got == pytest.approx(v, rel=rel), k
    assert g["base.alpha"] == pytest.approx(cfg.cap.alpha, rel=ALPHA_REL)


def test_initial_guess_without_the_effect_finds_none_of_it(lab, base):
    """No planted effect: the measurement is the model's own run, so the traced coefficient
    is ~0 (measured 1.1e-5, at most 5 % of the planted 0.006) and alpha is the run's."""
    cfg, res = base
    case = Case(test=6, series="low", alignment=None, measured=sim_comparison(res), config=cfg)  # type: ignore[arg-type]
    g = initial_guess(case, res, lab, "viscous_friction", {})
    assert g is not None
    assert g["viscous_friction.b_Nms_per_rad"] <= 0.05 * 0.006
    assert g["base.alpha"] == pytest.approx(cfg.cap.alpha, rel=ALPHA_REL)
    assert initial_guess(case, res, lab, "inertia_scale", {}) is None  # no linear signature


# --- the BIC ----------------------------------------------------------------------------


def test_bic_of_known_residuals(monkeypatch):
    vecs = {"a": np.full(30, 0.5), "b": np.full(20, 1.0)}
    monkeypatch.setattr(scoring, "residual_vector", lambda c, r: vecs[c])
    # n = 50, RSS = 30 x 0.25 + 20 x 1 = 27.5: 50 ln(27.5 / 50) + 3 ln 50
    assert scoring.bic(["a", "b"], [object(), object()], 3) == pytest.approx(50 * math.log(0.55) + 3 * math.log(50), rel=1e-12)
    # one more parameter at the same fit costs ln n
    d = scoring.bic(["a", "b"], [object(), object()], 4) - scoring.bic(["a", "b"], [object(), object()], 3)
    assert d == pytest.approx(math.log(50), rel=1e-12)
    # halving every residual lowers the BIC by n ln 4
    vecs["a"], vecs["b"] = vecs["a"] / 2, vecs["b"] / 2
    assert scoring.bic(["a", "b"], [object(), object()], 3) == pytest.approx(50 * math.log(0.55 / 4) + 3 * math.log(50), rel=1e-12)


def test_bic_counts_a_failed_run_as_50_residuals_of_100(monkeypatch):
    monkeypatch.setattr(scoring, "residual_vector", lambda c, r: np.full(10, 2.0))
    got = scoring.bic(["a", "b"], [object(), RuntimeError("diverged")], 2)
    n, rss = 60, 10 * 4.0 + 50 * 100.0**2
    assert got == pytest.approx(n * math.log(rss / n) + 2 * math.log(n), rel=1e-12)


def test_bic_of_a_perfect_fit_is_floored(monkeypatch):
    monkeypatch.setattr(scoring, "residual_vector", lambda c, r: np.zeros(40))
    assert scoring.bic(["a"], [object()], 1) == pytest.approx(40 * math.log(1e-12) + math.log(40), rel=1e-12)


def test_residual_vector_of_a_run_against_itself_is_zero_and_moves_with_the_final_angle(lab, base):
    cfg, res = base
    cm, em = sim_comparison(res)
    case = Case(test=6, series="low", alignment=None, measured=(cm, em), config=cfg)  # type: ignore[arg-type]
    v = scoring.residual_vector(case, res)
    assert len(v) > 20 and np.all(v == 0.0)
    # the final-angle residual is in units of 2 deg: a 3 deg difference reads 1.5
    em2 = type(em)(em.t_rot_start_s, em.t_contact_s, em.t_slowing_s, em.t_stop_s, em.final_wrap_deg - 3.0)
    v2 = scoring.residual_vector(Case(test=6, series="low", alignment=None, measured=(cm, em2), config=cfg), res)  # type: ignore[arg-type]
    assert 1.5 in v2.tolist()


def test_initial_guess_with_alpha_held_gives_the_effect_the_rest(lab, base):
    """``alpha_fixed`` (the campaign diagnose's tester start point): alpha is not regressed.
    Held at the run's own alpha, the planted dry friction comes back within the linear
    case's 5 %; held 10 % low, the friction takes up the torque alpha f lacks, so it comes
    back larger, and alpha is returned as held."""
    cfg, res = base
    case = _case(cfg, {"coulomb_friction": {"torque_Nm": 0.12}})
    g = initial_guess(case, res, lab, "coulomb_friction", {}, alpha_fixed=cfg.cap.alpha)
    assert g is not None and g["base.alpha"] == cfg.cap.alpha
    assert g["coulomb_friction.torque_Nm"] == pytest.approx(0.12, rel=0.05)
    low = initial_guess(case, res, lab, "coulomb_friction", {}, alpha_fixed=0.9 * cfg.cap.alpha)
    assert low is not None and low["base.alpha"] == 0.9 * cfg.cap.alpha
    assert low["coulomb_friction.torque_Nm"] > 0.12 * 1.05


# A drive whose speed PI is soft (the gains the shared campaigns' and the lab's drives log:
# K_p 0.0177 A/(rad/s), K_i 1.12 A/rad) passes a ripple at four times the rotation
# frequency on to the motor torque attenuated and delayed; the inertia torque takes the
# rest. The load torque T_meas - J theta'' sees the ripple whole.
SOFT_PI = {"rot_kp": 0.0177, "rot_ki": 1.12}
RIPPLE = {"amplitude_Nm": 0.08, "harmonic_per_rev": 4.0, "phase_rad": 0.3, "mean_Nm": 0.05}


@pytest.fixture(scope="module")
def soft(lab):
    cfg = ct.config_for_test(lab, 6).replace(**SOFT_PI)
    return cfg, ct.simulate(cfg, fidelity="averaged")


def test_load_torque_estimate_is_the_runs_resistant_torque(lab, soft):
    """T_meas - J theta'' on a run with the ripple equals the run's own resistant torque
    where the head turns steadily (contact + 20 ms to the slowing - 20 ms), to 5 % of the
    ripple's amplitude in RMS: Newton's law for the spindle, J omega' = T_m - T_load.
    Measured: 0.0019 Nm (2.4 %); with the run's own speed differentiated instead of the
    filtered angle, 0.0018 Nm: what is left is the 1 ms sampling of the outputs, not the
    filter. The motor torque alone misses it by 0.029 Nm (asserted: at least 10 times as
    much)."""
    from capper_tune.identify.diagnose.residuals import load_torque_estimate

    cfg, res = soft
    case = _case(cfg, {"engagement_periodic_torque": RIPPLE})
    meas = ct.simulate(cfg.replace(effects={"engagement_periodic_torque": RIPPLE}), fidelity="averaged")
    cm, em = case.measured
    t = cm["t_s"].to_numpy()
    m = (t > em.t_contact_s + 0.02) & (t < em.t_slowing_s - 0.02)
    load = np.interp(t, meas.si("time_s"), meas.si("load_torque_Nm"))
    est = load_torque_estimate(case, res)
    err = float(np.sqrt(np.mean((est[m] - load[m]) ** 2)))
    err_motor = float(np.sqrt(np.mean((cm["torque_Nm"].to_numpy()[m] - load[m]) ** 2)))
    assert err < 0.05 * RIPPLE["amplitude_Nm"]
    assert err_motor > 10 * err


def test_load_torque_regression_traces_a_ripple_the_speed_loop_filters(lab, soft):
    """The engagement-locked ripple traced from the load torque has its planted amplitude
    (5 %) and phase (0.1 rad); traced from the motor torque, the same run gives an
    amplitude or a phase off by more than those tolerances (what the load torque is for)."""
    cfg, res = soft
    case = _case(cfg, {"engagement_periodic_torque": RIPPLE})
    name = "engagement_periodic_torque"
    fixed = {"harmonic_per_rev": 4.0}
    g = initial_guess(case, res, lab, name, fixed, load_torque=True)
    assert g is not None
    assert g[f"{name}.amplitude_Nm"] == pytest.approx(RIPPLE["amplitude_Nm"], rel=0.05)
    assert math.remainder(g[f"{name}.phase_rad"] - RIPPLE["phase_rad"], 2 * math.pi) == pytest.approx(0.0, abs=0.1)
    g0 = initial_guess(case, res, lab, name, fixed)
    assert g0 is not None
    amp_off = abs(g0[f"{name}.amplitude_Nm"] / RIPPLE["amplitude_Nm"] - 1.0) > 0.05
    phase_off = abs(math.remainder(g0[f"{name}.phase_rad"] - RIPPLE["phase_rad"], 2 * math.pi)) > 0.1
    assert amp_off or phase_off
