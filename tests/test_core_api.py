"""The Python API over the core: frames, summaries, batches, exceptions, config immutability,
and the symmetric-optimum design."""

from __future__ import annotations

import math

import capper_tune as ct
import numpy as np
import pytest
from capper_tune import _core
from capper_tune.errors import InputError
from capper_tune.twin.gains import design_speed_pi
from capper_tune.twin.sim import (
    CoreException,
    DivergedError,
    InvalidParameterError,
    InvalidTableError,
    simulate,
    simulate_batch,
)

FRAME_REQUIRED = [
    "time_s",
    "head_height_mm",
    "head_angle_deg",
    "head_speed_rpm",
    "rot_torque_Nm",
    "vert_torque_Nm",
    "load_torque_Nm",
    "iq_ref_rot_A",
    "iq_ref_vert_A",
]
SUMMARY_REQUIRED = ["final_wrap_angle_deg", "closure_time_ms", "closure_torque_Nm", "steps", "wall_time_s"]


@pytest.fixture(scope="module")
def lab():
    return ct.load_lab()


@pytest.fixture(scope="module")
def cfg6(lab):
    return ct.config_for_test(lab, 6)


@pytest.fixture(scope="module")
def averaged6(cfg6):
    return simulate(cfg6, "averaged")


# --- simulate ---------------------------------------------------------------------------


def test_frame_columns_dtypes_and_rows(averaged6, cfg6):
    df = averaged6.frame
    for c in FRAME_REQUIRED:
        assert c in df.columns, c
        assert df[c].dtype == np.float64, c
    # 2 s cycle at 1 ms output: 2000 intervals + the initial row.
    assert cfg6.recipe.cycle_s == pytest.approx(2.0)
    assert len(df) == 2001
    assert df["time_s"].iloc[0] == 0.0
    assert df["time_s"].iloc[-1] == pytest.approx(2.0)
    assert np.allclose(np.diff(df["time_s"]), 1e-3)
    # Engineering units: the cam starts at 45 mm; 300 rpm before contact.
    assert df["head_height_mm"].iloc[0] == pytest.approx(45.0)
    assert df["head_speed_rpm"].max() == pytest.approx(300.0, rel=0.05)
    assert averaged6.data.shape == (2001, len(_core.OUTPUT_NAMES))
    assert averaged6.data.dtype == np.float64
    np.testing.assert_array_equal(df["head_angle_deg"].to_numpy(), np.degrees(averaged6.si("head_angle_rad")))


def test_row_count_follows_t_end_and_out_dt(cfg6):
    cfg = cfg6.replace(t_end_s=0.05, out_dt_s=2e-4)
    r = simulate(cfg, "switching")
    assert len(r.frame) == round(0.05 / 2e-4) + 1
    assert r.summary["steps"] == round(0.05 / 1e-6)
    r = simulate(cfg, "averaged")
    assert len(r.frame) == round(0.05 / 2e-4) + 1
    assert r.summary["steps"] == round(0.05 / 5e-5)


def test_summary_keys_and_values(averaged6):
    s = averaged6.summary
    for k in SUMMARY_REQUIRED:
        assert k in s, k
    assert isinstance(s["steps"], int) and s["steps"] == 40_000
    for k in ("final_wrap_angle_deg", "closure_time_ms", "closure_torque_Nm", "wall_time_s"):
        assert isinstance(s[k], float) and math.isfinite(s[k]), k
    assert 0.0 < s["wall_time_s"] < 1.0
    df = averaged6.frame
    assert s["final_wrap_angle_deg"] == pytest.approx(df["wrap_angle_deg"].iloc[-1], rel=1e-12)
    # The closure torque is set by the current limit: K_t I_lim = 0.9 * 2.1.
    assert s["closure_torque_Nm"] == pytest.approx(0.9 * 2.1, rel=1e-3)
    assert s["stalled"] is True
    assert s["closure_time_ms"] > 0.0


# --- simulate_batch -----------------------------------------------------------------------


def _variants(cfg6, n=6):
    return [cfg6.replace(alpha=0.8 + 0.08 * i, slowing_torque_Nm=0.5 + 0.04 * i) for i in range(n)]


@pytest.mark.parametrize("threads", [1, 2])
def test_batch_keeps_order_and_equals_single_runs(cfg6, threads):
    cfgs = _variants(cfg6)
    batch = simulate_batch(cfgs, "averaged", threads=threads)
    assert len(batch) == len(cfgs)
    finals = []
    for c, b in zip(cfgs, batch, strict=True):
        single = simulate(c, "averaged")
        assert b.config is c
        np.testing.assert_array_equal(b.data, single.data)  # bit for bit
        assert b.data.tobytes() == single.data.tobytes()
        for k, v in single.summary.items():
            if k != "wall_time_s":
                assert b.summary[k] == v or (v != v and b.summary[k] != b.summary[k]), k
        finals.append(b.summary["final_wrap_angle_deg"])
    # The variants differ, so equal-to-single-run really pins the order.
    assert len(set(finals)) == len(finals)


