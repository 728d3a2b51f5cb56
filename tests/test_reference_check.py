"""The reference check: how typical the reference test's sample is of its series, from the
measurements alone (capper_tune.identify.reference_check.reference_check).

The cases are built by hand with known seat angles and torque levels, so every figure the
check reports has a closed form here; one campaign written by the project's generator
checks the run-down torque against the samples' planted alphas.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from capper_tune.identify.cases import Case, prepare_cases
from capper_tune.identify.metrics import Events
from capper_tune.identify.reference_check import reference_check, reference_check_text

#: wrap angle of engagement and of the slowing in the hand-made cases [deg]
ENGAGE_DEG, SLOWING_DEG = 40.0, 500.0


def _case(test: int, series: str, seat_deg: float, level_Nm: float) -> Case:
    """A measured test whose head turns at 1800 deg/s from contact: a no-load torque of
    0.05 Nm before engagement, ``level_Nm`` in the run-down and a seating rise from the
    slowing on, its cap seating ``seat_deg`` after engagement."""
    w = np.arange(0.0, ENGAGE_DEG + seat_deg, 0.5)
    t = w / 1800.0
    q = np.where(w < ENGAGE_DEG, 0.05, level_Nm) + np.where(w > SLOWING_DEG, 0.02 * (w - SLOWING_DEG), 0.0)
    cm = pd.DataFrame({"t_s": t, "wrap_deg": w, "torque_Nm": q})
    ev = Events(0.0, 0.0, SLOWING_DEG / 1800.0, float(t[-1]), float(w[-1]))
    al = SimpleNamespace(engagement_angle_rad=math.radians(ENGAGE_DEG), final_wrap_angle_rad=math.radians(ENGAGE_DEG + seat_deg))
    return Case(test, series, al, (cm, ev), None)


SEATS = [550.0, 551.0, 549.0, 550.5, 549.5, 556.0]
LEVELS = [0.38, 0.39, 0.37, 0.385, 0.375, 0.38]


def _campaign() -> list[Case]:
    low = [_case(i + 1, "low", s, lv) for i, (s, lv) in enumerate(zip(SEATS, LEVELS, strict=True))]
    high = [_case(11 + i, "high", 548.0 + i, 0.36) for i in range(4)]
    return low + high


def test_an_outlier_reference_is_flagged_against_the_other_tests():
    chk = reference_check(_campaign(), 6)
    others = np.array(SEATS[:5])
    assert chk["seat_angle_deg"] == pytest.approx(556.0, abs=1e-9)
    # z against the *other* tests of the series: the outlier does not widen its own yardstick
    assert chk["seat_angle_z"] == pytest.approx((556.0 - others.mean()) / others.std(ddof=1), rel=1e-9)
    assert chk["rundown_torque_Nm"] == pytest.approx(0.38, abs=1e-12)
    assert chk["atypical"] is True
    # the most typical low test sits at the others' mean seat angle and torque level
    assert chk["series_stats"]["low"]["most_typical_test"] == 1
    text = reference_check_text(chk)
    assert "test 6" in text and "atypical" in text and "low test 1" in text


def test_a_typical_reference_is_not_flagged():
    chk = reference_check(_campaign(), 1)
    assert chk["atypical"] is False
    assert abs(chk["seat_angle_z"]) < 0.5
    assert "a typical sample" in reference_check_text(chk)
    # the high series is summarised on its own
    assert chk["series_stats"]["high"]["seat_angle_deg"]["mean"] == pytest.approx(549.5)
    assert chk["series_stats"]["high"]["tests"] == 4


def test_an_atypical_torque_level_is_flagged_too():
    cases = _campaign()
    cases[2] = _case(3, "low", 550.0, 0.45)  # seats at the mean, runs down 18 % higher
    chk = reference_check(cases, 3)
    assert abs(chk["seat_angle_z"]) < 1.0
    assert chk["rundown_torque_z"] > 3.0
    assert chk["atypical"] is True


def test_an_unknown_reference_is_refused():
    with pytest.raises(KeyError):
        reference_check(_campaign(), 99)


def test_on_a_synthetic_campaign_the_torque_level_follows_the_planted_alpha(tmp_path):
    """Through the real alignment: the seat angle is the detected one, and the run-down
    torque ranks the samples as their planted torque-load rates do."""
    from capper_tune.io.campaign import load_lab
    from capper_tune.twin.synthetic.campaign import generate_campaign

    truth = generate_campaign(tmp_path / "lab", seed=5, n_low=3, n_high=3)
    cases = prepare_cases(load_lab(tmp_path / "lab"))
    levels, alphas = [], []
    for c in cases:
        chk = reference_check(cases, c.test)
        assert chk["series"] == truth["tests"][str(c.test)]["series"]
        al = c.alignment
        assert chk["seat_angle_deg"] == pytest.approx(math.degrees(al.final_wrap_angle_rad - al.engagement_angle_rad))
        levels.append(chk["rundown_torque_Nm"])
        alphas.append(truth["tests"][str(c.test)]["alpha"])
    assert np.corrcoef(alphas, levels)[0, 1] > 0.8, (alphas, levels)
