"""Loaders for a lab campaign folder (see ``data/lab/README.md``).

A lab folder holds::

    machine.toml            nominal data sheet            -> Machine
    tests.csv               test plan (one row per test)  -> TestPlan / TestRow
    reopen.csv (optional)   opening torque per sample     -> dict[str, float]
    runs/test_NN.csv        drive traces, 1 kHz           -> Trace (loaded lazily)
    torque_char/*.txt       torque-tester exports         -> TesterCurve
    cam/*.xlsx              cam profile sheets            -> Cam

Everything returned is in SI units (m, rad, rad/s, s, Nm, A, kg, kg m^2); the units of the
files are converted once, at load time, through unit tables keyed on the unit strings
written in the files. Every defect is reported as an :class:`~capper_tune.errors.InputError`
naming the file and the 1-based physical line, column, key or cell. Nothing reads past a
defect, and no loader ever writes to its input.
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import io
import math
import os
import re
import threading
import tomllib
import zipfile
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from capper_tune.errors import InputError
from capper_tune.torque_char import detect_onset

__all__ = [
    "Cam",
    "ContainerSheet",
    "DriveSheet",
    "Lab",
    "Machine",
    "MotorSheet",
    "RotationalAxis",
    "RotationalMechanics",
    "TestPlan",
    "TestRow",
    "TesterCurve",
    "Trace",
    "TRACE_CHANNELS",
    "VerticalAxis",
    "VerticalMechanics",
    "bundled_lab_path",
    "load_cam",
    "load_lab",
    "load_machine",
    "load_reopen",
    "load_test_plan",
    "load_tester_curve",
    "load_trace",
    "machine_from_mapping",
    "parse_tester_curve",
    "parse_trace",
]

PathLike = str | os.PathLike[str]

# --------------------------------------------------------------------------------------
# Units
# --------------------------------------------------------------------------------------

_DEG = math.pi / 180.0
_RPM = 2.0 * math.pi / 60.0

#: unit string -> (quantity, factor to SI). "count" quantities need the encoder
#: resolution (and, for linear axes, the screw lead) and are converted separately.
UNITS: dict[str, tuple[str, float]] = {
    "s": ("time", 1.0),
    "ms": ("time", 1e-3),
    "us": ("time", 1e-6),
    "m": ("length", 1.0),
    "mm": ("length", 1e-3),
    "um": ("length", 1e-6),
    "m/s": ("linear_speed", 1.0),
    "mm/s": ("linear_speed", 1e-3),
    "rad": ("angle", 1.0),
    "deg": ("angle", _DEG),
    "rev": ("angle", 2.0 * math.pi),
    "rad/s": ("angular_speed", 1.0),
    "deg/s": ("angular_speed", _DEG),
    "rpm": ("angular_speed", _RPM),
    "rev/s": ("angular_speed", 2.0 * math.pi),
    "Nm": ("torque", 1.0),
    "N m": ("torque", 1.0),
    "mNm": ("torque", 1e-3),
    "Ncm": ("torque", 1e-2),
    "A": ("current", 1.0),
    "mA": ("current", 1e-3),
    "N": ("force", 1.0),
    "kN": ("force", 1e3),
    "count": ("count", 1.0),
    "count/s": ("count_rate", 1.0),
}

_UNIT_RE = re.compile(r"^\s*(?P<name>.*?)\s*\[(?P<unit>[^\[\]]*)\]\s*$")
_QTY_RE = re.compile(
    r"^\s*(?P<num>[+-]?(?:\d+(?:[.,]\d*)?|[.,]\d+)(?:[eE][+-]?\d+)?)\s*(?P<unit>\S.*?)?\s*$"
)


def _unit_factor(
    unit: str,
    quantity: str,
    *,
    machine: Machine | None = None,
    linear: bool = False,
) -> float:
    """Factor that converts a value in ``unit`` to the SI unit of ``quantity``.

    Encoder counts convert to motor-shaft radians with ``encoder_counts_per_rev``; on a
    linear axis (``linear=True``) they further convert to metres through the screw lead.

    Raises
    ------
    KeyError
        Unknown unit.
    ValueError
        Known unit of another quantity, or counts without a machine data sheet.
    """
    qty, factor = UNITS[unit]
    if qty == quantity:
        return factor
    count_map = {"count": ("angle", "length"), "count_rate": ("angular_speed", "linear_speed")}
    if qty in count_map and quantity in count_map[qty]:
        if machine is None:
            raise ValueError(f"unit {unit!r} needs the machine data sheet (encoder counts)")
        rad_per_count = 2.0 * math.pi / machine.drive.encoder_counts_per_rev
        if quantity in ("angle", "angular_speed"):
            return rad_per_count
        if not linear:
            raise ValueError(f"unit {unit!r} is not a linear quantity on this axis")
        return rad_per_count * machine.vertical.mechanics.screw_lead_m / (2.0 * math.pi)
    raise ValueError(
        f"unit {unit!r} is a {qty.replace('_', ' ')}, expected a {quantity.replace('_', ' ')}"
    )


def _split_name_unit(text: str) -> tuple[str, str] | None:
    m = _UNIT_RE.match(text)
    if m is None:
        return None
    return m.group("name"), m.group("unit").strip()


# --------------------------------------------------------------------------------------
# Value checks shared by the dataclasses
# --------------------------------------------------------------------------------------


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
            raise InputError(f"must be a positive integer, got {value!r}", key=key)
        return int(value)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"expected a number, got {type(value).__name__} {value!r}", key=key)
    x = float(value)
    if not math.isfinite(x):
        raise InputError(f"must be finite, got {value!r}", key=key)
    if kind == "pos" and not x > 0.0:
        raise InputError(f"must be positive, got {value!r}", key=key)
    if kind == "nonneg" and x < 0.0:
        raise InputError(f"must not be negative, got {value!r}", key=key)
    return x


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


_TOML_POS = re.compile(r"\(at line (\d+), column (\d+)\)")


def _read_bytes(path: PathLike, what: str) -> bytes:
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found", path=path)
    if p.is_dir():
        raise InputError(f"{what} is a directory, expected a file", path=path)
    try:
        return p.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read {what}: {e.strerror or e}", path=path) from None


def _decode_utf8(data: bytes, path: PathLike) -> str:
    """Strict UTF-8 decoding (BOM allowed); binary content becomes an InputError."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise InputError(
            f"not a UTF-8 text file (undecodable byte 0x{data[e.start]:02x}; binary data?)",
            path=path,
            line=line,
        ) from None
    _reject_control_chars(text, path)
    return text


