"""The machine config: data sheet + model settings + recipe + cap/bottle pair + effects.

One TOML file describes a machine run. Its sections are those of the lab's
``machine.toml`` (read as-is) plus ``[model]``, ``[recipe]``, ``[cap]`` and
``[effects.NAME]``. Every section becomes a frozen dataclass that validates itself and
names the offending key. :meth:`Config.to_core` flattens a config into the SI parameter
set of the Rust core.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from capper_tune.errors import InputError
from capper_tune.io.cam import Cam, load_cam
from capper_tune.io.campaign import Lab
from capper_tune.io.machine import Machine, machine_from_mapping
from capper_tune.twin.effects import effect_core_params, validate_effects

__all__ = ["CapPair", "Config", "ModelSettings", "Recipe", "characteristic_for_lab", "config_for_test", "load_config"]



_DEG = math.pi / 180.0
_RPM = 2.0 * math.pi / 60.0
FIDELITIES = ("averaged", "switching")


def _check(obj: Any, name: str, kind: str) -> None:
    v = getattr(obj, name)
    if kind == "str":
        return
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InputError(f"expected a number, got {v!r}", key=name)
    if not math.isfinite(v):
        raise InputError(f"must be finite, got {v!r}", key=name)
    if kind == "pos" and v <= 0:
        raise InputError(f"must be > 0, got {v!r}", key=name)
    if kind == "nonneg" and v < 0:
        raise InputError(f"must be >= 0, got {v!r}", key=name)


def _kinds(obj: Any) -> None:
    for f in dataclasses.fields(obj):
        kind = f.metadata.get("kind")
        if kind is None:
            continue
        if getattr(obj, f.name) is None and f.metadata.get("optional"):
            continue
        _check(obj, f.name, kind)


def _f(default: Any, kind: str, optional: bool = False) -> Any:
    return field(default=default, metadata={"kind": kind, "optional": optional})


@dataclass(frozen=True)
class ModelSettings:
    """The model's own settings: controller design, current loop, solver.

    Gains are designed from the data sheet with the symmetric optimum (seed section 3.4)
    unless given explicitly. ``rot_kp_factor`` is the seed's x100 on the rotational
    proportional gain.
    """

    fidelity: str = _f("averaged", "str")
    band_A: float = _f(0.1, "pos")
    current_bandwidth_hz: float = _f(1600.0, "pos")
    dt_switching_s: float = _f(1.0e-6, "pos")
    dt_averaged_s: float = _f(5.0e-5, "pos")
    out_dt_s: float = _f(1.0e-3, "pos")
    t_end_s: float | None = _f(None, "pos", optional=True)
    rot_t_omega_s: float = _f(0.01, "nonneg")
    vert_t_omega_s: float = _f(0.0, "nonneg")
    rot_kp_factor: float = _f(100.0, "pos")
    rot_kp: float | None = _f(None, "pos", optional=True)
    rot_ki: float | None = _f(None, "nonneg", optional=True)
    vert_kp: float | None = _f(None, "pos", optional=True)
    vert_ki: float | None = _f(None, "nonneg", optional=True)
    vert_kpp: float = _f(1100.0, "pos")
    torque_filter_s: float = _f(1.0e-3, "nonneg")
    rot_ref_ramp_rpm_per_s: float = _f(0.0, "nonneg")
    #: the drive disables the spindle this long after the head stalls; 0: never (seed)
    stall_release_s: float = _f(0.0, "nonneg")
    gravity_m_s2: float = _f(9.81, "nonneg")
    speed_dist_amp_rpm: float = _f(0.0, "nonneg")
    speed_dist_freq_hz: float = _f(0.0, "nonneg")
    speed_dist_per_rev: float = _f(0.0, "nonneg")
    speed_dist_phase_rad: float = _f(0.0, "fin")

    def __post_init__(self) -> None:
        if self.fidelity not in FIDELITIES:
            raise InputError(f"must be one of {FIDELITIES}, got {self.fidelity!r}", key="fidelity")
        _kinds(self)

    @property
    def current_tau_s(self) -> float:
        """Time constant of the ideal current loop, 1 / (2 pi f_bw) [s]."""
        return 1.0 / (2.0 * math.pi * self.current_bandwidth_hz)


@dataclass(frozen=True, eq=False)
class Recipe:
    """The capping recipe as set on the machine, with the cam profile it runs."""

    cam_sheet: str = _f("", "str")
    cam_speed_deg_s: float = _f(180.0, "pos")
    gearing_factor: float = _f(10.0, "pos")
    closure_speed_rpm: float = _f(60.0, "nonneg")
    slowing_torque_Nm: float = _f(0.6, "pos")
    rotation_start_cam_deg: float = _f(45.0, "nonneg")
    current_limit_rot_A: float = _f(2.1, "pos")
    contact_height_mm: float = _f(4.6, "fin")
    cam_angle_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cam_height_m: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        _kinds(self)
        a = np.asarray(self.cam_angle_rad, dtype=np.float64)
        h = np.asarray(self.cam_height_m, dtype=np.float64)
        if a.ndim != 1 or a.shape != h.shape or a.size < 2:
            raise InputError("the recipe needs a cam profile (cam_sheet)", key="recipe.cam_sheet")
        object.__setattr__(self, "cam_angle_rad", a)
        object.__setattr__(self, "cam_height_m", h)
        if self.closure_speed_rpm > self.head_speed_rpm:
            raise InputError("closure speed above the head speed", key="closure_speed_rpm")

    @property
    def head_speed_rpm(self) -> float:
        """G Omega in rpm: cam deg/s x gearing / 6."""
        return self.cam_speed_deg_s * self.gearing_factor / 6.0

    @property
    def cycle_s(self) -> float:
        """One cam revolution [s]."""
        return 360.0 / self.cam_speed_deg_s


@dataclass(frozen=True)
class CapPair:
    """The cap/bottle pair: f(theta) and the torque-load rate alpha (eq. 6.1)."""

    poly_coeffs: tuple[float, ...] = ()
    theta_max_rad: float = _f(1.0, "pos")
    alpha: float = _f(1.0, "nonneg")
    engagement_angle_deg: float = _f(0.0, "nonneg")
    #: calibration of the engagement detector against the model's onset of f [deg]
    engagement_offset_deg: float = _f(0.0, "fin")

    def __post_init__(self) -> None:
        _kinds(self)
        c = tuple(float(x) for x in self.poly_coeffs)
        if not c or not all(math.isfinite(x) for x in c):
            raise InputError("needs finite polynomial coefficients", key="cap.poly_coeffs")
        object.__setattr__(self, "poly_coeffs", c)


_SECTIONS = {"model": ModelSettings, "recipe": Recipe, "cap": CapPair}


@dataclass(frozen=True, eq=False)
class Config:
    """One machine run: immutable; derive variants with :meth:`replace`."""

    machine: Machine
    model: ModelSettings
    recipe: Recipe
    cap: CapPair
    effects: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    label: str = ""

    def replace(self, **changes: Any) -> Config:
        """A copy with fields changed by their (unique) names, e.g.
        ``replace(slowing_torque_Nm=0.7, alpha=1.2)``. ``effects=`` replaces the effect set.
        Unknown names raise InputError naming the key.
        """
        parts: dict[str, dict[str, Any]] = {"model": {}, "recipe": {}, "cap": {}}
        top: dict[str, Any] = {}
        for key, value in changes.items():
            if key in ("effects", "label"):
                top[key] = validate_effects(value) if key == "effects" else value
                continue
            owner = [s for s, cls in _SECTIONS.items() if key in {f.name for f in dataclasses.fields(cls)}]
            if not owner:
                raise InputError("unknown config field", key=key)
            parts[owner[0]][key] = value
        new = {s: dataclasses.replace(getattr(self, s), **v) if v else getattr(self, s) for s, v in parts.items()}
        return Config(machine=self.machine, effects=top.get("effects", self.effects), label=top.get("label", self.label), **new)

    def with_effect(self, name: str, **params: float) -> Config:
        """A copy with effect ``name`` switched on (merged with any existing parameters)."""
        eff = {k: dict(v) for k, v in self.effects.items()}
        eff.setdefault(name, {}).update(params)
        return self.replace(effects=eff)

    def speed_gains(self) -> tuple[float, float, float, float]:
        """(rot_kp, rot_ki, vert_kp, vert_ki) from the SO design or the overrides."""
        from capper_tune.twin.gains import design_speed_pi

        m, ms = self.machine, self.model
        rot, vert = m.rotational, m.vertical
        kt_r = 1.5 * rot.motor.pole_pairs * rot.motor.pm_flux_linkage_Wb
        kt_v = 1.5 * vert.motor.pole_pairs * vert.motor.pm_flux_linkage_Wb
        j_r = rot.motor.rotor_inertia_kgm2 + rot.mechanics.head_inertia_kgm2
        s = vert.mechanics.screw_lead_mm * 1e-3 / (2 * math.pi)
        j_v = vert.motor.rotor_inertia_kgm2 + vert.mechanics.moving_mass_kg * s * s
        kp_r, ki_r = design_speed_pi(kt_r, j_r, rot.motor.pole_pairs, ms.current_tau_s, ms.rot_t_omega_s)
        kp_v, ki_v = design_speed_pi(kt_v, j_v, vert.motor.pole_pairs, ms.current_tau_s, ms.vert_t_omega_s)
        return (
            ms.rot_kp if ms.rot_kp is not None else kp_r * ms.rot_kp_factor,
            ms.rot_ki if ms.rot_ki is not None else ki_r,
            ms.vert_kp if ms.vert_kp is not None else kp_v,
            ms.vert_ki if ms.vert_ki is not None else ki_v,
        )

    def to_core(self, fidelity: str | None = None) -> dict[str, Any]:
        """The run dict the Rust core takes: SI parameters and the tables."""
        fid = fidelity or self.model.fidelity
        if fid not in FIDELITIES:
            raise InputError(f"fidelity must be one of {FIDELITIES}, got {fid!r}", key="fidelity")
        m, ms, r, c = self.machine, self.model, self.recipe, self.cap
        rot, vert = m.rotational, m.vertical
        kp_r, ki_r, kp_v, ki_v = self.speed_gains()
        p: dict[str, float] = {
            "rot_pole_pairs": rot.motor.pole_pairs,
            "rot_R": rot.motor.stator_resistance_ohm,
            "rot_Ld": rot.motor.inductance_d_H,
            "rot_Lq": rot.motor.inductance_q_H,
            "rot_lambda": rot.motor.pm_flux_linkage_Wb,
            "rot_J_motor": rot.motor.rotor_inertia_kgm2,
            "rot_J_head": rot.mechanics.head_inertia_kgm2,
            "rot_T_noload": rot.mechanics.no_load_torque_Nm,
            "rot_I_lim": r.current_limit_rot_A,
            "rot_Kt_nominal": rot.motor.torque_constant_Nm_per_A,
            "vert_pole_pairs": vert.motor.pole_pairs,
            "vert_R": vert.motor.stator_resistance_ohm,
            "vert_Ld": vert.motor.inductance_d_H,
            "vert_Lq": vert.motor.inductance_q_H,
            "vert_lambda": vert.motor.pm_flux_linkage_Wb,
            "vert_J_motor": vert.motor.rotor_inertia_kgm2,
            "vert_mass": vert.mechanics.moving_mass_kg,
            "vert_lead": vert.mechanics.screw_lead_mm * 1e-3,
            "vert_I_lim": vert.mechanics.current_limit_A,
            "vert_Kt_nominal": vert.motor.torque_constant_Nm_per_A,
            "gravity": ms.gravity_m_s2,
            "V_dc": m.drive.dc_bus_V,
            "band": ms.band_A,
            "current_tau": ms.current_tau_s,
            "rot_kp": kp_r,
            "rot_ki": ki_r,
            "vert_kp": kp_v,
            "vert_ki": ki_v,
            "vert_kpp": ms.vert_kpp,
            "torque_filter": ms.torque_filter_s,
            "rot_ref_ramp": ms.rot_ref_ramp_rpm_per_s * _RPM,
            "stall_release": ms.stall_release_s,
            "dt": ms.dt_switching_s if fid == "switching" else ms.dt_averaged_s,
            "t_end": ms.t_end_s if ms.t_end_s is not None else r.cycle_s,
            "out_dt": ms.out_dt_s,
            "cam_speed": r.cam_speed_deg_s * _DEG,
            "omega_head": r.head_speed_rpm * _RPM,
            "omega_closure": r.closure_speed_rpm * _RPM,
            "T_slow": r.slowing_torque_Nm,
            "t_rot_start": r.rotation_start_cam_deg / r.cam_speed_deg_s,
            "y_contact": r.contact_height_mm * 1e-3,
            "thread_pitch": m.container.thread_pitch_mm * 1e-3 * m.container.thread_starts,
            "alpha": c.alpha,
            "theta_eng": max(c.engagement_angle_deg + c.engagement_offset_deg, 0.0) * _DEG,
            "poly_theta_max": c.theta_max_rad,
            "speed_dist_amp": ms.speed_dist_amp_rpm * _RPM,
            "speed_dist_freq": ms.speed_dist_freq_hz,
            "speed_dist_per_rev": ms.speed_dist_per_rev,
            "speed_dist_phase": ms.speed_dist_phase_rad,
        }
        eff_params, dd = effect_core_params(self.effects)
        p.update(eff_params)
        return {
            "params": {k: float(v) for k, v in p.items()},
            "cam_angle": r.cam_angle_rad,
            "cam_height": r.cam_height_m,
            "poly": np.asarray(c.poly_coeffs, dtype=np.float64),
            "dd_coeffs": np.asarray(dd, dtype=np.float64),
        }


def poly_from_characteristic(ch: Any) -> tuple[float, ...]:
    """Core polynomial (ascending from the constant term c_0, the step at the onset) of a
    fitted characteristic, whose ``coeffs`` start at the linear term."""
    return (float(getattr(ch, "c0", 0.0)), *(float(c) for c in ch.coeffs))


def characteristic_for_lab(lab: Lab) -> Any:
    """f(theta) fitted to the lab's tester curves (cached per lab object)."""
    cached = getattr(lab, "_capper_characteristic", None)
    if cached is None:
        from capper_tune.twin.characteristic import fit_characteristic

        cached = fit_characteristic(list(lab.tester.values()))
        lab._capper_characteristic = cached  # type: ignore[attr-defined]
    return cached


