"""The effect vocabulary (``capper_tune.twin.effects``): the axial load split from its
friction, the migration of the old three-parameter ``top_load_friction``, the
``requires`` rule (an InputError naming the key, exit 2 from the CLI), and the engaged
forms reaching the core.
"""

from __future__ import annotations

import os
from pathlib import Path

import capper_tune as ct
import numpy as np
import pytest
from capper_tune import _core
from capper_tune.cli import main
from capper_tune.errors import InputError
from capper_tune.identify.diagnose.run import SINGLE_TEST_CANDIDATES
from capper_tune.io.campaign import bundled_lab_path
from capper_tune.twin.effects import (
    EFFECTS,
    effect_core_params,
    missing_requires,
    ready_candidates,
    validate_effects,
)

OLD = {"top_load_friction": {"stiffness_N_per_m": 3.0e4, "mu_r_m": 2.0e-3, "preload_N": 60.0}}
NEW = {"axial_load": {"stiffness_N_per_m": 3.0e4, "preload_N": 60.0}, "top_load_friction": {"mu_r_m": 2.0e-3}}


def test_every_parameter_is_a_core_parameter_and_requires_are_effects():
    for e in EFFECTS.values():
        assert all(r in EFFECTS for r in e.requires), e.name
        for p in e.params:
            assert p.core in _core.PARAM_NAMES, (e.name, p.name)
            assert p.low <= p.high
    assert EFFECTS["top_load_friction"].requires == ("axial_load",)
    assert [p.core for p in EFFECTS["axial_load"].params] == ["top_load_k", "top_load_preload"]
    assert [p.core for p in EFFECTS["top_load_friction"].params] == ["top_load_mu_r"]
    for name in ("angle_periodic_torque", "engagement_periodic_torque"):
        h = next(p for p in EFFECTS[name].params if p.name == "harmonic_per_rev")
        assert (h.low, h.high) == (1.0, 6.0)


def test_old_three_parameter_top_load_migrates_to_axial_load():
    got = validate_effects(OLD)
    assert got == NEW
    assert list(got) == ["axial_load", "top_load_friction"]
    assert effect_core_params(got) == effect_core_params(validate_effects(NEW))
    # the force alone, in the old spelling, is the axial load alone
    assert validate_effects({"top_load_friction": {"preload_N": 60.0}}) == {"axial_load": {"preload_N": 60.0}}
    # other effects keep their place and values
    got = validate_effects({"viscous_friction": {"b_Nms_per_rad": 1e-3}, **OLD})
    assert got == {"viscous_friction": {"b_Nms_per_rad": 1e-3}, **NEW}


def test_old_form_simulates_as_the_new_one():
    cfg = ct.config_for_test(ct.load_lab(), 6)
    a = ct.simulate(cfg.replace(effects=OLD), fidelity="averaged")
    b = ct.simulate(cfg.replace(effects=NEW), fidelity="averaged")
    assert a.config.effects == NEW
    assert np.array_equal(a.si("rot_shaft_torque_Nm"), b.si("rot_shaft_torque_Nm"))
    assert a.si("axial_force_N").max() > 60.0


def test_friction_without_axial_load_is_an_input_error():
    with pytest.raises(InputError) as e:
        validate_effects({"top_load_friction": {"mu_r_m": 2.0e-3}})
    assert e.value.key == "effects.top_load_friction"
    assert "axial_load" in str(e.value)
    with pytest.raises(InputError) as e:
        validate_effects({"top_load_friction": {"mu_r_m": 2.0e-3, "preload_N": 5.0}, "axial_load": {"preload_N": 60.0}})
    assert e.value.key == "effects.top_load_friction.preload_N"


def _config(tmp_path: Path, effects: str) -> Path:
    lab = bundled_lab_path()
    path = tmp_path / "machine.toml"
    rel = os.path.relpath(lab, path.parent)
    path.write_text((lab / "machine.toml").read_text() + "\n[model]\nt_end_s = 0.3\n"
                    + f'\n[recipe]\ncam_sheet = "{rel}/cam/cam_low.xlsx"\n'
                    + f'\n[cap]\ntester_dir = "{rel}/torque_char"\n' + effects)
    return path


