"""Unit tables: the unit strings written in the lab files and their factors to SI.

Encoder counts convert through the data sheet (``Machine.drive.encoder_counts_per_rev``)
and, on the linear axis, the screw lead.
"""

from __future__ import annotations

import math
import re
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from capper_tune.io.machine import Machine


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