_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


def _reject_control_chars(text: str, path: PathLike) -> None:
    m = _CONTROL.search(text)
    if m is not None:
        line = text.count("\n", 0, m.start()) + 1
        raise InputError(
            f"binary data: control character 0x{ord(m.group()):02x} in a text file",
            path=path,
            line=line,
        )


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


def _parse_toml(text: str, path: PathLike) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e)
        m = _TOML_POS.search(msg)
        line = col = None
        if m is not None:
            line, col = int(m.group(1)), int(m.group(2))
            msg = _TOML_POS.sub("", msg).strip()
        elif "end of document" in msg:
            line = text.count("\n") + (0 if text.endswith("\n") else 1)
            msg = msg.replace("(at end of document)", "at end of document").strip()
        raise InputError(f"TOML syntax error: {msg}", path=path, line=line, column=col) from None


# --------------------------------------------------------------------------------------
# CSV helpers
# --------------------------------------------------------------------------------------


def _physical_lines(text: str) -> list[str]:
    """Split into physical lines (LF or CRLF), without line terminators."""
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return [ln[:-1] if ln.endswith("\r") else ln for ln in lines]


def _read_table(
    lines: Sequence[str],
    first_line: int,
    path: PathLike,
    *,
    sep: str,
    quoting: int,
    what: str,
) -> tuple[list[str], pd.DataFrame, np.ndarray]:
    """Parse a header row plus data rows with pandas, keeping every cell as text.

    Parameters
    ----------
    lines
        The physical lines, header first. Trailing blank lines are ignored.
    first_line
        1-based physical line number of the header in the file.

    Returns
    -------
    header, cells, line_numbers
        Stripped header names, a DataFrame of stripped strings (columns 0..n-1), and the
        1-based physical line of every row.
    """
    lines = list(lines)
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise InputError(f"no header row ({what})", path=path, line=first_line)
    body = "\n".join(lines)
    try:
        df = pd.read_csv(
            io.StringIO(body),
            sep=sep,
            header=None,
            dtype=str,
            keep_default_na=False,
            skip_blank_lines=False,
            quoting=quoting,
            engine="c",
        )
    except pd.errors.ParserError as e:
        m = re.search(r"line (\d+)", str(e))
        line = first_line + int(m.group(1)) - 1 if m else None
        raise InputError(f"malformed row: {e}", path=path, line=line) from None
    except (pd.errors.EmptyDataError, ValueError) as e:
        raise InputError(f"cannot parse table: {e}", path=path, line=first_line) from None
    df = df.apply(lambda c: c.str.strip())
    header = [str(h) for h in df.iloc[0].tolist()]
    cells = df.iloc[1:].reset_index(drop=True)
    cells.columns = list(range(cells.shape[1]))
    line_numbers = first_line + 1 + np.arange(len(cells))
    if len(lines) != len(cells) + 1:  # pandas merged or split lines: cannot map rows
        raise InputError("row count does not match the number of lines", path=path)
    return header, cells, line_numbers


def _check_columns(
    header: Sequence[str],
    required: Sequence[str],
    path: PathLike,
    line: int,
    *,
    exact: bool,
) -> dict[str, int]:
    """Map required column names to positions; missing/duplicate/unknown are errors."""
    pos: dict[str, int] = {}
    for i, name in enumerate(header):
        if name == "":
            raise InputError("empty column name", path=path, line=line, column=i + 1)
        if name in pos:
            raise InputError("duplicate column", path=path, line=line, column=name)
        pos[name] = i
    for name in required:
        if name not in pos:
            close = difflib.get_close_matches(name, [h for h in header if h not in required], 1)
            hint = f" (found {close[0]!r} instead?)" if close else ""
            raise InputError(f"missing column{hint}", path=path, line=line, column=name)
    if exact:
        for name in header:
            if name not in required:
                raise InputError("unknown column", path=path, line=line, column=name)
    return {name: pos[name] for name in required}


def _numeric_column(
    cells: pd.Series,
    lines: np.ndarray,
    path: PathLike,
    column: str,
    *,
    decimal_comma: bool = False,
) -> np.ndarray:
    """Convert a column of text cells to finite float64, naming the first bad cell."""
    raw = cells.astype(str)
    text = raw.str.replace(",", ".", regex=False) if decimal_comma else raw
    if decimal_comma:
        bad_sep = raw.str.contains(".", regex=False).to_numpy()
    else:
        bad_sep = np.zeros(len(raw), dtype=bool)
    values = pd.to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(values) | bad_sep
    if bad.any():
        i = int(np.argmax(bad))
        s = raw.iloc[i]
        if s == "":
            msg = "missing value"
        elif np.isnan(values[i]) and s.strip().lower().lstrip("+-") in ("nan", "na"):
            msg = f"not a finite number: {s!r}"
        elif np.isinf(values[i]):
            msg = f"not a finite number: {s!r}"
        else:
            msg = f"not a number: {s!r}"
        raise InputError(msg, path=path, line=int(lines[i]), column=column)
    return values


# --------------------------------------------------------------------------------------
# Test plan
# --------------------------------------------------------------------------------------

PLAN_COLUMNS: tuple[str, ...] = (
    "test",
    "series",
    "sample",
    "cam_sheet",
    "cam_speed_deg_s",
    "gearing_factor",
    "closure_speed_rpm",
    "slowing_torque_Nm",
    "rotation_start_cam_deg",
    "current_limit_rot_A",
)


