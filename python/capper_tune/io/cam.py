"""``cam/*.xlsx``: cam profile sheets (openpyxl) -> :class:`Cam`, the table of head
height against cam angle plus the sheet's cam speed and gearing factor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capper_tune.errors import InputError
from capper_tune.io._read import PathLike
from capper_tune.io.machine import _check_value
from capper_tune.io.units import _split_name_unit, _unit_factor

__all__ = ["Cam", "load_cam"]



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

    p = Path(path)
    if not p.is_file():
        raise InputError("cam sheet not found", path=path)
    try:
        wb = openpyxl.load_workbook(p, read_only=False, data_only=True)
    except Exception as e:  # BadZipFile, InvalidFileException, and from a damaged zip member
        # the XML, zlib, index and key errors openpyxl lets through (found by fuzzing)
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
