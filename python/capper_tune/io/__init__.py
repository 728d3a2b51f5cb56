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

Modules, one per format: :mod:`.machine`, :mod:`.plan` (tests.csv, reopen.csv),
:mod:`.trace`, :mod:`.tester`, :mod:`.cam`; :mod:`.units` (unit strings to SI),
:mod:`._read` (safe text reading), :mod:`.onset` (thread-onset detection) and
:mod:`.campaign` (the folder as a whole: :class:`Lab`, :func:`load_lab`).
"""

from __future__ import annotations

from capper_tune.io.cam import Cam, load_cam
from capper_tune.io.campaign import Lab, bundled_lab_path, load_lab
from capper_tune.io.machine import (
    ContainerSheet,
    DriveSheet,
    Machine,
    MotorSheet,
    RotationalAxis,
    RotationalMechanics,
    VerticalAxis,
    VerticalMechanics,
    load_machine,
    machine_from_mapping,
)
from capper_tune.io.onset import detect_onset, noise_sigma
from capper_tune.io.plan import TestPlan, TestRow, load_reopen, load_test_plan
from capper_tune.io.tester import TesterCurve, load_tester_curve, parse_tester_curve
from capper_tune.io.trace import TRACE_CHANNELS, Trace, load_trace, parse_trace

__all__ = ["Cam", "ContainerSheet", "DriveSheet", "Lab", "Machine", "MotorSheet", "RotationalAxis", "RotationalMechanics", "TRACE_CHANNELS", "TestPlan", "TestRow", "TesterCurve", "Trace", "VerticalAxis", "VerticalMechanics", "bundled_lab_path", "detect_onset", "load_cam", "load_lab", "load_machine", "load_reopen", "load_test_plan", "load_tester_curve", "load_trace", "machine_from_mapping", "noise_sigma", "parse_tester_curve", "parse_trace"]