@dataclass(frozen=True)
class TestRow:
    """One capping test of the plan: sample, cam sheet and the recipe as set on the machine.

    Units are those of ``tests.csv`` (deg/s, rpm, Nm, deg, A); the ``*_rad*`` properties
    give SI values.
    """

    __test__ = False  # not a pytest class

    test: int = _spec("posint")
    series: str = _spec("str")
    sample: str = _spec("str")
    cam_sheet: str = _spec("str")
    cam_speed_deg_s: float = _spec("pos")
    gearing_factor: float = _spec("pos")
    closure_speed_rpm: float = _spec("pos")
    slowing_torque_Nm: float = _spec("pos")
    rotation_start_cam_deg: float = _spec("nonneg")
    current_limit_rot_A: float = _spec("pos")

    def __post_init__(self) -> None:
        _validate_fields(self)

    @property
    def cam_speed_rad_s(self) -> float:
        """Cam angular speed [rad/s]."""
        return self.cam_speed_deg_s * _DEG

    @property
    def head_speed_rad_s(self) -> float:
        """Head speed before slowing = gearing x cam speed [rad/s]."""
        return self.gearing_factor * self.cam_speed_rad_s

    @property
    def closure_speed_rad_s(self) -> float:
        """Reduced (closure) head speed [rad/s]."""
        return self.closure_speed_rpm * _RPM

    @property
    def rotation_start_cam_rad(self) -> float:
        """Cam angle at which rotation starts [rad]."""
        return self.rotation_start_cam_deg * _DEG

    @property
    def rotation_start_time_s(self) -> float:
        """Time from cam angle 0 to the rotation start [s]."""
        return self.rotation_start_cam_rad / self.cam_speed_rad_s


_INT_RE = re.compile(r"^[+-]?\d+$")


@dataclass(frozen=True)
class TestPlan:
    """The test plan ``tests.csv``."""

    __test__ = False

    rows: tuple[TestRow, ...]
    path: Path | None = None

    def __post_init__(self) -> None:
        seen: set[int] = set()
        for r in self.rows:
            if r.test in seen:
                raise InputError(f"duplicate test {r.test}", path=self.path, column="test")
            seen.add(r.test)

    @property
    def tests(self) -> list[int]:
        """Test numbers in file order."""
        return [r.test for r in self.rows]

    def row(self, test: int) -> TestRow:
        """The row of ``test``; InputError naming tests.csv when it is not in the plan."""
        for r in self.rows:
            if r.test == test:
                return r
        raise InputError(f"test {test!r} is not in the test plan", path=self.path)

    def __iter__(self) -> Iterator[TestRow]:
        return iter(self.rows)

    def __len__(self) -> int:
        return len(self.rows)


def load_test_plan(path: PathLike, cam_dir: PathLike | None = None) -> TestPlan:
    """Load ``tests.csv``.

    Parameters
    ----------
    path
        The CSV file.
    cam_dir
        Folder of the cam sheets; when given, every ``cam_sheet`` must exist in it.

    Raises
    ------
    InputError
        Missing/unknown/duplicate column, empty table, duplicate test id, non-numeric,
        non-finite or out-of-range value, missing cam sheet (with line and column).
    """
    text = _decode_utf8(_read_bytes(path, "test plan"), path)
    lines = _physical_lines(text)
    header, cells, line_no = _read_table(
        lines, 1, path, sep=",", quoting=csv.QUOTE_MINIMAL, what="test plan"
    )
    pos = _check_columns(header, PLAN_COLUMNS, path, 1, exact=True)
    if len(cells) == 0:
        raise InputError("no tests (header without rows)", path=path, line=1)
    numeric = {
        "cam_speed_deg_s": "pos",
        "gearing_factor": "pos",
        "closure_speed_rpm": "pos",
        "slowing_torque_Nm": "pos",
        "rotation_start_cam_deg": "nonneg",
        "current_limit_rot_A": "pos",
    }
    rows: list[TestRow] = []
    seen: dict[int, int] = {}
    for i in range(len(cells)):
        line = int(line_no[i])
        rec = [cells.iat[i, j] for j in range(cells.shape[1])]
        if all(v == "" for v in rec):
            raise InputError("empty line", path=path, line=line)
        values: dict[str, Any] = {}
        for name in PLAN_COLUMNS:
            s = rec[pos[name]]
            if s == "":
                raise InputError("missing value", path=path, line=line, column=name)
            if name == "test":
                if not _INT_RE.match(s):
                    raise InputError(f"not an integer: {s!r}", path=path, line=line, column=name)
                v: Any = int(s)
                if v <= 0:
                    raise InputError(
                        f"must be a positive integer, got {s!r}", path=path, line=line, column=name
                    )
                if v in seen:
                    raise InputError(
                        f"duplicate test {v} (first on line {seen[v]})",
                        path=path,
                        line=line,
                        column=name,
                    )
                seen[v] = line
            elif name in numeric:
                try:
                    v = float(s)
                except ValueError:
                    raise InputError(
                        f"not a number: {s!r}", path=path, line=line, column=name
                    ) from None
                try:
                    v = _check_value(v, numeric[name], name)
                except InputError as e:
                    raise InputError(
                        f"{e.message} ({s!r})", path=path, line=line, column=name
                    ) from None
            else:
                v = s
            values[name] = v
        if cam_dir is not None:
            sheet = values["cam_sheet"]
            if not (Path(cam_dir) / sheet).is_file():
                raise InputError(
                    f"cam sheet not found: {Path(cam_dir) / sheet}",
                    path=path,
                    line=line,
                    column="cam_sheet",
                )
        rows.append(TestRow(**values))
    return TestPlan(rows=tuple(rows), path=Path(path))


def load_reopen(path: PathLike) -> dict[str, float]:
    """Load ``reopen.csv``: sample -> opening torque [Nm] (finite, >= 0).

    Raises
    ------
    InputError
        Missing/unknown column, empty table, duplicate sample, bad value (line, column).
    """
    text = _decode_utf8(_read_bytes(path, "reopen table"), path)
    header, cells, line_no = _read_table(
        _physical_lines(text), 1, path, sep=",", quoting=csv.QUOTE_MINIMAL, what="reopen table"
    )
    cols = ("sample", "opening_torque_Nm")
    pos = _check_columns(header, cols, path, 1, exact=True)
    if len(cells) == 0:
        raise InputError("no rows (header without rows)", path=path, line=1)
    out: dict[str, float] = {}
    for i in range(len(cells)):
        line = int(line_no[i])
        sample = cells.iat[i, pos["sample"]]
        s = cells.iat[i, pos["opening_torque_Nm"]]
        if sample == "":
            raise InputError("missing value", path=path, line=line, column="sample")
        if sample in out:
            raise InputError(f"duplicate sample {sample!r}", path=path, line=line, column="sample")
        if s == "":
            raise InputError("missing value", path=path, line=line, column="opening_torque_Nm")
        try:
            v = _check_value(float(s), "nonneg", "opening_torque_Nm")
        except (ValueError, InputError) as e:
            msg = e.message if isinstance(e, InputError) else "not a number"
            raise InputError(
                f"{msg} ({s!r})", path=path, line=line, column="opening_torque_Nm"
            ) from None
        out[sample] = v
    return out


