"""The plain-Python reference (the executable spec) against the Rust core, sample by sample.

The window is 20 ms of the test-6 recipe, rearranged so that everything happens in it:
the cam table starts a few rows before the contact height (the vertical axis starts at
rest under a moving reference), rotation starts at 2 ms (current-limited acceleration to
300 rpm), contact comes at about 12 ms, the load (alpha = 100) passes the slowing torque
within 1.5 ms, the reference drops to the closure speed and the head stalls against the
cap (the hold logic). Every row is one step (out_dt = dt), or one mean over 7 steps.

Tolerance. The reference repeats the core's floating-point operations in the same order
and both call the same libm (sin, cos, exp), so they agree bit for bit; we measure 0 ulp.
The test allows 1e-9 of each channel's scale: room for a reordered multiplication or two,
none for a hysteresis comparison that flips on a rounding difference (a flipped leg moves
a phase current by V_dc dt / L = 0.019 A, 1e-2 of the current scale, in one step).
"""

from __future__ import annotations

import math

import capper_tune as ct
import numpy as np
import pytest
from capper_tune import _core
from capper_tune.twin.reference import OUTPUT_NAMES, simulate_reference

T_END = 0.02
TOL = 1e-9


@pytest.fixture(scope="module")
def lab():
    return ct.load_lab()


def _window_config(lab, **changes):
    """Test 6 with the cam table starting 5 rows (2.5 deg) before the contact crossing."""
    cfg = ct.config_for_test(lab, 6)
    a, h = cfg.recipe.cam_angle_rad, cfg.recipe.cam_height_m
    i_contact = int(np.argmax(h <= cfg.recipe.contact_height_mm * 1e-3))
    i0 = i_contact - 5
    cam_speed_deg_s = cfg.recipe.cam_speed_deg_s
    base = dict(
        cam_angle_rad=a[i0:] - a[i0],
        cam_height_m=h[i0:],
        rotation_start_cam_deg=0.002 * cam_speed_deg_s,  # 2 ms
        alpha=100.0,
        t_end_s=T_END,
    )
    base.update(changes)
    return cfg.replace(**base)


def _compare(run: dict, fidelity: str) -> tuple[np.ndarray, np.ndarray]:
    core = _core.simulate(run, fidelity, True)
    ref = simulate_reference(run, T_END, fidelity)
    assert ref.shape == core["data"].shape
    return ref, core["data"]


def _check_close(ref: np.ndarray, core: np.ndarray) -> dict[str, float]:
    worst = {}
    for j, name in enumerate(OUTPUT_NAMES):
        scale = max(np.abs(core[:, j]).max(), 1e-12)
        d = np.abs(ref[:, j] - core[:, j]).max()
        worst[name] = d / scale
        assert d <= TOL * scale, f"{name}: max |ref - core| = {d:.3e} (scale {scale:.3e})"
    return worst


def test_output_names_match_core():
    assert tuple(_core.OUTPUT_NAMES) == OUTPUT_NAMES


@pytest.mark.parametrize("out_steps", [1, 7])
def test_switching_reference_matches_core(lab, out_steps):
    cfg = _window_config(lab, out_dt_s=out_steps * 1e-6)
    run = cfg.to_core("switching")
    ref, core = _compare(run, "switching")
    assert ref.shape[0] == round(T_END / 1e-6) // out_steps + 1
    worst = _check_close(ref, core)
    n_bits = int(np.count_nonzero(ref != core))
    print(f"out every {out_steps} steps: worst relative {max(worst.values()):.2e}, {n_bits} samples differ")

    # The window did exercise what it was built for.
    col = {n: core[:, j] for j, n in enumerate(OUTPUT_NAMES)}
    t = col["time_s"]
    assert col["wrap_angle_rad"][-1] > 0.0, "contact inside the window"
    assert np.any(col["rot_speed_ref_rad_s"] == run["params"]["omega_head"])
    assert col["rot_speed_ref_rad_s"][-1] == run["params"]["omega_closure"], "slowing inside the window"
    assert col["head_speed_rad_s"].max() > 0.9 * run["params"]["omega_head"]
    assert col["head_speed_rad_s"][-1] == 0.0, "stalled (hold logic) inside the window"
    assert np.abs(np.diff(col["height_ref_m"])).max() > 0.0, "the cam moves"
    assert t[-1] == pytest.approx((ref.shape[0] - 1) * out_steps * 1e-6, rel=1e-12)


#: the engaged-only forms by themselves (the whole library below masks no term of theirs)
ENGAGED_FORMS = {
    "engaged_viscous_friction": {"b_Nms_per_rad": 3e-3},
    "engaged_friction": {"torque_Nm": 0.03},
    "engagement_periodic_torque": {"amplitude_Nm": 0.04, "harmonic_per_rev": 3.0, "phase_rad": -0.6, "mean_Nm": 0.02},
}