def config_for_test(lab: Lab, test: int, *, model: ModelSettings | None = None) -> Config:
    """The config of one lab test's recipe (nominal: alpha = 1, engagement at 0)."""
    row = lab.plan.row(test)
    cam = lab.cams[row.cam_sheet]
    ch = characteristic_for_lab(lab)
    m = lab.machine
    recipe = Recipe(
        cam_sheet=row.cam_sheet,
        cam_speed_deg_s=row.cam_speed_deg_s,
        gearing_factor=row.gearing_factor,
        closure_speed_rpm=row.closure_speed_rpm,
        slowing_torque_Nm=row.slowing_torque_Nm,
        rotation_start_cam_deg=row.rotation_start_cam_deg,
        current_limit_rot_A=row.current_limit_rot_A,
        contact_height_mm=m.container.contact_height_mm,
        cam_angle_rad=cam.angle_rad,
        cam_height_m=cam.height_m,
    )
    cap = CapPair(poly_coeffs=poly_from_characteristic(ch), theta_max_rad=ch.theta_max_rad)
    return Config(machine=m, model=model or ModelSettings(), recipe=recipe, cap=cap, label=f"test {test}")


def _section_from(cls: type, data: Any, name: str, path: Path, extra: dict[str, Any] | None = None) -> Any:
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise InputError("expected a table", path=path, key=name)
    fields = {f.name for f in dataclasses.fields(cls)} - {"cam_angle_rad", "cam_height_m"}
    for k in data:
        if k not in fields:
            raise InputError("unknown key", path=path, key=f"{name}.{k}")
    try:
        return cls(**dict(data), **(extra or {}))
    except InputError as e:
        raise InputError(e.message, path=path, key=f"{name}.{e.key}" if e.key else name) from None
    except TypeError as e:  # e.g. a list where a number belongs
        raise InputError(str(e), path=path, key=name) from None