# --------------------------------------------------------------------------------------
# Drive traces
# --------------------------------------------------------------------------------------

#: file channel name -> (SI frame column, quantity, linear axis?)
TRACE_CHANNELS: dict[str, tuple[str, str, bool]] = {
    "time": ("time_s", "time", False),
    "ref vertical position": ("ref_height_m", "length", True),
    "ref vertical speed": ("ref_vert_speed_m_s", "linear_speed", True),
    "ref iq vertical": ("iq_ref_vert_A", "current", False),
    "vertical position": ("height_m", "length", True),
    "vertical speed": ("vert_speed_m_s", "linear_speed", True),
    "vertical torque": ("vert_torque_Nm", "torque", False),
    "ref rotational speed": ("ref_rot_speed_rad_s", "angular_speed", False),
    "ref iq rotational": ("iq_ref_rot_A", "current", False),
    "rotational torque": ("rot_torque_Nm", "torque", False),
    "rotational speed": ("rot_speed_rad_s", "angular_speed", False),
    "rotational angle": ("rot_angle_rad", "angle", False),
}

#: column order of :attr:`Trace.frame`.
FRAME_COLUMNS: tuple[str, ...] = (
    "time_s",
    "ref_height_m",
    "ref_vert_speed_m_s",
    "iq_ref_vert_A",
    "height_m",
    "vert_speed_m_s",
    "vert_torque_Nm",
    "ref_rot_speed_rad_s",
    "iq_ref_rot_A",
    "rot_torque_Nm",
    "rot_speed_rad_s",
    "rot_angle_rad",
)

_TRACE_NAME = re.compile(r"^test_0*(\d+)\.csv$", re.IGNORECASE)
_META = re.compile(r"^#\s*(?P<key>[^:]+?)\s*:\s*(?P<value>.*?)\s*$")


@dataclass(frozen=True, eq=False)
class Trace:
    """A drive trace in SI units.

    Attributes
    ----------
    path
        The file.
    test
        Test number (from the metadata, checked against the file name).
    meta
        ``# key: value`` metadata lines (``test``, ``sample_period_s``, ...); free-text
        comment lines are joined under ``"comment"``.
    frame
        float64 DataFrame with columns :data:`FRAME_COLUMNS` (s, m, m/s, A, Nm, rad/s, rad).
    channels
        SI column -> the original header of the file.
    """

    path: Path | None
    test: int | None
    meta: Mapping[str, str]
    frame: pd.DataFrame
    channels: Mapping[str, str]

    @property
    def sample_period_s(self) -> float:
        """Median sample period [s]."""
        return float(np.median(np.diff(self.frame["time_s"].to_numpy())))

    def __len__(self) -> int:
        return len(self.frame)


def load_trace(path: PathLike, machine: Machine) -> Trace:
    """Load a drive trace ``runs/test_NN.csv`` (see :func:`parse_trace`)."""
    return parse_trace(_read_bytes(path, "trace"), machine, path=path)


def parse_trace(data: bytes | str, machine: Machine, *, path: PathLike = "<trace>") -> Trace:
    """Parse a drive trace export and convert it to SI units.

    Parameters
    ----------
    data
        The file content (bytes are decoded as strict UTF-8).
    machine
        Data sheet, for encoder counts and screw lead (count-based units).
    path
        Name used in error messages and for the file-name/test-number check.

    Raises
    ------
    InputError
        Empty file, no header, header without rows, missing/renamed/duplicate channel,
        a column without unit or with an unknown unit, text or NaN/inf in a number, a row
        with a wrong number of fields, time not strictly increasing, metadata disagreeing
        with the file name or the time column, binary content, or a rotation that never
        starts. Each names the file and the line and/or column.
    """
    text = _decode_utf8(data, path) if isinstance(data, bytes) else data
    if isinstance(data, str):
        _reject_control_chars(text, path)
    if not text.strip():
        raise InputError("empty file", path=path)
    lines = _physical_lines(text)
    meta: dict[str, str] = {}
    comments: list[str] = []
    h = 0
    while h < len(lines) and (lines[h].lstrip().startswith("#") or not lines[h].strip()):
        s = lines[h].strip()
        if s:
            m = _META.match(s)
            if m is not None:
                key = m.group("key")
                if key in meta:
                    raise InputError(
                        f"duplicate metadata key {key!r}", path=path, line=h + 1, key=key
                    )
                meta[key] = m.group("value")
            else:
                comments.append(s.lstrip("#").strip())
        h += 1
    if comments:
        meta.setdefault("comment", " | ".join(comments))
    if h >= len(lines):
        raise InputError("no header row (metadata only)", path=path, line=h)
    header_line = h + 1
    body = lines[h:]
    while len(body) > 1 and not body[-1].strip():
        body.pop()
    n_fields = body[0].count(",") + 1
    for k, ln in enumerate(body[1:]):
        if not ln.strip():
            raise InputError("empty line inside the data", path=path, line=header_line + 1 + k)
        nf = ln.count(",") + 1
        if nf != n_fields:
            kind = "truncated row" if nf < n_fields else "too many fields"
            raise InputError(
                f"{kind}: {nf} fields, expected {n_fields}", path=path, line=header_line + 1 + k
            )
    header, cells, line_no = _read_table(
        body, header_line, path, sep=",", quoting=csv.QUOTE_NONE, what="trace"
    )
    # channel names and units
    by_name: dict[str, tuple[int, str, str]] = {}
    for i, col in enumerate(header):
        nu = _split_name_unit(col)
        if nu is None:
            raise InputError(
                "column name without a unit in brackets, e.g. 'time [s]'",
                path=path,
                line=header_line,
                column=col or i + 1,
            )
        name, unit = nu
        if name in by_name:
            raise InputError("duplicate channel", path=path, line=header_line, column=col)
        by_name[name] = (i, unit, col)
    for name in TRACE_CHANNELS:
        if name not in by_name:
            close = difflib.get_close_matches(
                name, [n for n in by_name if n not in TRACE_CHANNELS], n=1, cutoff=0.5
            )
            hint = f" (found {by_name[close[0]][2]!r} instead?)" if close else ""
            raise InputError(
                f"missing channel {name!r}{hint}", path=path, line=header_line, column=name
            )
    if len(cells) == 0:
        raise InputError("header without data rows", path=path, line=header_line)
    if len(cells) < 2:
        raise InputError(
            "only one data row; a trace needs at least two", path=path, line=header_line + 1
        )
    frame: dict[str, np.ndarray] = {}
    channels: dict[str, str] = {}
    for name, (si_col, qty, linear) in TRACE_CHANNELS.items():
        i, unit, col = by_name[name]
        try:
            factor = _unit_factor(unit, qty, machine=machine, linear=linear)
        except KeyError:
            raise InputError(
                f"unknown unit {unit!r}", path=path, line=header_line, column=col
            ) from None
        except ValueError as e:
            raise InputError(str(e), path=path, line=header_line, column=col) from None
        frame[si_col] = _numeric_column(cells[i], line_no, path, col) * factor
        channels[si_col] = col
    # sanity of the time base and metadata
    t = frame["time_s"]
    dt = np.diff(t)
    if (dt <= 0).any():
        k = int(np.argmax(dt <= 0)) + 1
        raise InputError(
            f"time not strictly increasing ({t[k - 1]:.6g} s then {t[k]:.6g} s)",
            path=path,
            line=int(line_no[k]),
            column=channels["time_s"],
        )
    test = _trace_test_number(meta, path, lines)
    if "sample_period_s" in meta:
        line = _meta_line(lines, "sample_period_s")
        try:
            ts = float(meta["sample_period_s"])
        except ValueError:
            raise InputError(
                f"not a number: {meta['sample_period_s']!r}",
                path=path,
                line=line,
                key="sample_period_s",
            ) from None
        if not (math.isfinite(ts) and ts > 0):
            raise InputError(
                "must be a positive number", path=path, line=line, key="sample_period_s"
            )
        med = float(np.median(dt))
        if abs(med - ts) > 0.05 * ts:
            raise InputError(
                f"sample period {ts:g} s disagrees with the time column (median step {med:g} s)",
                path=path,
                line=line,
                key="sample_period_s",
            )
    ref = frame["ref_rot_speed_rad_s"]
    if not (np.abs(ref) > 0).any():
        raise InputError(
            "rotation never starts: the reference rotational speed is 0 throughout",
            path=path,
            column=channels["ref_rot_speed_rad_s"],
        )
    df = pd.DataFrame({c: frame[c].astype(np.float64) for c in FRAME_COLUMNS})
    return Trace(
        path=Path(path) if not isinstance(path, Path) else path,
        test=test,
        meta=dict(meta),
        frame=df,
        channels=channels,
    )


