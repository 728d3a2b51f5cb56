"""The core's early end (``end_after_stop_s``) and its matrix batch (``simulate_overrides``).

Early end. A run may end ``end_after_stop_s`` after the spindle axis has settled for good
(its states unchanged bit for bit from one step to the next). The claim tested here, case
by case against the same run to the end of the cycle:

- the early run's rows are the full run's first rows, bit for bit (nothing before the end
  changes);
- its summary is the full run's, bit for bit, but for the three fields documented to
  differ: ``peak_vert_torque_Nm`` and ``max_vert_error_capping_m`` (the lift after capping
  is not simulated), ``steps`` (the steps simulated), and ``wall_time_s``;
- after the end, the full run's spindle rows repeat the last early row (or, after a drive
  switch-off, only decay from it), so nothing later could change the summary;
- the run ends early exactly where the documentation says it may: the averaged fidelity,
  no disturbance in time before a switch-off, the axes independent.

``simulate_overrides`` must give, run for run, what ``simulate`` gives for the same
parameters, with errors in place and whatever the thread count.
"""

from __future__ import annotations

import math

import capper_tune as ct
import numpy as np
import pytest
from capper_tune import _core

EARLY = 0.04
#: summary fields an early end may change (see the core's Summary documentation)
MAY_DIFFER = {"peak_vert_torque_Nm", "max_vert_error_capping_m", "steps", "wall_time_s"}
#: output channels of the spindle, and those among them that decay after a switch-off
SPINDLE_HELD = ["head_angle_rad", "head_speed_rad_s", "wrap_angle_rad"]
SPINDLE_DECAY = ["rot_torque_Nm", "rot_shaft_torque_Nm", "load_torque_Nm", "iq_rot_A"]
#: and those a switch-off sets to 0 (means over a row: from the settled value to 0)
SPINDLE_OFF = ["rot_speed_ref_rad_s", "iq_ref_rot_A"]


@pytest.fixture(scope="module")
def run6():
    return ct.config_for_test(ct.load_lab(), 6).to_core("averaged")


def _with(run: dict, **params: float) -> dict:
    return {**run, "params": {**run["params"], **params}}


def _bits(x: float) -> int:
    return int(np.float64(x).view(np.int64))


def _check_early(run: dict, fidelity: str = "averaged") -> tuple[dict, dict]:
    full = _core.simulate(_with(run, end_after_stop_s=0.0), fidelity, True)
    early = _core.simulate(_with(run, end_after_stop_s=EARLY), fidelity, True)
    fs, es = full["summary"], early["summary"]
    assert set(fs) == set(es)
    for k in fs:
        if k not in MAY_DIFFER:
            assert _bits(fs[k]) == _bits(es[k]), (k, fs[k], es[k])
    fd, ed = full["data"], early["data"]
    n = len(ed)
    assert es["steps"] <= fs["steps"] and n <= len(fd)
    assert np.array_equal(ed, fd[:n]), "the early rows are the full run's first rows"
    assert es["peak_vert_torque_Nm"] <= fs["peak_vert_torque_Nm"]
    if n < len(fd):
        names = list(_core.OUTPUT_NAMES)
        last = ed[-1]
        for c in SPINDLE_HELD:
            j = names.index(c)
            assert (fd[n:, j] == last[j]).all(), c
        release = run["params"].get("stall_release", 0.0) > 0.0
        for c in SPINDLE_DECAY + SPINDLE_OFF:
            j = names.index(c)
            if not release:
                assert (fd[n:, j] == last[j]).all(), c
            else:  # from the settled value towards 0, keeping its sign
                assert (np.abs(fd[n:, j]) <= abs(last[j])).all() and (fd[n:, j] * last[j] >= 0.0).all(), c
        # ended at least end_after_stop_s after the stop
        assert ed[-1, 0] >= es["t_stop_s"] + EARLY
    return full, early


def _ended_early(full: dict, early: dict) -> bool:
    return early["summary"]["steps"] < full["summary"]["steps"]