def test_config_file_old_form_loads_and_missing_requires_exits_2(tmp_path, monkeypatch, capsys):
    old = _config(tmp_path, "\n[effects.top_load_friction]\nstiffness_N_per_m = 3e4\nmu_r_m = 2e-3\npreload_N = 60.0\n")
    assert ct.load_config(old).effects == NEW
    bad = _config(tmp_path, "\n[effects.top_load_friction]\nmu_r_m = 2e-3\n")
    with pytest.raises(InputError) as e:
        ct.load_config(bad)
    assert e.value.key == "effects.top_load_friction"
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["simulate", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "effects.top_load_friction" in err and "axial_load" in err, err


def test_candidates_honour_requires():
    assert missing_requires("top_load_friction", []) == ("axial_load",)
    assert missing_requires("top_load_friction", ["axial_load", "viscous_friction"]) == ()
    assert missing_requires("viscous_friction", []) == ()
    assert "top_load_friction" not in ready_candidates(EFFECTS, [])
    assert "axial_load" in ready_candidates(EFFECTS, [])
    assert ready_candidates(["top_load_friction", "axial_load"], ["axial_load"]) == ["top_load_friction"]
    # the single-test default: the library before the engaged-only forms, the split included
    assert "axial_load" in SINGLE_TEST_CANDIDATES and "top_load_friction" in SINGLE_TEST_CANDIDATES
    # the campaign's forms only: --test N keeps its candidates and its figures
    assert not {"engaged_viscous_friction", "engaged_friction", "engagement_periodic_torque",
                "compression_friction", "thread_speed_weakening"} & set(SINGLE_TEST_CANDIDATES)


def test_engaged_forms_reach_the_core():
    cfg = ct.config_for_test(ct.load_lab(), 6)
    eff = {
        "engaged_viscous_friction": {"b_Nms_per_rad": 3e-3},
        "engaged_friction": {"torque_Nm": 0.03},
        "engagement_periodic_torque": {"amplitude_Nm": 0.04, "harmonic_per_rev": 3.0, "phase_rad": -0.6, "mean_Nm": 0.02},
    }
    p = cfg.replace(effects=eff).to_core("averaged")["params"]
    assert (p["engaged_viscous_b"], p["engaged_coulomb_T"]) == (3e-3, 0.03)
    assert (p["eng_periodic_amp"], p["eng_periodic_harmonic"], p["eng_periodic_phase"], p["eng_periodic_mean"]) == (0.04, 3.0, -0.6, 0.02)
    base = ct.simulate(cfg, fidelity="averaged")
    for name, values in eff.items():
        r = ct.simulate(cfg.replace(effects={name: values}), fidelity="averaged")
        # an engaged-only torque: a slower closure (more resistance) than the base
        assert r.summary["final_wrap_angle_deg"] < base.summary["final_wrap_angle_deg"] - 0.1, name


def test_stribeck_friction_is_the_velocity_weakening_torque_whenever_turning():
    """stribeck_friction adds T_S exp(-omega / omega_S) to the spindle's resistant torque
    while it turns (the free spin before contact at the head speed, rows where the speed
    is steady), and nothing else before contact; given twice (also as coulomb_friction's
    Stribeck part) it is an InputError naming the key."""
    e = {"stribeck_friction": {"stribeck_Nm": 0.1, "stribeck_speed_rad_s": 20.0}}
    assert effect_core_params(validate_effects(e))[0] == {"stribeck_T": 0.1, "stribeck_omega": 20.0}
    cfg = ct.config_for_test(ct.load_lab(), 6)
    a = ct.simulate(cfg.replace(effects=e), fidelity="averaged")
    b = ct.simulate(cfg, fidelity="averaged")
    sp = a.frame.head_speed_rpm.to_numpy()
    steady = np.r_[False, np.abs(np.diff(sp)) < 0.05]
    spin = (a.frame.time_s.to_numpy() < a.summary["t_contact_s"] - 0.01) & (sp > 1.0) & steady
    assert spin.sum() > 100
    omega = sp[spin] * 2 * np.pi / 60
    extra = (a.frame.load_torque_Nm - b.frame.load_torque_Nm).to_numpy()[spin]
    np.testing.assert_allclose(extra, 0.1 * np.exp(-omega / 20.0), rtol=1e-5)
    before = a.frame.time_s.to_numpy() < a.summary["t_contact_s"]
    still = before & (np.abs(sp) < 1e-9)
    assert still.sum() > 10
    assert np.array_equal(a.frame.load_torque_Nm.to_numpy()[still], b.frame.load_torque_Nm.to_numpy()[still])
    with pytest.raises(InputError) as err:
        validate_effects({"coulomb_friction": {"torque_Nm": 0.05, "stribeck_Nm": 0.1}, **e})
    assert err.value.key == "effects.coulomb_friction.stribeck_Nm"