def _meta_line(lines: Sequence[str], key: str) -> int | None:
    for i, ln in enumerate(lines):
        if not ln.lstrip().startswith("#"):
            break
        m = _META.match(ln.strip())
        if m is not None and m.group("key") == key:
            return i + 1
    return None


def _trace_test_number(meta: Mapping[str, str], path: PathLike, lines: Sequence[str]) -> int | None:
    m = _TRACE_NAME.match(Path(os.fspath(path)).name)
    from_name = int(m.group(1)) if m else None
    if "test" not in meta:
        return from_name
    line = _meta_line(lines, "test")
    s = meta["test"]
    if not _INT_RE.match(s):
        raise InputError(f"test number is not an integer: {s!r}", path=path, line=line, key="test")
    n = int(s)
    if from_name is not None and n != from_name:
        raise InputError(
            f"metadata says test {n} but the file name says test {from_name}",
            path=path,
            line=line,
            key="test",
        )
    return n


# --------------------------------------------------------------------------------------
# Torque-tester curves
# --------------------------------------------------------------------------------------

_TESTER_HEADER = re.compile(
    r"^\s*(?P<a>[A-Za-z][^;\[\]]*?)\s*\[(?P<au>[^\]]*)\]\s*;\s*(?P<t>[A-Za-z][^;\[\]]*?)\s*\[(?P<tu>[^\]]*)\]\s*;?\s*$"
)
_TESTER_NAME = re.compile(r"^sample_(.+)\.txt$", re.IGNORECASE)
_COMMA_NUMBER = re.compile(r"^[+-]?(?:\d+(?:,\d*)?|,\d+)(?:[eE][+-]?\d+)?$")


@dataclass(frozen=True, eq=False)
class TesterCurve:
    """One torque-tester run: torque against angle from the instrument's start.

    Attributes
    ----------
    sample
        Sample id (``Sample:`` header field or the file name).
    meta
        Header fields as text, e.g. ``{"Speed": "6 rpm", "Axial load": "10 N"}``; the first
        header line is stored under ``"title"``.
    angle_rad
        Angle from the instrument's start [rad], strictly increasing.
    torque_Nm
        Torque [Nm].
    path
        Source file, if any.
    onset_rad
        Thread-engagement angle found by :func:`capper_tune.torque_char.detect_onset`
        (computed on construction when not given).
    """

    __test__ = False  # not a pytest class

    sample: str
    meta: Mapping[str, str]
    angle_rad: np.ndarray
    torque_Nm: np.ndarray
    path: Path | None = None
    onset_rad: float | None = None

    def __post_init__(self) -> None:
        a = np.array(self.angle_rad, dtype=np.float64)
        tq = np.array(self.torque_Nm, dtype=np.float64)
        if a.ndim != 1 or tq.shape != a.shape:
            raise InputError("angle and torque must be 1-D arrays of equal length", path=self.path)
        if len(a) < 10:
            raise InputError(f"too few data rows ({len(a)})", path=self.path)
        if not (np.isfinite(a).all() and np.isfinite(tq).all()):
            raise InputError("angle and torque must be finite", path=self.path)
        if (np.diff(a) <= 0).any():
            raise InputError("angle not strictly increasing", path=self.path)
        a.flags.writeable = False
        tq.flags.writeable = False
        object.__setattr__(self, "angle_rad", a)
        object.__setattr__(self, "torque_Nm", tq)
        object.__setattr__(self, "meta", dict(self.meta))
        if self.onset_rad is None:
            try:
                onset = detect_onset(a, tq)
            except InputError as e:
                raise e.with_context(path=self.path) from None
            object.__setattr__(self, "onset_rad", float(onset))

    @property
    def speed_rad_s(self) -> float | None:
        """Tester speed from the ``Speed`` header field [rad/s], if present."""
        return _meta_quantity(self.meta, "speed", "angular_speed", self.path)

    @property
    def axial_load_N(self) -> float | None:
        """Axial load from the ``Axial load`` header field [N], if present."""
        return _meta_quantity(self.meta, "axial load", "force", self.path)