def test_nominal_run_ends_early_with_the_full_summary(run6):
    full, early = _check_early(run6)
    assert _ended_early(full, early)
    assert early["summary"]["stalled"] == 1.0
    # it ends soon after the stop: well before the end of the 2 s cycle
    assert early["data"][-1, 0] < early["summary"]["t_stop_s"] + 0.1 < 1.5


@pytest.mark.parametrize(
    "params, ends_early",
    [
        ({"stall_release": 0.005}, True),  # switch-off before the plateau window
        ({"stall_release": 0.05}, True),
        ({"stall_release": 0.3}, True),
        # angle-periodic disturbance (no time term), as the fitted twin has
        ({"speed_dist_amp": 1.2, "speed_dist_per_rev": 2.0, "speed_dist_phase": 0.3}, True),
        ({"speed_dist_amp": 1.2, "speed_dist_per_rev": 2.0, "stall_release": 0.11}, True),
        # a disturbance in time keeps the controller moving: only a switch-off settles it
        ({"speed_dist_amp": 1.2, "speed_dist_freq": 7.0}, False),
        ({"speed_dist_amp": 1.2, "speed_dist_freq": 7.0, "stall_release": 0.05}, True),
        # effects that leave the axes independent
        ({"theta_eng": 1.3, "viscous_b": 0.004, "coulomb_T": 0.02, "periodic_amp": 0.05}, True),
        ({"kt_scale": 0.95, "inertia_scale": 1.1, "slowing_delay": 0.004, "rot_ref_ramp": 2000.0}, True),
        # the axial force couples the axes: the spindle reads the head height
        ({"top_load_k": 2.0e4, "top_load_mu_r": 0.002}, False),
        ({"top_load_preload": 20.0, "top_load_mu_r": 0.002}, False),
        # the head never stalls: too much current for the cap
        ({"rot_I_lim": 8.0, "alpha": 0.2}, False),
    ],
)
def test_early_end_cases(run6, params, ends_early):
    full, early = _check_early(_with(run6, **params))
    assert _ended_early(full, early) == ends_early


def test_data_driven_compression_term_couples_the_axes(run6):
    dd = np.zeros(len(_core.DATA_DRIVEN_FEATURES))
    dd[_core.DATA_DRIVEN_FEATURES.index("compression")] = 1.0
    full, early = _check_early({**run6, "dd_coeffs": dd})
    assert not _ended_early(full, early)
    dd[:] = 0.0
    dd[_core.DATA_DRIVEN_FEATURES.index("omega")] = 1e-3
    full, early = _check_early({**run6, "dd_coeffs": dd})
    assert _ended_early(full, early)


def test_switching_fidelity_never_settles(run6):
    """The hysteresis inverter keeps switching on a held head: the run goes to t_end."""
    p = run6["params"]
    run = _with(ct.config_for_test(ct.load_lab(), 6).to_core("switching"), t_end=1.15)
    assert run["params"]["dt"] <= 1e-6 and p["t_end"] == 2.0
    full, early = _check_early(run, "switching")
    assert not _ended_early(full, early)


@pytest.mark.parametrize("value", [0.02, 0.03 + 1.5e-3, -0.1, math.nan, math.inf])
def test_too_short_an_early_end_is_refused(run6, value):
    with pytest.raises(_core.InvalidParameterError) as ei:
        _core.simulate(_with(run6, end_after_stop_s=value), "averaged", False)
    assert ei.value.name == "end_after_stop_s"


def test_least_early_end_is_accepted(run6):
    out_dt = run6["params"]["out_dt"]
    s = _core.simulate(_with(run6, end_after_stop_s=0.03 + 2.0 * out_dt), "averaged", False)["summary"]
    assert s["steps"] < 40000


# --- simulate_overrides ----------------------------------------------------------------


NAMES = ["alpha", "theta_eng", "rot_I_lim", "omega_closure", "T_slow", "end_after_stop_s"]


