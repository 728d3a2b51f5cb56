"""``runs/test_NN.csv``: one drive trace at 1 kHz, its channels converted to SI
(:class:`Trace`, :data:`TRACE_CHANNELS`).
"""

from __future__ import annotations

import csv
import difflib
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from capper_tune.errors import InputError
from capper_tune.io._read import (
    PathLike,
    _decode_utf8,
    _numeric_column,
    _physical_lines,
    _read_bytes,
    _read_table,
    _reject_control_chars,
)
from capper_tune.io.machine import Machine
from capper_tune.io.plan import _INT_RE
from capper_tune.io.units import _split_name_unit, _unit_factor

__all__ = ["TRACE_CHANNELS", "Trace", "load_trace", "parse_trace"]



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
