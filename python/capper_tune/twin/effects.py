"""The effect library's vocabulary on the Python side.

Each effect is model code in the Rust core (``rust/src/effects.rs`` and the model loop),
switched on by its parameters. This module names the effects, maps each parameter to the
core's parameter name, gives the search bounds a fit uses, and the value that means "off".
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from capper_tune.errors import InputError

__all__ = ["EFFECTS", "EffectSpec", "ParamSpec", "effect_core_params", "missing_requires", "ready_candidates",
           "validate_effects"]



@dataclass(frozen=True)
class ParamSpec:
    """One parameter of an effect.

    ``core`` is the Rust parameter name; ``low``/``high`` the search range; ``off`` the
    value at which the effect does nothing; ``log`` whether to search on a log scale;
    ``searched`` whether ``diagnose`` fits it (a parameter that is not stays at its
    configured value, "off" by default, and can still be set in a config); ``circular``
    whether it is an angle whose range is the whole circle (``low`` and ``high`` are one
    point: an estimate near them is not at a bound).
    """

    name: str
    core: str
    low: float
    high: float
    off: float
    unit: str
    log: bool = False
    searched: bool = True
    circular: bool = False


@dataclass(frozen=True)
class EffectSpec:
    """One effect: its name in reports, what it does, its parameters, and the effects it
    needs in the same model (``requires``: without them it does nothing, so a config that
    has it alone is an error, and the single-test ``diagnose`` tries it together with those
    the model lacks)."""

    name: str
    doc: str
    params: tuple[ParamSpec, ...]
    requires: tuple[str, ...] = ()


EFFECTS: dict[str, EffectSpec] = {
    e.name: e
    for e in (
        EffectSpec(
            "axial_load",
            "Axial force of the head on the cap through a preloaded compliance, from contact: "
            "F = F0 + k (z_cap - y)+, with z_cap descending one pitch per turn once the "
            "thread engages. It loads the vertical screw with its reaction (the vertical "
            "channel shows it); it makes no spindle torque by itself (see top_load_friction).",
            (
                ParamSpec("stiffness_N_per_m", "top_load_k", 5e3, 5e5, 0.0, "N/m", log=True),
                ParamSpec("preload_N", "top_load_preload", 0.0, 300.0, 0.0, "N"),
            ),
        ),
        EffectSpec(
            "top_load_friction",
            "The friction mu_r F that the axial force of axial_load causes on the spindle "
            "while the thread is engaged. Needs axial_load (without it F = 0).",
            (ParamSpec("mu_r_m", "top_load_mu_r", 1e-4, 2e-2, 0.0, "m", log=True),),
            requires=("axial_load",),
        ),
        EffectSpec(
            "compression_friction",
            "The friction mu_r k (z_cap - y)+ of the axial force's compression part alone, "
            "the force beyond axial_load's preload, on the spindle while the thread is "
            "engaged: a preload that the head's spring holds against a stop inside the "
            "head loads the vertical screw but not the thread flanks until the cap "
            "compresses the spring. Needs axial_load.",
            (ParamSpec("mu_r_m", "top_load_mu_c", 1e-4, 2e-2, 0.0, "m", log=True),),
            requires=("axial_load",),
        ),
        EffectSpec(
            "thread_speed_weakening",
            "The cap's torque alpha f(theta) falling with the head speed while the thread is "
            "engaged, -s (1 - exp(-omega / omega_w)) alpha f(theta): the thread's friction "
            "weakens with its sliding speed (the tester's curves were taken at 6 rpm, the "
            "machine runs down at hundreds), so the run-down at speed is lighter than the "
            "curves say while the seating at the closure speed is close to them. It takes "
            "torque away, where every other friction adds some.",
            (
                ParamSpec("weakening", "thread_weak_s", 0.0, 0.9, 0.0, "-"),
                ParamSpec("speed_rad_s", "thread_weak_omega", 1.0, 200.0, 1.0, "rad/s", log=True),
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
            "stribeck_friction",
            "Velocity-weakening dry friction on the spindle while it turns, T_S exp(-omega / "
            "omega_S): the Stribeck part of coulomb_friction on its own (a lubricated seal or "
            "bearing). Highest at low speed, so it tells the two speed series apart where a "
            "constant friction or a viscous drag cannot.",
            (
                ParamSpec("stribeck_Nm", "stribeck_T", 0.0, 0.5, 0.0, "Nm"),
                ParamSpec("stribeck_speed_rad_s", "stribeck_omega", 0.5, 100.0, 1.0, "rad/s", log=True),
            ),
        ),
        EffectSpec(
            "engaged_viscous_friction",
            "Viscous friction b_e omega on the spindle only while the thread is engaged.",
            (ParamSpec("b_Nms_per_rad", "engaged_viscous_b", 0.0, 0.03, 0.0, "Nm s/rad"),),
        ),
        EffectSpec(
            "engaged_friction",
            "Dry friction T_e on the spindle while the thread is engaged, independent of "
            "the axial force (at rest it is resisted through the hold logic).",
            (ParamSpec("torque_Nm", "engaged_coulomb_T", 0.0, 0.5, 0.0, "Nm"),),
        ),
        EffectSpec(
            "angle_periodic_torque",
            "A torque periodic in the wrap angle, locked to contact, A sin(k theta_wrap + phi), "
            "from contact (no mean part). The harmonic is searched as a float.",
            (
                ParamSpec("amplitude_Nm", "periodic_amp", 0.0, 0.3, 0.0, "Nm"),
                ParamSpec("harmonic_per_rev", "periodic_harmonic", 1.0, 6.0, 1.0, "1/rev"),
                ParamSpec("phase_rad", "periodic_phase", -3.14159, 3.14159, 0.0, "rad", circular=True),
            ),
        ),
        EffectSpec(
            "engagement_periodic_torque",
            "A torque locked to the thread engagement, m + A sin(k (theta_wrap - theta_eng) "
            "+ phi), while the thread is engaged, with a mean part m. The harmonic is an "
            "integer physically, searched as a float over 1..6.",
            (
                ParamSpec("amplitude_Nm", "eng_periodic_amp", 0.0, 0.3, 0.0, "Nm"),
                ParamSpec("harmonic_per_rev", "eng_periodic_harmonic", 1.0, 6.0, 1.0, "1/rev"),
                ParamSpec("phase_rad", "eng_periodic_phase", -3.14159, 3.14159, 0.0, "rad", circular=True),
                ParamSpec("mean_Nm", "eng_periodic_mean", 0.0, 0.3, 0.0, "Nm"),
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


#: The parameters ``top_load_friction`` had before the axial force became its own effect
#: (``axial_load``); :func:`validate_effects` moves them there.
_MOVED_TO_AXIAL_LOAD = ("stiffness_N_per_m", "preload_N")


def validate_effects(effects: Mapping[str, Mapping[str, object]], path: object = None) -> dict:
    """Check effect names and parameter names; returns a plain nested dict of floats.

    ``data_driven_term`` takes ``{"coeffs": {feature: value}}``.

    Migration: configs and reports written before ``axial_load`` existed put the axial
    force's ``stiffness_N_per_m`` and ``preload_N`` under ``top_load_friction``; they are
    moved to ``axial_load`` (placed before it), so old configs and diagnose reports load
    with the same model. A ``top_load_friction`` left with no parameter is dropped (it was
    the force alone). An effect whose ``requires`` are missing is an error (exit 2).
    """
    from capper_tune import _core

    effects = _migrate(effects, path)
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
    both = [k for k in ("stribeck_Nm", "stribeck_speed_rad_s") if k in out.get("coulomb_friction", {})]
    if both and "stribeck_friction" in out:
        raise InputError("the Stribeck part is given twice: here and as stribeck_friction (keep one)", path=path,
                         key=f"effects.coulomb_friction.{both[0]}")
    for name in out:
        missing = [r for r in EFFECTS[name].requires if r not in out]
        if missing:
            raise InputError(f"needs {', '.join(missing)} in the same model (without it the effect does nothing)",
                             path=path, key=f"effects.{name}")
    return out


def _migrate(effects: Mapping[str, Mapping[str, object]], path: object) -> Mapping[str, Mapping[str, object]]:
    """The old three-parameter ``top_load_friction`` as ``axial_load`` + ``top_load_friction``."""
    old = effects.get("top_load_friction")
    if not isinstance(old, Mapping) or not any(k in old for k in _MOVED_TO_AXIAL_LOAD):
        return effects
    axial = effects.get("axial_load", {})
    if not isinstance(axial, Mapping):
        return effects  # reported as "expected a table" by the caller
    moved = {k: v for k, v in old.items() if k in _MOVED_TO_AXIAL_LOAD}
    for k in moved:
        if k in axial:
            raise InputError("given both here and under axial_load (where it belongs now)", path=path,
                             key=f"effects.top_load_friction.{k}")
    rest = {k: v for k, v in old.items() if k not in _MOVED_TO_AXIAL_LOAD}
    out: dict[str, Mapping[str, object]] = {}
    for name, params in effects.items():
        if name == "top_load_friction":
            out["axial_load"] = {**axial, **moved}
            if rest:
                out[name] = rest
        elif name != "axial_load":
            out[name] = params
    return out


def missing_requires(name: str, present: Iterable[str]) -> tuple[str, ...]:
    """The effects ``name`` requires that ``present`` lacks, in order."""
    have = set(present)
    return tuple(r for r in EFFECTS[name].requires if r not in have)


def ready_candidates(names: Iterable[str], present: Iterable[str]) -> list[str]:
    """The effects of ``names`` that can be tried on a model holding the effects
    ``present``: not in it already, and with every effect they require in it."""
    have = set(present)
    return [n for n in names if n not in have and all(r in have for r in EFFECTS[n].requires)]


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