def _values(n: int, seed: int = 4) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = np.column_stack([
        rng.uniform(0.8, 1.2, n), rng.uniform(0.0, 6.0, n), rng.uniform(1.7, 2.4, n),
        rng.uniform(3.0, 12.0, n), rng.uniform(0.4, 0.9, n), np.where(np.arange(n) % 2, EARLY, 0.0),
    ])  # fmt: skip
    v[3, 2] = -1.0  # an invalid current limit: an error in place
    v[5, 5] = 0.01  # too short an early end
    return v


def test_overrides_equal_simulate_run_for_run(run6):
    v = _values(10)
    summ, errs = _core.simulate_overrides(run6, NAMES, v, "averaged", None)
    assert summ.shape == (10, len(_core.SUMMARY_NAMES)) and len(errs) == 10
    j_wall = _core.SUMMARY_NAMES.index("wall_time_s")
    for i in range(10):
        run = _with(run6, **dict(zip(NAMES, map(float, v[i]), strict=True)))
        try:
            want = _core.simulate(run, "averaged", False)["summary"]
        except _core.CoreException as e:
            assert isinstance(errs[i], type(e)) and str(errs[i]) == str(e)
            assert errs[i].name == e.name
            assert np.isnan(summ[i]).all()
            continue
        assert errs[i] is None
        got = np.delete(summ[i], j_wall)
        exp = np.delete(np.array([want[k] for k in _core.SUMMARY_NAMES]), j_wall)
        assert np.array_equal(got.view(np.int64), exp.view(np.int64)), i
    assert [i for i, e in enumerate(errs) if e is not None] == [3, 5]
    assert errs[3].name == "rot_I_lim" and errs[5].name == "end_after_stop_s"


def test_overrides_bit_identical_over_threads_and_layouts(run6):
    v = _values(8, seed=9)
    j = [k for k, n in enumerate(_core.SUMMARY_NAMES) if n != "wall_time_s"]
    one, e1 = _core.simulate_overrides(run6, NAMES, v, "averaged", 1)
    two, e2 = _core.simulate_overrides(run6, NAMES, np.asfortranarray(v), "averaged", 2)
    strided, e3 = _core.simulate_overrides(run6, NAMES[::2], v[:, ::2], "averaged", 2)
    assert np.array_equal(one[:, j], two[:, j], equal_nan=True)
    assert [type(e) for e in e1] == [type(e) for e in e2]
    ref, _ = _core.simulate_overrides(run6, NAMES[::2], np.ascontiguousarray(v[:, ::2]), "averaged", 1)
    assert np.array_equal(strided[:, j], ref[:, j], equal_nan=True) and len(e3) == 8


def test_overrides_argument_errors(run6):
    v = _values(6)
    with pytest.raises(_core.InvalidParameterError) as ei:
        _core.simulate_overrides(run6, ["alpha", "alpah", *NAMES[2:]], v, "averaged", None)
    assert ei.value.name == "alpah"
    with pytest.raises(_core.InvalidTableError):
        _core.simulate_overrides(run6, NAMES[:3], v, "averaged", None)
    with pytest.raises(_core.InvalidTableError):
        _core.simulate_overrides(run6, NAMES, v, "switched", None)
    with pytest.raises(TypeError):
        _core.simulate_overrides(run6, NAMES, v[0], "averaged", None)
    summ, errs = _core.simulate_overrides(run6, NAMES, np.zeros((0, len(NAMES))), "averaged", None)
    assert summ.shape == (0, len(_core.SUMMARY_NAMES)) and errs == []
    # no columns: runs of the base itself
    summ, errs = _core.simulate_overrides(run6, [], np.zeros((2, 0)), "averaged", None)
    base = _core.simulate(run6, "averaged", False)["summary"]
    assert errs == [None, None] and summ[1, 2] == base["closure_torque_Nm"]


def test_summary_names_are_the_summary_keys(run6):
    assert list(_core.simulate(run6, "averaged", False)["summary"]) == list(_core.SUMMARY_NAMES)


# --- runs that share their steps up to contact ---------------------------------------