def _meta_quantity(
    meta: Mapping[str, str], name: str, quantity: str, path: Path | None
) -> float | None:
    for k, v in meta.items():
        if k.strip().lower() == name:
            return _parse_quantity(v, quantity, path, k, None)
    return None


def _parse_quantity(
    text: str, quantity: str, path: PathLike | None, key: str, line: int | None
) -> float:
    m = _QTY_RE.match(text)
    if m is None or m.group("unit") is None:
        raise InputError(
            f"expected a number with a unit, got {text!r}", path=path, line=line, key=key
        )
    try:
        factor = _unit_factor(m.group("unit"), quantity)
    except (KeyError, ValueError):
        raise InputError(
            f"unknown unit {m.group('unit')!r}", path=path, line=line, key=key
        ) from None
    return float(m.group("num").replace(",", ".")) * factor


def load_tester_curve(path: PathLike) -> TesterCurve:
    """Load a torque-tester export ``torque_char/sample_X.txt`` (see :func:`parse_tester_curve`)."""
    return parse_tester_curve(_read_bytes(path, "torque-tester file"), path=path)


def parse_tester_curve(data: bytes, *, path: PathLike = "<tester>") -> TesterCurve:
    """Parse a torque-tester export.

    The format: latin-1 text, CRLF (LF accepted), free-text header lines (``Key: value``
    fields separated by runs of spaces are collected into ``meta``), a column header line
    such as ``Angle[deg];Torque[Nm]``, then ``;``-separated rows with decimal commas.

    Raises
    ------
    InputError
        Binary content, no column header, unknown units, header without rows, a garbage
        or incomplete line, NaN/inf, non-increasing angle, or a torque that never rises
        above the noise (no thread onset). Each names the file and, where there is one,
        the line.
    """
    text = data.decode("latin-1")
    _reject_control_chars(text, path)
    lines = _physical_lines(text)
    if not any(ln.strip() for ln in lines):
        raise InputError("empty file", path=path)
    h = None
    for i, ln in enumerate(lines):
        if _TESTER_HEADER.match(ln):
            h = i
            break
        if _COMMA_NUMBER.match(ln.split(";")[0].strip()) and ";" in ln:
            raise InputError(
                "data row before the column header line 'Angle[deg];Torque[Nm]'",
                path=path,
                line=i + 1,
            )
    if h is None:
        raise InputError("no column header line such as 'Angle[deg];Torque[Nm]'", path=path)
    meta: dict[str, str] = {}
    for i, ln in enumerate(lines[:h]):
        s = ln.strip()
        if not s:
            continue
        if i == 0:
            meta["title"] = s
        for part in re.split(r"\s{2,}|\t", s):
            if ":" in part:
                k, v = part.split(":", 1)
                k, v = k.strip(), v.strip()
                if k:
                    if k in meta and meta[k] != v:
                        raise InputError(
                            f"header field {k!r} given twice", path=path, line=i + 1, key=k
                        )
                    meta[k] = v
    m = _TESTER_HEADER.match(lines[h])
    assert m is not None
    units = {"angle": (m.group("a"), m.group("au")), "torque": (m.group("t"), m.group("tu"))}
    factors: dict[str, float] = {}
    for qty, (name, unit) in units.items():
        if not name.lower().startswith(qty):
            raise InputError(f"expected a {qty} column, got {name!r}", path=path, line=h + 1)
        try:
            factors[qty] = _unit_factor(unit.strip(), qty)
        except (KeyError, ValueError):
            raise InputError(f"unknown {qty} unit {unit!r}", path=path, line=h + 1) from None
    body = lines[h + 1 :]
    while body and not body[-1].strip():
        body.pop()
    if not body:
        raise InputError("no data rows after the column header", path=path, line=h + 1)
    for k, ln in enumerate(body):
        line = h + 2 + k
        parts = ln.split(";")
        if parts and parts[-1].strip() == "" and len(parts) == 3:
            parts = parts[:2]  # tolerate a trailing separator
        if len(parts) != 2:
            raise InputError(
                f"garbage line: expected 'angle;torque', got {ln!r}", path=path, line=line
            )
        for p, col in zip(parts, ("angle", "torque"), strict=True):
            s = p.strip()
            if not _COMMA_NUMBER.match(s):
                low = s.lower().lstrip("+-")
                what = (
                    "not a finite number"
                    if low in ("nan", "inf", "infinity", "na")
                    else "not a number"
                )
                raise InputError(f"{what}: {s!r}", path=path, line=line, column=col)
    header_text = lines[h]
    _, cells, line_no = _read_table(
        [header_text, *body], h + 1, path, sep=";", quoting=csv.QUOTE_NONE, what="tester"
    )
    angle = _numeric_column(cells[0], line_no, path, "angle", decimal_comma=True) * factors["angle"]
    torque = (
        _numeric_column(cells[1], line_no, path, "torque", decimal_comma=True) * factors["torque"]
    )
    da = np.diff(angle)
    if (da <= 0).any():
        k = int(np.argmax(da <= 0)) + 1
        raise InputError(
            "angle not strictly increasing", path=path, line=int(line_no[k]), column="angle"
        )
    fname = Path(os.fspath(path)).name
    nm = _TESTER_NAME.match(fname)
    sample = meta.get("Sample") or (nm.group(1) if nm else None)
    if sample is None:
        raise InputError(
            "no sample id (no 'Sample:' header field, file name not sample_X.txt)", path=path
        )
    if nm is not None and "Sample" in meta and meta["Sample"] != nm.group(1):
        raise InputError(
            f"header says sample {meta['Sample']!r} but the file name says {nm.group(1)!r}",
            path=path,
            key="Sample",
        )
    curve = TesterCurve(
        sample=sample, meta=meta, angle_rad=angle, torque_Nm=torque, path=Path(path)
    )
    for k, v in meta.items():  # validate the quantities that have a meaning
        low = k.lower()
        if low == "speed":
            _parse_quantity(v, "angular_speed", path, k, _header_line(lines, k, h))
        elif low == "axial load":
            _parse_quantity(v, "force", path, k, _header_line(lines, k, h))
    return curve


