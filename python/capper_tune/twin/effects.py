"""The effect library's vocabulary on the Python side.

Each effect is model code in the Rust core (``rust/src/effects.rs`` and the model loop),
switched on by its parameters. This module names the effects, maps each parameter to the
core's parameter name, gives the search bounds a fit uses, and the value that means "off".
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from capper_tune.errors import InputError

__all__ = ["EFFECTS", "EffectSpec", "ParamSpec", "effect_core_params", "validate_effects"]



@dataclass(frozen=True)
class ParamSpec:
    """One parameter of an effect.

    ``core`` is the Rust parameter name; ``low``/``high`` the search range; ``off`` the
    value at which the effect does nothing; ``log`` whether to search on a log scale;
    ``searched`` whether ``diagnose`` fits it (a parameter that is not stays at its
    configured value, "off" by default, and can still be set in a config).
    """

    name: str
    core: str
    low: float
    high: float
    off: float
    unit: str
    log: bool = False
    searched: bool = True


@dataclass(frozen=True)
class EffectSpec:
    name: str
    doc: str
    params: tuple[ParamSpec, ...]


EFFECTS: dict[str, EffectSpec] = {
    e.name: e
    for e in (
        EffectSpec(
            "top_load_friction",
            "Axial force of the head on the cap through a preloaded compliance, from contact: "
            "F = F0 + k (z_cap - y)+, with z_cap descending one pitch per turn once the "
            "thread engages. It adds mu_r F of friction torque on the spindle while the "
            "thread is engaged, and loads the vertical screw with its reaction.",
            (
                ParamSpec("stiffness_N_per_m", "top_load_k", 5e3, 5e5, 0.0, "N/m", log=True),
                ParamSpec("mu_r_m", "top_load_mu_r", 1e-4, 2e-2, 0.0, "m", log=True),
                ParamSpec("preload_N", "top_load_preload", 0.0, 300.0, 0.0, "N"),
            ),
        ),
        EffectSpec(
            "viscous_friction",
            "Viscous friction b omega on the spindle.",
            (ParamSpec("b_Nms_per_rad", "viscous_b", 0.0, 0.02, 0.0, "Nm s/rad"),),
        ),
        EffectSpec(
            "coulomb_friction",
            "Dry friction on the spindle while it turns (kept after slowing): the Coulomb "
            "level T_c plus a Stribeck rise towards rest, T_c + T_S exp(-omega / omega_S) "
            "(velocity weakening; at rest T_c + T_S is the breakaway torque).",
            (
                ParamSpec("torque_Nm", "coulomb_T", 0.0, 0.5, 0.0, "Nm"),
                # Model code and config, not searched: on one reference test a friction
                # rising towards rest trades against alpha (README, "Diagnose").
                ParamSpec("stribeck_Nm", "stribeck_T", 0.0, 0.5, 0.0, "Nm", searched=False),
                ParamSpec("stribeck_speed_rad_s", "stribeck_omega", 0.5, 100.0, 1.0, "rad/s", log=True, searched=False),
            ),
        ),
        EffectSpec(
            "angle_periodic_torque",
            "A torque periodic in the wrap angle, A sin(k theta_wrap + phi).",
            (
                ParamSpec("amplitude_Nm", "periodic_amp", 0.0, 0.3, 0.0, "Nm"),
                ParamSpec("harmonic_per_rev", "periodic_harmonic", 1.0, 4.0, 1.0, "1/rev"),
                ParamSpec("phase_rad", "periodic_phase", -3.14159, 3.14159, 0.0, "rad"),
            ),
        ),
        EffectSpec(
            "slowing_latency",
            "Delay and filtering between the torque crossing the slowing torque and the "
            "reference dropping to the closure speed.",
            (
                ParamSpec("delay_s", "slowing_delay", 0.0, 0.1, 0.0, "s"),
                ParamSpec("filter_s", "slowing_filter", 0.0, 0.05, 0.0, "s"),
            ),
        ),
        EffectSpec(
            "torque_constant_scale",
            "The real torque constant differs from the data sheet's (the drive still "
            "estimates torque with the nominal K_t).",
            (ParamSpec("scale", "kt_scale", 0.7, 1.3, 1.0, "-"),),
        ),
        EffectSpec(
            "inertia_scale",
            "The real spindle inertia differs from the data sheet's.",
            (ParamSpec("scale", "inertia_scale", 0.5, 2.0, 1.0, "-"),),
        ),
        EffectSpec(
            "data_driven_term",
            "A sparse regression of the torque residual on features of measured signals "
            "(see capper_tune._core.DATA_DRIVEN_FEATURES), added to the resistant torque.",
            (),
        ),
    )
}


def validate_effects(effects: Mapping[str, Mapping[str, object]], path: object = None) -> dict:
    """Check effect names and parameter names; returns a plain nested dict of floats.

    ``data_driven_term`` takes ``{"coeffs": {feature: value}}``.
    """
    from capper_tune import _core

    out: dict[str, dict] = {}
    for name, params in effects.items():
        if name not in EFFECTS:
            raise InputError(f"unknown effect; known: {', '.join(EFFECTS)}", path=path, key=f"effects.{name}")
        if not isinstance(params, Mapping):
            raise InputError("expected a table", path=path, key=f"effects.{name}")
        spec = EFFECTS[name]
        clean: dict = {}
        if name == "data_driven_term":
            for k, v in params.items():
                if k != "coeffs" or not isinstance(v, Mapping):
                    raise InputError("expected only 'coeffs = {feature = value}'", path=path, key=f"effects.{name}.{k}")
                for f, c in v.items():
                    if f not in _core.DATA_DRIVEN_FEATURES:
                        raise InputError("unknown feature", path=path, key=f"effects.{name}.coeffs.{f}")
                    clean.setdefault("coeffs", {})[f] = _num(c, path, f"effects.{name}.coeffs.{f}")
            out[name] = clean
            continue
        known = {p.name: p for p in spec.params}
        for k, v in params.items():
            if k not in known:
                raise InputError(f"unknown parameter; known: {', '.join(known)}", path=path, key=f"effects.{name}.{k}")
            clean[k] = _num(v, path, f"effects.{name}.{k}")
        out[name] = clean
    return out


def _num(v: object, path: object, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InputError(f"expected a number, got {v!r}", path=path, key=key)
    x = float(v)
    if x != x or x in (float("inf"), float("-inf")):
        raise InputError("must be finite", path=path, key=key)
    return x


def effect_core_params(effects: Mapping[str, Mapping[str, object]]) -> tuple[dict[str, float], list[float]]:
    """Core parameters and data-driven coefficients of a validated effect set."""
    from capper_tune import _core

    params: dict[str, float] = {}
    dd = [0.0] * len(_core.DATA_DRIVEN_FEATURES)
    for name, values in effects.items():
        if name == "data_driven_term":
            for f, c in dict(values.get("coeffs", {})).items():  # type: ignore[arg-type]
                dd[_core.DATA_DRIVEN_FEATURES.index(f)] = float(c)
            continue
        for p in EFFECTS[name].params:
            if p.name in values:
                params[p.core] = float(values[p.name])  # type: ignore[arg-type]
    return params, dd
