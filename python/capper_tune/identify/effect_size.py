"""The size of an effect: one figure that compares a planted torque form with a fitted
library effect, whatever their laws (issue 13, item 7).

**The figure.** An effect's size on a campaign is the mean extra spindle torque [Nm] it
makes over the engaged part of each test (from the thread engagement to the stop), averaged
over the tests; beside it the RMS (the root of the mean square over the same window, averaged
over the tests as a mean square). The torque is the effect's law evaluated on a run's output
channels, row by row (the rows are equally spaced, so a row mean is a time mean):

- ``omega``: ``head_speed_rad_s``; ``theta_wrap``: ``wrap_angle_rad``; ``f_axial``:
  ``axial_force_N`` (the force the run itself computed);
- ``theta_eng`` and the rotation start from the run's parameters (``Config.to_core``);
- contact from the first row whose wrap angle leaves 0 (less one row), engaged where the wrap
  angle has reached ``theta_eng`` after contact, rotating from the rotation start;
- the stop as the core defines it (``rust/src/model/output.rs``, ``summarise``): the first
  time after contact the wrap angle reaches its final value less 0.5 deg, if the head is
  held at the end (it moved less than 0.1 deg over the last 20 ms); the end of the run if not.

A *law* is a callable ``law(omega, theta_wrap, theta_eng, f_axial, contact, engaged,
rotating) -> Nm``, the signature of :func:`capper_tune.twin.reference.simulate_reference`'s
``extra_torque`` hook. A library effect's law (:func:`library_law`) is
:func:`capper_tune.twin.reference._spindle_effects` with only that effect's parameters set,
so every law has one implementation; a foreign form's law is its own callable
(:mod:`capper_tune.twin.synthetic.foreign`).

Which runs to evaluate on: the planted form on the true machine's runs (the generator does
it on its noiseless reference runs and writes the figure to ``truth.json``), the fitted
effect on the fitted twin's runs of the same tests (:func:`twin_runs`), each effect on the
machine it belongs to.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["Law", "effect_size", "engaged_window", "law_torque", "library_law", "twin_runs"]

#: law(omega, theta_wrap, theta_eng, f_axial, contact, engaged, rotating) -> Nm
Law = Callable[[float, float, float, float, bool, bool, bool], float]

_STOP_BELOW_FINAL_RAD = math.radians(0.5)
_HELD_RAD = math.radians(0.1)
_HELD_OVER_S = 0.02


def _col(name: str) -> int:
    from capper_tune.twin.reference import OUTPUT_NAMES

    return OUTPUT_NAMES.index(name)


def _params(run: Mapping[str, Any]) -> Mapping[str, Any]:
    return run["params"] if "params" in run else run


def engaged_window(data: np.ndarray, run: Mapping[str, Any]) -> tuple[np.ndarray, dict[str, float]]:
    """Rows from the thread engagement to the stop (a boolean mask over ``data``), and the
    window's times ``t_contact_s``, ``t_engaged_s``, ``t_stop_s`` (NaN where absent).

    ``data``: the run's output rows (SI, columns ``OUTPUT_NAMES``); ``run``: its core run
    dict (or only its ``params``).
    """
    p = _params(run)
    t = data[:, _col("time_s")]
    wrap = data[:, _col("wrap_angle_rad")]
    n = len(t)
    moved = np.nonzero(wrap != 0.0)[0]
    nan = float("nan")
    if len(moved) == 0:
        return np.zeros(n, bool), {"t_contact_s": nan, "t_engaged_s": nan, "t_stop_s": nan}
    i_contact = max(int(moved[0]) - 1, 0)
    contact = np.arange(n) >= i_contact
    engaged = contact & (wrap >= float(p.get("theta_eng", 0.0)))
    if not engaged.any():
        return engaged, {"t_contact_s": float(t[i_contact]), "t_engaged_s": nan, "t_stop_s": nan}
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    tail = min(max(round(_HELD_OVER_S / dt), 1), n - 1)
    final = float(wrap[-1])
    held = abs(final - float(wrap[n - 1 - tail])) < _HELD_RAD
    i_stop = n - 1
    if held:
        thr = final - _STOP_BELOW_FINAL_RAD
        hit = np.nonzero(contact & (wrap >= thr))[0]
        if len(hit):
            i_stop = int(hit[0])
    window = engaged & (np.arange(n) <= i_stop)
    i_eng = int(np.argmax(engaged))
    return window, {"t_contact_s": float(t[i_contact]), "t_engaged_s": float(t[i_eng]), "t_stop_s": float(t[i_stop])}


def law_torque(data: np.ndarray, run: Mapping[str, Any], law: Law, rows: np.ndarray | None = None) -> np.ndarray:
    """The law's torque [Nm] on the rows ``rows`` (a mask or indices; default all) of a run,
    from its output channels (see the module docstring)."""
    p = _params(run)
    idx = np.arange(len(data)) if rows is None else (np.nonzero(rows)[0] if rows.dtype == bool else rows)
    t = data[idx, _col("time_s")]
    om = data[idx, _col("head_speed_rad_s")]
    wrap = data[idx, _col("wrap_angle_rad")]
    fax = data[idx, _col("axial_force_N")]
    full_wrap = data[:, _col("wrap_angle_rad")]
    moved = np.nonzero(full_wrap != 0.0)[0]
    i_contact = max(int(moved[0]) - 1, 0) if len(moved) else len(data)
    th_eng = float(p.get("theta_eng", 0.0))
    t_rot = float(p.get("t_rot_start", 0.0))
    out = np.empty(len(idx))
    for j, i in enumerate(idx):
        contact = bool(i >= i_contact)
        engaged = contact and bool(wrap[j] >= th_eng)
        out[j] = float(law(float(om[j]), float(wrap[j]), th_eng, float(fax[j]), contact, engaged, bool(t[j] >= t_rot)))
    return out


def effect_size(runs: Sequence[tuple[np.ndarray, Mapping[str, Any]]], law: Law) -> dict[str, Any]:
    """The size of ``law`` over a campaign's runs, ``[(data, run), ...]``.

    Returns ``mean_Nm`` (the mean over the tests of each test's mean torque over its engaged
    window), ``rms_Nm`` (the root of the mean over the tests of each window's mean square)
    and ``tests``: per run ``mean_Nm``, ``rms_Nm``, ``rows`` and the window's times. A run
    without an engaged window is listed with NaN figures and left out of the campaign's.
    """
    per = []
    for data, run in runs:
        win, times = engaged_window(np.asarray(data, dtype=np.float64), run)
        if not win.any():
            per.append({"mean_Nm": float("nan"), "rms_Nm": float("nan"), "rows": 0, **times})
            continue
        tau = law_torque(np.asarray(data, dtype=np.float64), run, law, win)
        per.append({"mean_Nm": float(np.mean(tau)), "rms_Nm": float(np.sqrt(np.mean(tau * tau))), "rows": int(len(tau)), **times})
    ok = [r for r in per if r["rows"] > 0]
    mean = float(np.mean([r["mean_Nm"] for r in ok])) if ok else float("nan")
    rms = float(np.sqrt(np.mean([r["rms_Nm"] ** 2 for r in ok]))) if ok else float("nan")
    return {"mean_Nm": mean, "rms_Nm": rms, "tests": per}


def library_law(name: str, params: Mapping[str, float]) -> Law:
    """The law of the library effect ``name`` at ``params`` (names as in its spec): the
    reference model's spindle torque with only that effect's core parameters set.

    An effect that requires another (``top_load_friction`` needs ``axial_load``) reads that
    one's output off the run (the axial force channel) and is given alone.
    The data-driven term is not a law of the run's channels alone (it reads f(theta) and the
    compression) and is refused; an effect that adds no spindle torque (a latency, a scale)
    has the law 0.
    """
    from capper_tune.errors import InputError
    from capper_tune.twin.effects import EFFECTS, effect_core_params, validate_effects
    from capper_tune.twin.reference import _DEFAULTS, _spindle_effects

    if name == "data_driven_term":
        raise InputError("the data-driven term has no size law of the run's channels", key=name)
    needs = tuple(getattr(EFFECTS[name], "requires", ())) if name in EFFECTS else ()
    # its requires without parameters: the law reads their output (the axial force) off the run
    clean = validate_effects({**{r: {} for r in needs}, name: dict(params)})
    core, _ = effect_core_params({name: clean[name]})
    p = {**_DEFAULTS, **core}
    dd = [0.0] * 10

    def law(omega: float, theta_wrap: float, theta_eng: float, f_axial: float,
            contact: bool, engaged: bool, rotating: bool) -> float:  # fmt: skip
        q = p if p.get("theta_eng") == theta_eng else {**p, "theta_eng": theta_eng}
        return _spindle_effects(q, dd, omega, theta_wrap, 0.0, 0.0, contact, engaged, rotating, f_axial)

    law.__name__ = f"library_law[{name}]"
    return law


def twin_runs(lab: Any, report: Mapping[str, Any], *, fidelity: str = "averaged", out_dt_s: float | None = None) -> list[tuple[np.ndarray, dict[str, Any]]]:
    """The fitted twin's run of every fitted test of a campaign report: each test's config
    (its alignment's engagement angle, the report's measured settings), the final model's
    base parameters and effects, and the test's own alpha; ``[(data, run), ...]`` for
    :func:`effect_size`.

    The report is one of ``run_campaign`` / ``run_campaign_diagnose``: it needs
    ``final_model`` (``base``, ``effects``, ``samples``), and reads ``tests_fitted`` (or the
    tests of ``tests``) and ``measured_settings`` where present.
    """
    from capper_tune.identify.cases import prepare_cases
    from capper_tune.twin.sim import simulate_batch

    fm = report["final_model"]
    tests = [int(t) for t in report.get("tests_fitted") or [r["test"] for r in report["tests"]]]
    cases = prepare_cases(lab, tests)
    settings = dict(report.get("measured_settings") or {})
    if out_dt_s is not None:
        settings["out_dt_s"] = float(out_dt_s)
    cfgs = []
    for c in cases:
        cfg = c.config.replace(**settings, **dict(fm.get("base") or {}), alpha=float(fm["samples"][str(c.test)]["alpha"]))
        for name, params in (fm.get("effects") or {}).items():
            cfg = cfg.with_effect(name, **params)
        cfgs.append(cfg)
    res = simulate_batch(cfgs, fidelity)
    return [(r.data, c.to_core(fidelity)) for r, c in zip(res, cfgs, strict=True)]  # type: ignore[union-attr]