def test_batch_threads_1_and_2_bit_identical_switching(cfg6):
    cfgs = [c.replace(t_end_s=0.03, rotation_start_cam_deg=0.9 + 0.9 * i) for i, c in enumerate(_variants(cfg6, 3))]
    one = simulate_batch(cfgs, "switching", threads=1)
    two = simulate_batch(cfgs, "switching", threads=2)
    for a, b in zip(one, two, strict=True):
        assert a.data.tobytes() == b.data.tobytes()


def test_batch_outputs_false_and_empty(cfg6):
    r = simulate_batch(_variants(cfg6, 2), "averaged", threads=2, outputs=False)
    assert all(x.data is None for x in r)
    with pytest.raises(ValueError):
        _ = r[0].frame
    assert simulate_batch([], "averaged") == []


def test_batch_errors_in_place(cfg6):
    good = cfg6
    bad = cfg6.replace(dt_switching_s=2e-6)
    with pytest.raises(InvalidParameterError):
        simulate_batch([good.replace(t_end_s=0.01), bad], "switching", threads=2)
    r = simulate_batch([good.replace(t_end_s=0.01), bad], "switching", threads=2, return_exceptions=True)
    assert not isinstance(r[0], Exception)
    assert isinstance(r[1], InvalidParameterError) and r[1].name == "dt"


# --- exceptions ----------------------------------------------------------------------------


def test_invalid_parameter_from_config_names_it(cfg6):
    with pytest.raises(InvalidParameterError) as ei:
        simulate(cfg6.replace(dt_switching_s=2e-6), "switching")  # too coarse for the band
    assert ei.value.name == "dt"
    assert "dt" in str(ei.value)
    with pytest.raises(InvalidParameterError) as ei:
        simulate(cfg6.replace(out_dt_s=1e-5), "averaged")  # below the 50 us step
    assert ei.value.name == "out_dt"
    assert issubclass(InvalidParameterError, CoreException)


@pytest.mark.parametrize(
    ("key", "value"),
    [("rot_Ld", 0.0), ("vert_R", -1.0), ("rot_J_motor", 0.0), ("alpha", float("nan"))],
)
def test_invalid_parameter_from_core_dict(cfg6, key, value):
    run = cfg6.to_core("averaged")
    run["params"][key] = value
    with pytest.raises(InvalidParameterError) as ei:
        _core.simulate(run, "averaged")
    assert ei.value.name == key


def test_unknown_and_missing_core_parameter(cfg6):
    run = cfg6.to_core("averaged")
    run["params"]["rot_Rr"] = 1.0
    with pytest.raises(InvalidParameterError) as ei:
        _core.simulate(run, "averaged")
    assert ei.value.name == "rot_Rr"
    run = cfg6.to_core("averaged")
    del run["params"]["V_dc"]
    with pytest.raises(InvalidParameterError) as ei:
        _core.simulate(run, "averaged")
    assert ei.value.name == "V_dc"


def test_diverged_has_time_and_signal(cfg6):
    # A weight the vertical motor cannot hold (121 Nm on the screw vs 4.8 Nm): runaway.
    with pytest.raises(DivergedError) as ei:
        simulate(cfg6.replace(gravity_m_s2=1e4, t_end_s=0.5), "averaged")
    e = ei.value
    assert 0.0 < e.t < 0.5
    assert e.signal in _core.OUTPUT_NAMES
    assert e.signal in ("height_m", "iq_vert_A")
    assert issubclass(DivergedError, CoreException)


def test_invalid_table(cfg6):
    a = cfg6.recipe.cam_angle_rad.copy()
    a[5] = a[4]  # not strictly increasing
    with pytest.raises(InvalidTableError) as ei:
        simulate(cfg6.replace(cam_angle_rad=a, cam_height_m=cfg6.recipe.cam_height_m), "averaged")
    assert ei.value.name == "cam"
    run = cfg6.to_core("averaged")
    run["poly"] = np.array([np.nan])
    with pytest.raises(InvalidTableError) as ei:
        _core.simulate(run, "averaged")
    assert ei.value.name == "poly"
    # The exception classes are distinct.
    assert not issubclass(InvalidTableError, InvalidParameterError)
    assert not issubclass(DivergedError, InvalidParameterError)


# --- Config.replace ------------------------------------------------------------------------