@pytest.mark.parametrize("forms", ["library", "engaged"])
def test_switching_reference_with_effects(lab, forms):
    """Every effect on, with the speed disturbance and a reference rate limit; then the
    engaged-only forms alone."""
    cfg = _window_config(
        lab,
        out_dt_s=5e-6,
        alpha=60.0,
        rot_ref_ramp_rpm_per_s=60000.0,
        speed_dist_amp_rpm=3.0,
        speed_dist_freq_hz=150.0,
        speed_dist_per_rev=2.0,
        speed_dist_phase_rad=0.3,
        engagement_angle_deg=2.0,
        stall_release_s=5e-4,
    )
    effects = {
        "axial_load": {"stiffness_N_per_m": 2e4, "preload_N": 20.0},
        "top_load_friction": {"mu_r_m": 5e-3},
        "compression_friction": {"mu_r_m": 4e-3},
        "thread_speed_weakening": {"weakening": 0.3, "speed_rad_s": 20.0},
        "viscous_friction": {"b_Nms_per_rad": 2e-3},
        "coulomb_friction": {"torque_Nm": 0.02, "stribeck_Nm": 0.03, "stribeck_speed_rad_s": 5.0},
        "angle_periodic_torque": {"amplitude_Nm": 0.05, "harmonic_per_rev": 2.0, "phase_rad": 0.4},
        "slowing_latency": {"delay_s": 1e-3, "filter_s": 5e-4},
        "torque_constant_scale": {"scale": 1.05},
        "inertia_scale": {"scale": 0.9},
        "data_driven_term": {"coeffs": {"omega": 1e-3, "sin_theta": 0.01, "compression": 5.0}},
        **ENGAGED_FORMS,
    }
    cfg = cfg.replace(effects=effects if forms == "library" else ENGAGED_FORMS)
    run = cfg.to_core("switching")
    ref, core = _compare(run, "switching")
    _check_close(ref, core)
    col = {n: core[:, j] for j, n in enumerate(OUTPUT_NAMES)}
    # the engaged forms acted: the run differs from the one without them
    bare = {**run, "params": {k: v for k, v in run["params"].items() if not k.startswith(("eng_", "engaged_"))}}
    other = _core.simulate(bare, "switching", True)["data"]
    j = OUTPUT_NAMES.index("load_torque_Nm")
    assert np.abs(other[:, j] - core[:, j]).max() > 0.01
    if forms == "engaged":
        assert col["axial_force_N"].max() == 0.0
        return
    assert col["axial_force_N"].max() > 0.0, "the top-load compliance was compressed"
    assert np.any(col["head_speed_meas_rad_s"] != col["head_speed_rad_s"])
    # the drive switched the spindle off after the stall inside the window
    assert col["iq_ref_rot_A"][-1] == 0.0 and col["rot_speed_ref_rad_s"][-1] == 0.0


def test_averaged_reference_matches_core(lab):
    """The reference also runs the averaged fidelity's current lag (one row per step)."""
    cfg = _window_config(lab, out_dt_s=5e-5)
    run = cfg.to_core("averaged")
    ref, core = _compare(run, "averaged")
    _check_close(ref, core)


def test_reference_is_the_switching_spec_not_a_copy_of_outputs(lab):
    """A perturbed spec disagrees: halving the band in the run dict moves the currents by
    far more than the tolerance, so the comparison above can fail."""
    cfg = _window_config(lab, out_dt_s=1e-6)
    run = cfg.to_core("switching")
    core = _core.simulate(run, "switching", True)["data"]
    other = {**run, "params": {**run["params"], "band": 0.08}}
    ref = simulate_reference(other, T_END)
    j = OUTPUT_NAMES.index("iq_rot_A")
    assert np.abs(ref[:, j] - core[:, j]).max() > 1e3 * TOL * np.abs(core[:, j]).max()
    assert math.isfinite(ref[-1, j])


@pytest.mark.parametrize(("when", "core_param"), [("rotating", "coulomb_T"), ("engaged", "engaged_coulomb_T")])
def test_extra_torque_hook_adds_a_foreign_torque(lab, when, core_param):
    """``extra_torque`` joins the library's spindle torque before the clamp: a constant
    torque while the spindle turns is the core's Coulomb friction, while the thread is
    engaged its engaged friction, bit for bit, and it moves the output by far more than
    the tolerance."""
    c = 0.05
    cfg = _window_config(lab, out_dt_s=5e-5, engagement_angle_deg=3.0)
    run = cfg.to_core("averaged")
    seen = []

    def extra(omega, theta_wrap, theta_eng, f_axial, contact, engaged, rotating):
        seen.append((contact, engaged, rotating, theta_eng))
        return c if {"rotating": rotating, "engaged": engaged}[when] else 0.0

    ref = simulate_reference(run, T_END, "averaged", extra_torque=extra)
    with_form = {**run, "params": {**run["params"], core_param: c}}
    core = _core.simulate(with_form, "averaged", True)["data"]
    _check_close(ref, core)
    assert np.array_equal(ref, core)
    plain = _core.simulate(run, "averaged", True)["data"]
    j = OUTPUT_NAMES.index("head_speed_rad_s")
    assert np.abs(plain[:, j] - core[:, j]).max() > 1e3 * TOL * np.abs(core[:, j]).max()
    assert any(s[2] for s in seen) and not all(s[2] for s in seen)
    assert any(s[1] for s in seen) and any(s[0] and not s[1] for s in seen), "engaged after contact, in the window"
    assert {s[3] for s in seen} == {math.radians(3.0)}
