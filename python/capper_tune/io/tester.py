"""``torque_char/*.txt``: torque-tester exports (latin-1, decimal commas) ->
:class:`TesterCurve`, with its thread onset found by :func:`capper_tune.io.onset.detect_onset`.
"""

from __future__ import annotations

import csv
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capper_tune.errors import InputError
from capper_tune.io._read import (
    PathLike,
    _numeric_column,
    _physical_lines,
    _read_bytes,
    _read_table,
    _reject_control_chars,
)
from capper_tune.io.onset import detect_onset
from capper_tune.io.units import _QTY_RE, _unit_factor

__all__ = ["TesterCurve", "load_tester_curve", "parse_tester_curve"]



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
        Thread-engagement angle found by :func:`capper_tune.io.onset.detect_onset`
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
