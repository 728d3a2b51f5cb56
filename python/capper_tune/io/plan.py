"""``tests.csv`` (the test plan, one :class:`TestRow` per test) and ``reopen.csv``
(the opening torque of each cap sample).
"""

from __future__ import annotations

import csv
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capper_tune.errors import InputError
from capper_tune.io._read import (
    PathLike,
    _check_columns,
    _decode_utf8,
    _physical_lines,
    _read_bytes,
    _read_table,
)
from capper_tune.io.machine import _check_value, _spec, _validate_fields
from capper_tune.io.units import _DEG, _RPM

__all__ = ["TestPlan", "TestRow", "load_reopen", "load_test_plan"]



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


