"""The free-spin check of the campaign diagnose's report (identify/free_spin.py): the
torque the twin lacks before contact, split into a dry friction and a viscous drag by
speed."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from capper_tune.identify.free_spin import MIN_SPEED_SPREAD, free_spin_check, read_free_spin

LAB = Path(__file__).resolve().parents[1] / "python" / "capper_tune" / "data" / "lab"


def test_exact_line_is_recovered_with_a_zero_width_interval() -> None:
    """Errors e = -(T_c + b omega) at three speeds: the fit is the line, the residual zero."""
    w = np.array([31.4, 31.4, 52.4, 52.4, 40.0])
    e = -(0.02 + 3e-4 * w)
    c = free_spin_check(e, w)
    assert c["coulomb_Nm"]["value"] == pytest.approx(0.02, abs=1e-12)
    assert c["viscous_Nms_per_rad"]["value"] == pytest.approx(3e-4, rel=1e-9)
    for k in ("coulomb_Nm", "viscous_Nms_per_rad"):
        assert c[k]["hi95"] - c[k]["lo95"] == pytest.approx(0.0, abs=1e-9)
    assert [b["tests"] for b in c["by_speed"]] == [2, 1, 2]
    assert c["mean_missing_Nm"] == pytest.approx(float(np.mean(0.02 + 3e-4 * w)))


def test_interval_is_the_t_interval_of_least_squares() -> None:
    """With noise, the coefficients are scipy's linregress slope and intercept and the
    half widths its standard errors times t(0.975, n - 2); a drag pinned away from zero
    is named, a constant inside its interval is not."""
    from scipy import stats

    rng = np.random.default_rng(4)
    w = np.repeat([31.4, 52.4], 10)
    missing = 2e-4 * w + rng.normal(0.0, 0.002, w.size)
    c = free_spin_check(-missing, w)
    lr = stats.linregress(w, missing)
    q = stats.t.ppf(0.975, w.size - 2)
    b, t_c = c["viscous_Nms_per_rad"], c["coulomb_Nm"]
    assert b["value"] == pytest.approx(lr.slope, rel=1e-9)
    assert t_c["value"] == pytest.approx(lr.intercept, abs=1e-12)
    assert b["hi95"] - b["value"] == pytest.approx(q * lr.stderr, rel=1e-9)
    assert t_c["value"] - t_c["lo95"] == pytest.approx(q * lr.intercept_stderr, rel=1e-9)
    assert b["lo95"] > 0 and t_c["lo95"] < 0 < t_c["hi95"]
    assert "viscous drag" in c["reading"] and "dry friction" not in c["reading"]


def test_one_speed_gives_the_mean_only_and_nan_tests_are_left_out() -> None:
    w = np.full(6, 31.4)
    e = np.array([-0.01, -0.012, np.nan, -0.011, -0.009, -0.01])
    c = free_spin_check(e, w)
    assert c["coulomb_Nm"] is None and c["viscous_Nms_per_rad"] is None
    assert c["tests"] == 5 and c["mean_missing_Nm"] == pytest.approx(0.0104)
    assert "one head speed only" in c["reading"]
    # speeds closer than MIN_SPEED_SPREAD apart are one speed for the split
    w2 = np.array([30.0, 30.0, 30.0 * (1 + 0.5 * MIN_SPEED_SPREAD)])
    assert free_spin_check(np.array([-0.01, -0.01, -0.02]), w2)["viscous_Nms_per_rad"] is None
    assert read_free_spin(free_spin_check(np.array([np.nan]), np.array([30.0]))) == "no test has a free-spin window"
    with pytest.raises(ValueError, match="one length"):
        free_spin_check([0.0, 0.0], [1.0])


def test_where_the_free_spin_matches_something_is_named_about_one_time_in_twenty() -> None:
    """Pure noise at two speeds: each interval is a 95 % one, so either is pinned away from
    zero in 5 % of campaigns, and one or the other (they are strongly anti-correlated) in
    5-10 %: 6-7.5 % measured. Over 1,000 noise-only campaigns between 4 % and 10 %
    (about 3 binomial sigma either side of 7 %)."""
    rng = np.random.default_rng(0)
    w = np.repeat([31.4, 52.4], 8)
    named = [not free_spin_check(rng.normal(0.0, 0.002, w.size), w)["reading"].startswith("nothing") for _ in range(1000)]
    assert 0.04 <= np.mean(named) <= 0.10


def test_a_viscous_drag_in_the_twin_is_read_back_by_speed() -> None:
    """The physics: at steady speed before contact a viscous drag b omega adds b omega to
    the drive's torque (J domega/dt = 0). Two low and two high lab tests, each run without
    and with b = 2e-3 Nm s/rad: the base twin's free-spin errors against the run with the
    drag are -b omega, so the check reads b back within 2 % and no dry friction."""
    from capper_tune.identify import campaign_loss as camp
    from capper_tune.identify.cases import prepare_cases
    from capper_tune.io.campaign import load_lab
    from capper_tune.twin.sim import simulate_batch

    b = 2e-3
    cases = prepare_cases(load_lab(LAB), [6, 7, 16, 17])
    errors, speeds = [], []
    for case in cases:
        meas = camp._measured(case)
        r0, r1 = simulate_batch([case.config, case.config.replace(effects={"viscous_friction": {"b_Nms_per_rad": b}})])
        errors.append(camp.fast_free_spin_error(meas, r0) - camp.fast_free_spin_error(meas, r1))
        speeds.append(case.config.recipe.head_speed_rpm * math.pi / 30.0)
    c = free_spin_check(errors, speeds)
    assert len(c["by_speed"]) == 2
    assert c["viscous_Nms_per_rad"]["value"] == pytest.approx(b, rel=0.02)
    assert abs(c["coulomb_Nm"]["value"]) < 0.02 * b * max(speeds)
    assert "viscous drag" in c["reading"]