def _header_line(lines: Sequence[str], key: str, h: int) -> int | None:
    for i in range(h):
        if f"{key}:" in lines[i]:
            return i + 1
    return None


# --------------------------------------------------------------------------------------
# Cam sheets
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Cam:
    """A cam profile sheet.

    Attributes
    ----------
    name
        File name (as referenced by ``tests.csv``).
    cam_speed_rad_s
        Cam angular speed of the sheet (cell B2) [rad/s].
    gearing_factor
        Gearing factor of the sheet (cell B3).
    angle_rad
        Cam angle [rad], strictly increasing.
    height_m
        Head height [m] (0 = cap fully closed).
    path
        Source file, if any.
    """

    name: str
    cam_speed_rad_s: float
    gearing_factor: float
    angle_rad: np.ndarray
    height_m: np.ndarray
    path: Path | None = None

    def __post_init__(self) -> None:
        a = np.array(self.angle_rad, dtype=np.float64)
        h = np.array(self.height_m, dtype=np.float64)
        if a.ndim != 1 or h.shape != a.shape or len(a) < 2:
            raise InputError("cam table needs at least two (angle, height) rows", path=self.path)
        if not (np.isfinite(a).all() and np.isfinite(h).all()):
            raise InputError("cam table must be finite", path=self.path)
        if (np.diff(a) <= 0).any():
            raise InputError("cam angles not strictly increasing", path=self.path)
        _check_value(self.cam_speed_rad_s, "pos", "cam_speed_rad_s")
        _check_value(self.gearing_factor, "pos", "gearing_factor")
        a.flags.writeable = False
        h.flags.writeable = False
        object.__setattr__(self, "angle_rad", a)
        object.__setattr__(self, "height_m", h)

    def height_at(self, t_s: np.ndarray, cam_speed_rad_s: float) -> np.ndarray:
        """Head height [m] at times ``t_s`` [s] after cam angle 0.

        The cam angle is ``cam_speed_rad_s * t``; before the first and after the last table
        angle the end heights are held.
        """
        phi = np.asarray(t_s, dtype=np.float64) * float(cam_speed_rad_s)
        return np.interp(phi, self.angle_rad, self.height_m)

    def contact_angle_rad(self, contact_height_m: float) -> float:
        """Cam angle [rad] of the first downward crossing of ``contact_height_m``."""
        h = self.height_m
        above = h >= contact_height_m
        idx = np.nonzero(above[:-1] & ~above[1:])[0]
        if len(idx) == 0:
            raise InputError(
                f"the cam never descends below the contact height {contact_height_m * 1e3:g} mm",
                path=self.path,
            )
        i = int(idx[0])
        f = (h[i] - contact_height_m) / (h[i] - h[i + 1])
        return float(self.angle_rad[i] + f * (self.angle_rad[i + 1] - self.angle_rad[i]))

    def contact_time_s(self, contact_height_m: float, cam_speed_rad_s: float) -> float:
        """Time [s] after cam angle 0 of the first downward crossing of the contact height."""
        return self.contact_angle_rad(contact_height_m) / float(cam_speed_rad_s)


def _cell_number(value: Any, cell: str, what: str, path: PathLike) -> float:
    if value is None or (isinstance(value, str) and not value.strip()):
        raise InputError(f"{what} is missing", path=path, cell=cell)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = "text" if isinstance(value, str) else type(value).__name__
        raise InputError(f"{what} is {kind}, not a number: {value!r}", path=path, cell=cell)
    x = float(value)
    if not math.isfinite(x):
        raise InputError(f"{what} is not finite: {value!r}", path=path, cell=cell)
    return x


def _cell_unit(label: Any, cell: str, quantity: str, default_what: str, path: PathLike) -> float:
    if not isinstance(label, str):
        raise InputError(f"missing header (expected {default_what})", path=path, cell=cell)
    nu = _split_name_unit(label)
    if nu is None:
        raise InputError(
            f"header {label!r} states no unit (expected {default_what})", path=path, cell=cell
        )
    try:
        return _unit_factor(nu[1], quantity)
    except (KeyError, ValueError):
        raise InputError(
            f"unknown unit {nu[1]!r} in header {label!r}", path=path, cell=cell
        ) from None


def load_cam(path: PathLike) -> Cam:
    """Load a cam profile sheet (``cam/*.xlsx``).

    Layout (first worksheet): A2/B2 cam angular speed label/value (e.g.
    ``Cam angular speed [deg/s]``), A3/B3 gearing factor, row 5 the table header
    (``Cam angle [deg]``, ``Height [mm]``), rows 6.. the table until the first empty row.

    Raises
    ------
    InputError
        File missing, not an xlsx, speed/gearing cell missing or not a number, table cells
        missing or text, angles not increasing, data after an empty row (naming the cell).
    """
    import openpyxl
    from openpyxl.utils.exceptions import InvalidFileException

    p = Path(path)
    if not p.is_file():
        raise InputError("cam sheet not found", path=path)
    try:
        wb = openpyxl.load_workbook(p, read_only=False, data_only=True)
    except (
        zipfile.BadZipFile,
        InvalidFileException,
        KeyError,
        OSError,
        ValueError,
        TypeError,
    ) as e:
        raise InputError(
            f"not a readable .xlsx workbook ({type(e).__name__}: {e})", path=path
        ) from None
    try:
        ws = wb.worksheets[0]
        speed_f = _cell_unit(
            ws["A2"].value, "A2", "angular_speed", "'Cam angular speed [deg/s]'", path
        )
        speed = _cell_number(ws["B2"].value, "B2", "cam angular speed", path) * speed_f
        if speed <= 0:
            raise InputError(
                f"cam angular speed must be positive, got {ws['B2'].value!r}", path=path, cell="B2"
            )
        gearing = _cell_number(ws["B3"].value, "B3", "gearing factor", path)
        if gearing <= 0:
            raise InputError(
                f"gearing factor must be positive, got {gearing!r}", path=path, cell="B3"
            )
        af = _cell_unit(ws["A5"].value, "A5", "angle", "'Cam angle [deg]'", path)
        hf = _cell_unit(ws["B5"].value, "B5", "length", "'Height [mm]'", path)
        angles: list[float] = []
        heights: list[float] = []
        ended_at: int | None = None
        for r, (a, hgt) in enumerate(ws.iter_rows(min_row=6, max_col=2, values_only=True), start=6):
            empty_a = a is None or (isinstance(a, str) and not a.strip())
            empty_h = hgt is None or (isinstance(hgt, str) and not hgt.strip())
            if empty_a and empty_h:
                if ended_at is None:
                    ended_at = r
                continue
            if ended_at is not None:
                cell = f"A{r}" if not empty_a else f"B{r}"
                raise InputError(f"data after the empty row {ended_at}", path=path, cell=cell)
            angles.append(_cell_number(a, f"A{r}", "cam angle", path) * af)
            heights.append(_cell_number(hgt, f"B{r}", "height", path) * hf)
        if len(angles) < 2:
            raise InputError("cam table has fewer than two rows", path=path, cell="A6")
        a_arr = np.array(angles)
        bad = np.nonzero(np.diff(a_arr) <= 0)[0]
        if len(bad):
            raise InputError(
                "cam angles not strictly increasing", path=path, cell=f"A{int(bad[0]) + 7}"
            )
    finally:
        wb.close()
    return Cam(
        name=p.name,
        cam_speed_rad_s=speed,
        gearing_factor=gearing,
        angle_rad=a_arr,
        height_m=np.array(heights),
        path=p,
    )


