"""A test ready to compare with the twin: :class:`Case` (trace, alignment, config and
measured comparison frame), its metrics, the fit loss, and batch evaluation.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import optuna
import pandas as pd

from capper_tune.errors import InputError
from capper_tune.identify.align import Alignment, align_series
from capper_tune.identify.metrics import (
    METRICS,
    Events,
    compare,
    measured_comparison,
    sim_comparison,
)
from capper_tune.io.campaign import Lab
from capper_tune.progress import progress_bar
from capper_tune.twin.config import Config, ModelSettings, config_for_test
from capper_tune.twin.sim import SimResult, simulate_batch

__all__ = ["Case", "evaluate", "fit_loss", "prepare_cases", "series_summary"]



#: loss scales: an error of this size counts 1
LOSS_SCALES = {"final_angle_error_deg": 2.0, "closure_time_error_ms": 5.0, "torque_angle_rms_Nm": 0.05}
_RPM = 60.0 / (2.0 * math.pi)
optuna.logging.set_verbosity(optuna.logging.WARNING)


@dataclass(frozen=True, eq=False)
class Case:
    """One lab test made ready for comparison."""

    test: int
    series: str
    alignment: Alignment
    measured: tuple[pd.DataFrame, Events]
    config: Config


def _alignment(lab: Lab, test: int) -> Alignment:
    """The alignment of ``test`` within its campaign (:func:`capper_tune.identify.align.align_lab`:
    it depends on the tests of its series only, so only those are aligned,
    :func:`~capper_tune.identify.align.align_series`); raises the InputError of a trace
    that cannot be aligned."""
    row = lab.plan.row(test)  # InputError naming tests.csv when absent from the plan
    al = align_series(lab, row.series)[test]
    if isinstance(al, InputError):
        raise al
    return al


def prepare_cases(lab: Lab, tests: Iterable[int] | None = None, model: ModelSettings | None = None, progress: bool = False,
                  left_out: dict[int, str] | None = None) -> list[Case]:
    """Align each test and build its config with its own detected engagement angle.

    A test whose trace cannot be aligned raises its InputError, unless ``left_out`` is
    given: the test is then left out and ``left_out[test]`` holds the reason (a valid trace
    of a misbehaving machine is not bad input, and one such test does not refuse the
    campaign).
    """
    out = []
    tests = list(tests if tests is not None else lab.plan.tests)
    for n in progress_bar(tests, desc="aligning tests", unit="test", enabled=progress, leave=False):
        row = lab.plan.row(n)
        try:
            tr = lab.trace(n)
            al = _alignment(lab, n)
        except InputError as e:
            if left_out is None:
                raise
            left_out[n] = str(e)
            continue
        cfg = config_for_test(lab, n, model=model).replace(engagement_angle_deg=math.degrees(al.engagement_angle_rad))
        out.append(Case(n, row.series, al, measured_comparison(tr, al), cfg))
    return out


def case_metrics(case: Case, res: SimResult) -> dict[str, float]:
    return compare(sim_comparison(res), case.measured)


def fit_loss(m: Mapping[str, float]) -> float:
    """Sum of squared normalised errors; a missing event (NaN) costs 1e4."""
    total = 0.0
    for k, s in LOSS_SCALES.items():
        v = m[k]
        total += 1e4 if not math.isfinite(v) else (v / s) ** 2
    return total


def evaluate(cases: Sequence[Case], changes: Mapping[str, Any], fidelity: str = "averaged", threads: int | None = None) -> list[dict[str, float]]:
    """Metrics of every case with ``changes`` applied (one batch in the core)."""
    cfgs = [c.config.replace(**changes) for c in cases]
    res = simulate_batch(cfgs, fidelity, threads=threads, return_exceptions=True)
    out = []
    for c, r in zip(cases, res, strict=True):
        if isinstance(r, Exception):
            out.append(dict.fromkeys(METRICS, float("nan")))
        else:
            out.append(case_metrics(c, r))
    return out


def series_summary(rows: Sequence[Mapping[str, Any]], key: str) -> dict[str, dict[str, float]]:
    """Mean absolute value of each metric per series (and 'all')."""
    out: dict[str, dict[str, float]] = {}
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r["series"], []).append(r)
    groups["all"] = list(rows)
    for s, rs in groups.items():
        out[s] = {m: float(np.nanmean([abs(r[key][m]) for r in rs])) for m in METRICS}
    return out
