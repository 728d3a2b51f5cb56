"""The sine of the speed-sensor disturbance in plain Python, in the operations of the
core's ``rust/src/model/sine.rs``: so the reference agrees with a disturbed run bit for
bit. It is libm's sine to 2 units in the last place of 1 (``tests/test_sine.py``).

sin x: q = round(|x| 2/pi) (by the 1.5 2^52 shift), r = |x| - q pi/2 in three parts
(Cody-Waite, 33 + 33 + 53 bits), then the Cephes minimax polynomial of sin r or cos r
(q odd), with the sign of x and of (-1)^floor(q/2). Beyond |x| = 1e5, libm's sine.
"""

from __future__ import annotations

import math
import struct

__all__ = ["REDUCED_MAX", "disturbance_sin"]

#: the largest |x| [rad] the polynomial takes (the core's ``REDUCED_MAX``)
REDUCED_MAX = 1.0e5
_P1 = 1.5707963267341256
_P2 = 6.077100506303966e-11
_P3 = 2.0222662487959506e-21
_FRAC_2_PI = 0.6366197723675814
_SHIFT = 6755399441055744.0
_S = (1.5896230157654656e-10, -2.5050747762857807e-8, 2.7557313621385722e-6, -1.984126982958954e-4, 8.333333333322118e-3, -1.666666666666663e-1)
_C = (-1.1358536521387682e-11, 2.087570084197473e-9, -2.755731417929674e-7, 2.4801587288851704e-5, -1.3888888888873056e-3, 4.1666666666666595e-2)


def _bits(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0]


def _horner(c: tuple[float, ...], z: float) -> float:
    acc = c[0]
    for ck in c[1:]:
        acc = acc * z + ck
    return acc


def disturbance_sin(x: float) -> float:
    """sin(x) [-] of x [rad], as the core takes it for the speed-sensor disturbance."""
    if not abs(x) <= REDUCED_MAX and not math.isnan(x):
        return math.nan if math.isinf(x) else math.sin(x)  # libm's NaN for an infinity, as in the core
    xa = abs(x)
    t = xa * _FRAC_2_PI + _SHIFT
    q = t - _SHIFT
    quadrant = _bits(t)
    r = ((xa - q * _P1) - q * _P2) - q * _P3
    z = r * r
    v = (1.0 - 0.5 * z) + z * z * _horner(_C, z) if quadrant & 1 else r + r * z * _horner(_S, z)
    flip = ((quadrant >> 1) ^ (_bits(x) >> 63)) & 1
    return -v if flip else v
