"""The speed-sensor disturbance's sine (``capper_tune.twin.reference_sine``, the plain-Python
twin of ``rust/src/model/sine.rs``): libm's sine to 2 units in the last place of 1, odd,
and the core's bit for bit (through a disturbed run against the reference)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from capper_tune.twin.reference_sine import REDUCED_MAX, disturbance_sin


def test_it_is_libms_sine_to_two_ulp_of_one():
    rng = np.random.default_rng(7)
    xs = np.concatenate([rng.uniform(-s, s, 50_000) for s in (1.0, 10.0, 1e3, REDUCED_MAX)])
    d = np.array([disturbance_sin(float(x)) - math.sin(float(x)) for x in xs])
    worst = float(np.abs(d).max())
    assert worst <= 2 * np.finfo(float).eps, worst
    assert worst > 0.0, "not a sine of its own: nothing was bounded"
    for x in xs[:2000]:
        assert disturbance_sin(-float(x)) == -disturbance_sin(float(x))


@pytest.mark.parametrize("k", range(-8, 9))
def test_every_quadrant(k):
    for dx in (-0.7, -0.1, 0.0, 0.1, 0.7):
        x = k * math.pi / 2 + dx
        assert disturbance_sin(x) == pytest.approx(math.sin(x), abs=2 * np.finfo(float).eps)


def test_edges():
    assert math.isnan(disturbance_sin(math.nan))
    assert math.isnan(disturbance_sin(math.inf)) and math.isnan(disturbance_sin(-math.inf))
    assert disturbance_sin(2.5e5) == math.sin(2.5e5), "beyond the reduction: libm's"
    assert math.copysign(1.0, disturbance_sin(-0.0)) == -1.0 and disturbance_sin(0.0) == 0.0
    assert disturbance_sin(1e-300) == 1e-300
