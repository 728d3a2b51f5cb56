"""``machine.toml``, the nominal data sheet, read as-is into frozen dataclasses
(:class:`Machine` and its sections), each value checked and converted to SI.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from capper_tune.errors import InputError
from capper_tune.io._read import PathLike, _decode_utf8, _parse_toml, _read_bytes

__all__ = ["ContainerSheet", "DriveSheet", "Machine", "MotorSheet", "RotationalAxis", "RotationalMechanics", "VerticalAxis", "VerticalMechanics", "load_machine", "machine_from_mapping"]



def _check_value(value: Any, kind: str, key: str) -> Any:
    """Validate one scalar; return it normalised (float for reals, int for integers).

    ``kind`` is one of ``"pos"``, ``"nonneg"``, ``"real"`` (finite floats), ``"posint"``,
    ``"str"`` (non-empty string) or ``"optstr"`` (string or None). Raises InputError(key=key).
    """
    if kind in ("str", "optstr"):
        if value is None and kind == "optstr":
            return None
        if not isinstance(value, str):
            raise InputError(f"expected a string, got {type(value).__name__} {value!r}", key=key)
        if kind == "str" and not value.strip():
            raise InputError("must not be empty", key=key)
        return value
    if kind == "posint":
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise InputError(f"expected an integer, got {type(value).__name__} {value!r}", key=key)
        if value <= 0:
            raise InputError(f"must be a positive integer, got {_short(value)}", key=key)
        if value > 2**31 - 1:  # the core takes 32-bit counts
            raise InputError(f"too large, got {_short(value)}", key=key)
        return int(value)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"expected a number, got {type(value).__name__} {value!r}", key=key)
    try:
        x = float(value)
    except OverflowError:  # an integer beyond the float range (found by fuzzing)
        raise InputError(f"must be finite, got {_short(value)}", key=key) from None
    if not math.isfinite(x):
        raise InputError(f"must be finite, got {value!r}", key=key)
    if kind == "pos" and not x > 0.0:
        raise InputError(f"must be positive, got {value!r}", key=key)
    if kind == "nonneg" and x < 0.0:
        raise InputError(f"must not be negative, got {value!r}", key=key)
    return x


def _short(value: Any) -> str:
    """repr(value), cut to 40 characters: a 400-digit number stays a one-line message."""
    r = repr(value)
    return r if len(r) <= 40 else f"{r[:37]}..."


def _spec(kind: str, default: Any = dataclasses.MISSING) -> Any:
    return field(default=default, metadata={"check": kind})


def _section(cls: type) -> Any:
    return field(metadata={"section": cls})


def _validate_fields(obj: Any) -> None:
    """Run :func:`_check_value` on every checked field of a frozen dataclass."""
    for f in dataclasses.fields(obj):
        kind = f.metadata.get("check")
        if kind is not None:
            object.__setattr__(obj, f.name, _check_value(getattr(obj, f.name), kind, f.name))
        sub = f.metadata.get("section")
        if sub is not None and not isinstance(getattr(obj, f.name), sub):
            raise InputError(f"expected a {sub.__name__}", key=f.name)


# --------------------------------------------------------------------------------------
# Machine data sheet
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MotorSheet:
    """PMSM data (``[rotational.motor]`` / ``[vertical.motor]``), SI units."""

    pole_pairs: int = _spec("posint")
    stator_resistance_ohm: float = _spec("pos")
    inductance_d_H: float = _spec("pos")
    inductance_q_H: float = _spec("pos")
    pm_flux_linkage_Wb: float = _spec("pos")
    rotor_inertia_kgm2: float = _spec("pos")
    torque_constant_Nm_per_A: float = _spec("pos")

    def __post_init__(self) -> None:
        _validate_fields(self)


@dataclass(frozen=True)
class RotationalMechanics:
    """``[rotational.mechanics]``: head inertia [kg m^2], no-load torque [Nm], limit [A]."""

    head_inertia_kgm2: float = _spec("pos")
    no_load_torque_Nm: float = _spec("nonneg")
    current_limit_A: float = _spec("pos")

    def __post_init__(self) -> None:
        _validate_fields(self)


@dataclass(frozen=True)
class RotationalAxis:
    """The spindle: motor plus head."""

    motor: MotorSheet = _section(MotorSheet)
    mechanics: RotationalMechanics = _section(RotationalMechanics)

    def __post_init__(self) -> None:
        _validate_fields(self)

    @property
    def total_inertia_kgm2(self) -> float:
        """Rotor plus head inertia [kg m^2]."""
        return self.motor.rotor_inertia_kgm2 + self.mechanics.head_inertia_kgm2


@dataclass(frozen=True)
class VerticalMechanics:
    """``[vertical.mechanics]``: moving mass [kg], screw lead [mm], current limit [A]."""

    moving_mass_kg: float = _spec("pos")
    screw_lead_mm: float = _spec("pos")
    current_limit_A: float = _spec("pos")
    axis: str | None = _spec("optstr", None)

    def __post_init__(self) -> None:
        _validate_fields(self)

    @property
    def screw_lead_m(self) -> float:
        """Screw lead [m per motor revolution]."""
        return self.screw_lead_mm * 1e-3

    @property
    def screw_ratio_m_per_rad(self) -> float:
        """s = lead / (2 pi) [m/rad]."""
        return self.screw_lead_m / (2.0 * math.pi)


@dataclass(frozen=True)
class VerticalAxis:
    """The ball-screw axis: motor plus moving mass."""

    motor: MotorSheet = _section(MotorSheet)
    mechanics: VerticalMechanics = _section(VerticalMechanics)

    def __post_init__(self) -> None:
        _validate_fields(self)

    @property
    def reflected_inertia_kgm2(self) -> float:
        """J_motor + m s^2, the inertia seen by the motor shaft [kg m^2]."""
        s = self.mechanics.screw_ratio_m_per_rad
        return self.motor.rotor_inertia_kgm2 + self.mechanics.moving_mass_kg * s * s


@dataclass(frozen=True)
class DriveSheet:
    """``[drive]``: DC bus voltage [V], encoder resolution [counts/rev]."""

    dc_bus_V: float = _spec("pos")
    encoder_counts_per_rev: int = _spec("posint")

    def __post_init__(self) -> None:
        _validate_fields(self)

    @property
    def rad_per_count(self) -> float:
        """Motor-shaft angle of one encoder count [rad]."""
        return 2.0 * math.pi / self.encoder_counts_per_rev


@dataclass(frozen=True)
class ContainerSheet:
    """``[container]``: neck finish and thread (pitch [mm], starts, contact height [mm])."""

    neck_finish: str = _spec("str")
    thread_pitch_mm: float = _spec("pos")
    thread_starts: int = _spec("posint")
    contact_height_mm: float = _spec("pos")

    def __post_init__(self) -> None:
        _validate_fields(self)

    @property
    def thread_pitch_m(self) -> float:
        """Thread pitch [m]."""
        return self.thread_pitch_mm * 1e-3

    @property
    def thread_lead_m(self) -> float:
        """Axial advance per turn = pitch x starts [m]."""
        return self.thread_pitch_m * self.thread_starts

    @property
    def contact_height_m(self) -> float:
        """Head height at which the cap meets the bottle thread [m]."""
        return self.contact_height_mm * 1e-3


@dataclass(frozen=True)
class Machine:
    """The machine data sheet (``machine.toml``), read as-is; nested sections mirror TOML."""

    rotational: RotationalAxis = _section(RotationalAxis)
    vertical: VerticalAxis = _section(VerticalAxis)
    drive: DriveSheet = _section(DriveSheet)
    container: ContainerSheet = _section(ContainerSheet)

    def __post_init__(self) -> None:
        _validate_fields(self)

    def to_mapping(self) -> dict[str, Any]:
        """Nested dict with the TOML key names (optional keys left out when unset)."""

        def strip(d: dict[str, Any]) -> dict[str, Any]:
            return {
                k: strip(v) if isinstance(v, dict) else v for k, v in d.items() if v is not None
            }

        return strip(dataclasses.asdict(self))


def _build_section(cls: type, data: Any, prefix: str, path: PathLike | None) -> Any:
    if not isinstance(data, Mapping):
        raise InputError(
            f"expected a table [{prefix}], got {type(data).__name__}", path=path, key=prefix
        )
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in data:
        if k not in fields:
            full = f"{prefix}.{k}" if prefix else str(k)
            close = difflib.get_close_matches(str(k), list(fields), n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"unknown key{hint}", path=path, key=full)
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        full = f"{prefix}.{name}" if prefix else name
        sub = f.metadata.get("section")
        if name not in data:
            if f.default is not dataclasses.MISSING:
                continue
            what = "missing section" if sub is not None else "missing key"
            raise InputError(what, path=path, key=full)
        kwargs[name] = _build_section(sub, data[name], full, path) if sub else data[name]
    try:
        return cls(**kwargs)
    except InputError as e:
        key = f"{prefix}.{e.key}" if prefix and e.key else (e.key or prefix or None)
        raise InputError(e.message, path=path, key=key) from None


def machine_from_mapping(
    data: Mapping[str, Any],
    path: PathLike | None = None,
    *,
    extra_sections: Collection[str] = (),
) -> Machine:
    """Build and validate a :class:`Machine` from a parsed TOML mapping.

    Parameters
    ----------
    data
        The parsed document (``tomllib`` output).
    path
        The file it came from, for error messages.
    extra_sections
        Top-level sections to ignore (e.g. ``model``, ``recipe``, ``cap`` of a config file).

    Raises
    ------
    InputError
        Unknown, misspelt or missing keys, wrong types, out-of-range or non-finite values;
        ``key`` is the dotted key, e.g. ``"rotational.motor.pole_pairs"``.
    """
    if not isinstance(data, Mapping):
        raise InputError("expected a TOML table at the top level", path=path)
    skip = set(extra_sections)
    sheet = {k: v for k, v in data.items() if k not in skip}
    return _build_section(Machine, sheet, "", path)


def load_machine(path: PathLike) -> Machine:
    """Load ``machine.toml``.

    Raises
    ------
    InputError
        Missing/unreadable file, TOML syntax error (with line and column), or any
        validation error of :func:`machine_from_mapping`.
    """
    text = _decode_utf8(_read_bytes(path, "machine data sheet"), path)
    data = _parse_toml(text, path)
    return machine_from_mapping(data, path)