def _group_matrix(run: dict) -> tuple[list[str], np.ndarray]:
    """3 recipes x 4 draws (alpha, engagement angle, early end), consecutive, as a sweep
    lays them out, and a lone run between them with alpha = 0."""
    rng = np.random.default_rng(11)
    rows = []
    for i_lim in (1.9, 2.1, 2.3):
        for d in range(4):
            rows.append([i_lim, rng.uniform(0.8, 1.2), rng.uniform(0.0, 6.0), 0.0 if d == 0 else EARLY])
        if i_lim == 2.1:
            rows.append([i_lim, 0.0, 1.0, EARLY])
    return ["rot_I_lim", "alpha", "theta_eng", "end_after_stop_s"], np.array(rows)


@pytest.mark.parametrize("fidelity", ["averaged", "switching"])
def test_grouped_draws_equal_simulate_run_for_run(run6, fidelity):
    """Consecutive runs that differ only in alpha, the engagement angle and the early end
    run their steps to contact once; every summary is still that of simulate, bit for bit."""
    base = run6 if fidelity == "averaged" else _with(ct.config_for_test(ct.load_lab(), 6).to_core("switching"), t_end=0.62)
    names, v = _group_matrix(base)
    if fidelity == "switching":
        v = v[[0, 1, 4, 8]]  # a few, the switching fidelity is slow
        v[:, 0] = 2.1
    summ, errs = _core.simulate_overrides(base, names, v, fidelity, None)
    j = [k for k, n in enumerate(_core.SUMMARY_NAMES) if n != "wall_time_s"]
    for i in range(len(v)):
        want = _core.simulate(_with(base, **dict(zip(names, map(float, v[i]), strict=True))), fidelity, False)["summary"]
        exp = np.array([want[n] for n in _core.SUMMARY_NAMES])
        assert errs[i] is None
        assert np.array_equal(summ[i, j].view(np.int64), exp[j].view(np.int64)), (i, summ[i], exp)
    if fidelity == "averaged":
        steps = summ[:, _core.SUMMARY_NAMES.index("steps")]
        assert (steps[[1, 2, 3]] < steps[0]).all()  # and the early end still applies


# --- the engagement-angle path of the time loop ------------------------------------------


@pytest.mark.parametrize("fidelity, dist", [("averaged", False), ("averaged", True), ("switching", True)])
def test_engagement_angle_path_is_the_reference(fidelity, dist):
    """A run whose only departure from the plain model is an engagement angle (every sweep
    draw) takes a time loop of its own; it gives the plain-Python reference's (the general
    formulation's) numbers exactly, on the reference tests' 20 ms window with contact,
    slowing and the stall inside it."""
    from capper_tune.twin.reference import simulate_reference

    lab = ct.load_lab()
    cfg = ct.config_for_test(lab, 6)
    a, h = cfg.recipe.cam_angle_rad, cfg.recipe.cam_height_m
    i0 = int(np.argmax(h <= cfg.recipe.contact_height_mm * 1e-3)) - 5
    t_end = 0.02
    extra = {"speed_dist_amp_rpm": 3.0, "speed_dist_per_rev": 2.0, "speed_dist_phase_rad": 0.3} if dist else {}
    cfg = cfg.replace(cam_angle_rad=a[i0:] - a[i0], cam_height_m=h[i0:], rotation_start_cam_deg=0.002 * cfg.recipe.cam_speed_deg_s,
                      alpha=60.0, t_end_s=t_end, out_dt_s=5e-5 if fidelity == "averaged" else 5e-6,
                      engagement_angle_deg=0.4, **extra)
    run = cfg.to_core(fidelity)
    assert run["params"]["theta_eng"] > 0.0 and run["params"].get("kt_scale", 1.0) == 1.0
    core = _core.simulate(run, fidelity, True)["data"]
    ref = simulate_reference(run, t_end, fidelity)
    assert np.array_equal(core, ref), f"{np.count_nonzero(core != ref)} samples differ"
    wrap = core[:, list(_core.OUTPUT_NAMES).index("wrap_angle_rad")]
    load = core[:, list(_core.OUTPUT_NAMES).index("load_torque_Nm")]
    assert wrap[-1] > run["params"]["theta_eng"] and load.max() > 0.0, "engaged inside the window"