@lru_cache(maxsize=32)
def _cam_cached(path: str) -> Cam:
    return load_cam(path)


def load_config(path: str | Path) -> Config:
    """Read a machine config TOML (data sheet sections + model/recipe/cap/effects).

    ``recipe.cam_sheet`` is a path relative to the config file. ``[cap]`` takes
    ``poly_coeffs`` (ascending, theta in rad, Nm) and ``theta_max_rad``, or
    ``tester_dir`` (a folder of tester exports to fit f from).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path=path) from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path=path) from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"TOML syntax error: {e}", path=path) from None
    machine = machine_from_mapping(doc, path, extra_sections=("model", "recipe", "cap", "effects"))
    model = _section_from(ModelSettings, doc.get("model"), "model", path)
    rdoc = dict(doc.get("recipe") or {})
    sheet = rdoc.get("cam_sheet")
    if not isinstance(sheet, str) or not sheet:
        raise InputError("missing cam sheet path", path=path, key="recipe.cam_sheet")
    cam = _cam_cached(str((path.parent / sheet).resolve()))
    rdoc.setdefault("contact_height_mm", machine.container.contact_height_mm)
    recipe = _section_from(Recipe, rdoc, "recipe", path, {"cam_angle_rad": cam.angle_rad, "cam_height_m": cam.height_m})
    cdoc = dict(doc.get("cap") or {})
    if "tester_dir" in cdoc:
        from capper_tune.io.tester import load_tester_curve
        from capper_tune.twin.characteristic import fit_characteristic

        tdir = path.parent / str(cdoc.pop("tester_dir"))
        files = sorted(tdir.glob("*.txt"))
        if not files:
            raise InputError("no tester exports (*.txt) found", path=tdir, key="cap.tester_dir")
        ch = fit_characteristic([load_tester_curve(f) for f in files])
        cdoc.setdefault("poly_coeffs", list(poly_from_characteristic(ch)))
        cdoc.setdefault("theta_max_rad", ch.theta_max_rad)
    if "poly_coeffs" in cdoc and not isinstance(cdoc["poly_coeffs"], list):
        raise InputError("expected a list of numbers", path=path, key="cap.poly_coeffs")
    cdoc["poly_coeffs"] = tuple(cdoc.get("poly_coeffs", ()))
    cap = _section_from(CapPair, cdoc, "cap", path)
    effects = validate_effects(doc.get("effects") or {}, path)
    return Config(machine=machine, model=model, recipe=recipe, cap=cap, effects=effects, label=path.stem)