def test_replace_is_immutable(cfg6):
    before = cfg6.to_core("averaged")["params"]
    new = cfg6.replace(slowing_torque_Nm=0.7, alpha=1.2, band_A=0.05)
    assert new is not cfg6
    assert cfg6.recipe.slowing_torque_Nm == 0.6
    assert cfg6.cap.alpha == 1.0
    assert cfg6.model.band_A == 0.1
    assert cfg6.to_core("averaged")["params"] == before
    p = new.to_core("averaged")["params"]
    assert (p["T_slow"], p["alpha"], p["band"]) == (0.7, 1.2, 0.05)
    with pytest.raises(AttributeError):
        cfg6.recipe.slowing_torque_Nm = 1.0  # frozen
    # A changed config simulates differently; the original still gives the same result.
    assert simulate(new, "averaged").summary["final_wrap_angle_deg"] != simulate(cfg6, "averaged").summary[
        "final_wrap_angle_deg"
    ]


def test_replace_rejects_unknown_keys(cfg6):
    with pytest.raises(InputError) as ei:
        cfg6.replace(slowing_torque=0.7)
    assert ei.value.key == "slowing_torque"
    assert "slowing_torque" in str(ei.value)
    with pytest.raises(InputError) as ei:
        cfg6.replace(alpha=1.1, not_a_field=3)
    assert ei.value.key == "not_a_field"


def test_replace_validates_values(cfg6):
    with pytest.raises(InputError) as ei:
        cfg6.replace(band_A=-0.1)
    assert ei.value.key == "band_A"


# --- design_speed_pi -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("k_t", "inertia", "pp", "t_i", "t_omega", "k_i"),
    [(0.9, 3.1e-4, 5, 1e-4, 0.01, 1.0), (0.6, 1.29e-4, 4, 9.95e-5, 0.0, 1.0), (1.2, 2e-3, 3, 2e-4, 1e-3, 0.8)],
)
def test_design_speed_pi_closed_form(k_t, inertia, pp, t_i, t_omega, k_i):
    kp, ki = design_speed_pi(k_t, inertia, pp, t_i, t_omega, k_i)
    k_g = k_i * k_t * pp / inertia
    t_wi = t_omega + t_i
    assert kp == pytest.approx(4.0 / (9.0 * k_g * t_wi), rel=1e-14)
    assert ki == pytest.approx(1.0 / (27.0 * k_g * t_wi**2), rel=1e-14)


def test_design_speed_pi_used_by_config(cfg6):
    kp_r, ki_r, kp_v, ki_v = cfg6.speed_gains()
    tau = 1.0 / (2 * math.pi * 1600.0)
    kp, ki = design_speed_pi(0.9, 0.00011 + 2e-4, 5, tau, 0.01)
    assert kp_r == pytest.approx(100.0 * kp, rel=1e-14)  # the seed's x100
    assert ki_r == pytest.approx(ki, rel=1e-14)
    s = 0.010 / (2 * math.pi)
    kp, ki = design_speed_pi(0.6, 0.00011 + 7.6 * s * s, 4, tau, 0.0)
    assert (kp_v, ki_v) == pytest.approx((kp, ki), rel=1e-14)


def test_design_speed_pi_rejects_bad_inputs():
    with pytest.raises(InvalidParameterError) as ei:
        design_speed_pi(0.9, 0.0, 5, 1e-4, 0.01)
    assert ei.value.name == "inertia"
    with pytest.raises(InvalidParameterError):
        design_speed_pi(0.9, 3e-4, 5, 0.0, 0.0)


def test_drive_release_after_stall_holds_the_head(lab):
    """With stall_release, the drive switches the spindle off once the head has been held:
    no current reference, no torque, and the resistive load keeps the head where it
    stopped (it neither turns on nor back)."""
    import capper_tune as ct

    cfg = ct.config_for_test(lab, 6)
    held = ct.simulate(cfg)
    rel = ct.simulate(cfg.replace(stall_release_s=0.1))
    t = rel.si("time_s")
    t_stop = rel.summary["t_stop_s"]
    assert held.summary["stalled"] and rel.summary["stalled"]
    late = t > t_stop + 0.2
    assert np.all(rel.si("iq_ref_rot_A")[late] == 0.0)
    assert np.all(np.abs(rel.si("rot_shaft_torque_Nm")[late]) < 1e-6)
    assert np.all(rel.si("head_speed_rad_s")[late] == 0.0)
    assert rel.summary["final_wrap_angle_deg"] == pytest.approx(held.summary["final_wrap_angle_deg"], abs=1e-9)
    # the tightening torque the cap received is still reported after the switch-off
    assert rel.summary["closure_torque_Nm"] == pytest.approx(held.summary["closure_torque_Nm"], rel=1e-9)
    assert rel.summary["closure_torque_Nm"] > 1.8
    # before the release the two runs are the same run
    early = t < t_stop
    assert np.array_equal(rel.data[early], held.data[early])