# --------------------------------------------------------------------------------------
# The lab folder
# --------------------------------------------------------------------------------------


def bundled_lab_path() -> Path:
    """Path of the lab campaign bundled with the package (``capper_tune/data/lab``)."""
    return Path(__file__).resolve().parent / "data" / "lab"


class Lab:
    """A loaded lab campaign folder.

    Attributes
    ----------
    root
        The folder.
    machine
        The data sheet.
    plan
        The test plan.
    reopen
        Sample -> opening torque [Nm] (empty when ``reopen.csv`` is absent).
    cams
        Cam sheets referenced by the plan, keyed by file name.
    tester
        Torque-tester curves keyed by sample id.
    """

    def __init__(
        self,
        root: Path,
        machine: Machine,
        plan: TestPlan,
        reopen: Mapping[str, float],
        cams: Mapping[str, Cam],
        tester: Mapping[str, TesterCurve],
    ) -> None:
        self.root: Path = root
        self.machine: Machine = machine
        self.plan: TestPlan = plan
        self.reopen: dict[str, float] = dict(reopen)
        self.cams: dict[str, Cam] = dict(cams)
        self.tester: dict[str, TesterCurve] = dict(tester)
        self._traces: dict[int, Trace] = {}
        self._lock = threading.Lock()
        #: results derived from the whole campaign, computed once (align.align_lab)
        self.derived: dict[str, Any] = {}

    def __repr__(self) -> str:
        return f"Lab(root={str(self.root)!r}, tests={len(self.plan)}, tester={sorted(self.tester)})"

    @property
    def tests(self) -> list[int]:
        """Test numbers of the plan, in file order."""
        return self.plan.tests

    def row(self, test: int) -> TestRow:
        """The plan row of ``test``."""
        return self.plan.row(test)

    def series(self, test: int) -> str:
        """The series name of ``test``."""
        return self.plan.row(test).series

    def cam(self, test: int) -> Cam:
        """The cam sheet used by ``test``."""
        return self.cams[self.plan.row(test).cam_sheet]

    def trace_path(self, test: int) -> Path:
        """Path of the trace of ``test`` (``runs/test_NN.csv``; need not exist)."""
        runs = self.root / "runs"
        for name in (f"test_{test:02d}.csv", f"test_{test}.csv"):
            if (runs / name).is_file():
                return runs / name
        return runs / f"test_{test:02d}.csv"

    def trace(self, test: int) -> Trace:
        """The trace of ``test``, loaded on first use and cached."""
        self.plan.row(test)  # InputError naming tests.csv when absent from the plan
        with self._lock:
            tr = self._traces.get(test)
            if tr is None:
                p = self.trace_path(test)
                if not p.is_file():
                    raise InputError(f"trace of test {test} not found", path=p)
                tr = load_trace(p, self.machine)
                self._traces[test] = tr
            return tr


def load_lab(path: PathLike | None = None) -> Lab:
    """Load a lab campaign folder (default: the bundled copy).

    Eagerly loads ``machine.toml``, ``tests.csv``, ``reopen.csv`` (optional), the cam
    sheets referenced by the plan and every ``torque_char/*.txt``; traces load lazily via
    :meth:`Lab.trace`.

    Raises
    ------
    InputError
        Not a lab folder (naming the missing file), or any defect of its files.
    """
    root = Path(path) if path is not None else bundled_lab_path()
    if not root.is_dir():
        raise InputError("lab folder not found (not a directory)", path=root)
    for name in ("machine.toml", "tests.csv"):
        if not (root / name).is_file():
            raise InputError(f"not a lab folder: {name} is missing", path=root / name)
    for name in ("cam", "runs", "torque_char"):
        if not (root / name).is_dir():
            raise InputError(f"not a lab folder: folder {name}/ is missing", path=root / name)
    machine = load_machine(root / "machine.toml")
    plan = load_test_plan(root / "tests.csv", cam_dir=root / "cam")
    reopen = load_reopen(root / "reopen.csv") if (root / "reopen.csv").exists() else {}
    cams = {
        name: load_cam(root / "cam" / name) for name in dict.fromkeys(r.cam_sheet for r in plan)
    }
    tester: dict[str, TesterCurve] = {}
    files = sorted((root / "torque_char").glob("*.txt"))
    if not files:
        raise InputError("no torque-tester files (*.txt)", path=root / "torque_char")
    for f in files:
        c = load_tester_curve(f)
        if c.sample in tester:
            raise InputError(f"duplicate tester sample {c.sample!r}", path=f, key="Sample")
        tester[c.sample] = c
    return Lab(root=root, machine=machine, plan=plan, reopen=reopen, cams=cams, tester=tester)
