"""Spindle friction of the effect library against its closed form.

At constant head speed before contact the spindle carries only its friction, so in steady
state the motor's shaft torque K_t i_q equals

    T_nl + T_c + T_S exp(-omega / omega_S) + b omega

(``coulomb_friction`` with its Stribeck part, ``viscous_friction``). The speed PI's
integrator holds the head at the head speed (within 1 % over the window), and the
difference of two runs that differ only in the friction is that closed form at the speed
the head turns.
"""

from __future__ import annotations

import math

import capper_tune as ct
import numpy as np
import pytest


@pytest.fixture(scope="module")
def base():
    lab = ct.load_lab()
    return ct.config_for_test(lab, 6)


def _steady(cfg) -> tuple[float, float]:
    """Mean shaft torque [Nm] and head speed [rad/s] over the last 40 ms before contact."""
    r = ct.simulate(cfg)
    t = r.si("time_s")
    m = (t > r.summary["t_contact_s"] - 0.05) & (t < r.summary["t_contact_s"] - 0.01)
    assert m.sum() >= 30
    return float(np.mean(r.si("rot_shaft_torque_Nm")[m])), float(np.mean(r.si("head_speed_rad_s")[m]))


@pytest.mark.parametrize("omega_s", [10.0, 40.0])
def test_stribeck_torque_is_the_closed_form(base, omega_s):
    t0, w0 = _steady(base)
    t_s, t_c = 0.2, 0.03
    cfg = base.replace(effects={"coulomb_friction": {"torque_Nm": t_c, "stribeck_Nm": t_s, "stribeck_speed_rad_s": omega_s}})
    t1, w1 = _steady(cfg)
    # the speed loop holds the head speed (its integrator still settling: within 1 %)
    assert w1 == pytest.approx(w0, rel=1e-2)
    expected = t_c + t_s * math.exp(-w1 / omega_s)
    assert t1 - t0 == pytest.approx(expected, rel=0.01, abs=2e-4)


def test_stribeck_adds_breakaway_at_rest(base):
    """At rest the friction is T_c + T_S: a larger Stribeck part holds the head earlier
    in the seat: a smaller final wrap angle."""
    finals = []
    for t_s in (0.0, 0.2, 0.4):
        cfg = base.replace(effects={"coulomb_friction": {"torque_Nm": 0.0, "stribeck_Nm": t_s, "stribeck_speed_rad_s": 2.0}})
        r = ct.simulate(cfg)
        finals.append(r.summary["final_wrap_angle_deg"])
    assert finals[0] > finals[1] > finals[2]


def test_stribeck_off_is_bit_identical(base):
    """T_S = 0 leaves every output bit for bit as without the effect (whatever omega_S)."""
    a = ct.simulate(base.replace(effects={"coulomb_friction": {"torque_Nm": 0.05}}))
    b = ct.simulate(base.replace(effects={"coulomb_friction": {"torque_Nm": 0.05, "stribeck_Nm": 0.0, "stribeck_speed_rad_s": 7.0}}))
    assert np.array_equal(a.frame.to_numpy(), b.frame.to_numpy())
