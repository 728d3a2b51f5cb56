""":func:`generate_campaign`: a whole synthetic lab folder and its ``truth.json``
(see :mod:`capper_tune.twin.synthetic` for how it is made).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from capper_tune.errors import InputError
from capper_tune.twin.synthetic._format import (
    FINE_DT_S,
    SAMPLE_PERIOD_S,
    TRACE_HEADER,
    _format_trace,
    _plan_text,
    _tester_curve,
    _tester_text,
    _trace_columns,
)

__all__ = ["COUNTER_RANGE_DEG", "ENGAGEMENT_RANGE_DEG", "LOT_SPREAD", "NOISE", "SWITCH_OFF_DELAY_S", "TRIGGER_RANGE_S", "TRUE_MODEL_SETTINGS", "generate_campaign"]



#: lognormal sd of the per-sample torque-load factor (tester and capping samples alike)
LOT_SPREAD = 0.03
#: engagement angle of the thread after contact, uniform [deg]
ENGAGEMENT_RANGE_DEG = (20.0, 90.0)
#: cam angle 0 falls this long after the first trace sample, uniform [s]
TRIGGER_RANGE_S = (0.05, 0.2)
#: angle-counter offset, uniform [deg]
COUNTER_RANGE_DEG = (0.0, 10000.0)
#: the trace lasts one cam cycle plus this [s]
TRACE_EXTRA_S = 0.2
#: the drive switches off once the head has been held this long [s] (real lab: ~0.115 s)
SWITCH_OFF_DELAY_S = 0.115
#: model settings of the synthetic machine (the model's own knobs, measured on the real lab)
TRUE_MODEL_SETTINGS: dict[str, float] = {
    "rot_ref_ramp_rpm_per_s": 3000.0 * 60.0 / (2.0 * math.pi),
    "speed_dist_amp_rpm": 2.3,
    "speed_dist_per_rev": 2.0,
    "speed_dist_phase_rad": 0.0,
}
#: (cam sheet, closure speed [rpm]) per series
SERIES = {"low": ("cam_low.xlsx", 60.0), "high": ("cam_high.xlsx", 90.0)}
ROTATION_START_CAM_DEG = 45.0
TESTER_ONSET_RANGE_DEG = (10.0, 90.0)
TESTER_SAMPLES = ("A", "B", "C", "D", "E")
#: opening torque / closure torque, and its lognormal spread
REOPEN_RATIO = 0.8
REOPEN_SPREAD = 0.07

#: noise sigma per channel, in the file's unit (see TRACE_HEADER)
NOISE: dict[str, float] = {name: s for name, _, s in TRACE_HEADER}

_TRUTH = "truth.json"


# --------------------------------------------------------------------------------------
# the campaign
# --------------------------------------------------------------------------------------


def _check_out_dir(out: Path, template: Path) -> None:
    ro, rt = out.resolve(), template.resolve()
    if ro == rt or rt in ro.parents or ro in rt.parents:
        raise InputError("refusing to write into (or around) the template lab folder", path=out)
    if out.exists():
        if not out.is_dir():
            raise InputError("exists and is not a directory", path=out)
        if any(out.iterdir()) and not (out / _TRUTH).is_file():
            raise InputError(
                f"not empty and not a synthetic campaign (no {_TRUTH}); refusing to overwrite",
                path=out,
            )


def _effect_config(
    effect: str | None, effect_params: Mapping[str, float] | None
) -> tuple[str | None, dict[str, float]]:
    from capper_tune.twin.effects import EFFECTS, validate_effects

    params = {k: float(v) for k, v in (effect_params or {}).items()}
    if effect is None:
        if params:
            raise InputError("effect parameters given without an effect", key="effect_params")
        return None, {}
    if effect not in EFFECTS:
        raise InputError(f"unknown effect; known: {', '.join(EFFECTS)}", key="effect")
    # names and values; an effect's requires may come with ``also`` (checked together)
    validate_effects({effect: params, **{r: {} for r in EFFECTS[effect].requires}})
    return effect, params


def generate_campaign(
    out_dir: str | Path,
    *,
    effect: str | None = None,
    effect_params: Mapping[str, float] | None = None,
    also: Mapping[str, Mapping[str, float]] | None = None,
    alpha_nominal: float = 1.15,
    slowing_torque_Nm: float = 0.6,
    true_slowing_torque_Nm: float | None = None,
    seed: int = 0,
    n_low: int = 10,
    n_high: int = 10,
    fidelity: str = "averaged",
    template: str | Path | None = None,
    model_overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write a synthetic lab campaign to ``out_dir`` and return its ground truth.

    Parameters
    ----------
    out_dir
        Target folder (created; an existing one must be empty or a previous synthetic
        campaign, i.e. hold a ``truth.json``).
    effect, effect_params
        An effect of :data:`capper_tune.twin.effects.EFFECTS` planted in every run, with its
        parameters (names as in the effect's spec), or None for the null case.
    also
        Further effects planted in every run, ``{name: {param: value}}`` (a campaign
        with more than one missing effect).
    alpha_nominal
        The lot's torque-load rate on the machine; each capping sample gets
        ``alpha_nominal`` x its own lot factor.
    slowing_torque_Nm
        The slowing torque as set on the machine (written to ``tests.csv``).
    true_slowing_torque_Nm
        The slowing torque the simulated machine actually applies (default: the set value).
    seed
        Seed of the ``numpy.random.Generator``; the same seed gives identical files.
    n_low, n_high
        Number of tests of each series (tests are numbered low first).
    fidelity
        ``"averaged"`` or ``"switching"``.
    template
        Lab folder to copy the data sheet and cam sheets from and to take f from
        (default: the bundled lab).
    model_overrides
        Extra true model settings (:class:`capper_tune.twin.config.ModelSettings` fields)
        merged over :data:`TRUE_MODEL_SETTINGS`, e.g. ``{"speed_dist_phase_rad": 2.2}``.

    Returns
    -------
    dict
        The ground truth (as in ``truth.json``): ``seed``, ``effect``, ``effect_params``,
        ``alpha_nominal``, ``slowing_torque_set_Nm``, ``slowing_torque_true_Nm``,
        ``model_settings``, ``fidelity``, ``lot_spread``, ``tester`` (per sample: lot factor,
        onset), ``characteristic`` (the f the runs were simulated with), ``noise`` and
        ``tests``: per test (keys are test numbers as strings) ``series``, ``sample``,
        ``alpha``, ``lot_factor``, ``engagement_angle_deg``, ``t_cam0_s`` (trace time of cam
        angle 0), ``counter_offset_deg`` (counter minus head angle),
        ``angle_offset_deg`` (counter at contact), ``t_contact_s``, ``t_slowing_s``,
        ``t_stop_s`` (trace time), ``final_wrap_angle_deg``, ``closure_time_ms``,
        ``closure_torque_Nm`` (noiseless simulation), ``t_switch_off_s``,
        ``t_drive_disabled_s``.
    """
    from capper_tune.twin.config import FIDELITIES, ModelSettings
    from capper_tune.twin.effects import validate_effects
    from capper_tune.twin.sim import simulate_batch

    if fidelity not in FIDELITIES:
        raise InputError(f"must be one of {FIDELITIES}, got {fidelity!r}", key="fidelity")
    if n_low < 0 or n_high < 0 or n_low + n_high < 1:
        raise InputError("need at least one test (n_low, n_high >= 0)", key="n_low")
    if n_low + n_high > 99:
        raise InputError("at most 99 tests (runs/test_NN.csv)", key="n_high")
    if not (alpha_nominal > 0 and math.isfinite(alpha_nominal)):
        raise InputError("must be a positive number", key="alpha_nominal")
    t_slow_true = slowing_torque_Nm if true_slowing_torque_Nm is None else true_slowing_torque_Nm
    for key, v in (
        ("slowing_torque_Nm", slowing_torque_Nm),
        ("true_slowing_torque_Nm", t_slow_true),
    ):
        if not (v > 0 and math.isfinite(v)):
            raise InputError("must be a positive number", key=key)
    eff_name, eff_params = _effect_config(effect, effect_params)
    also_cfg = dict(_effect_config(n, p) for n, p in (also or {}).items())
    if eff_name is not None and eff_name in also_cfg:
        raise InputError("the same effect given twice", key=f"also.{eff_name}")
    planted = {**({eff_name: eff_params} if eff_name is not None else {}), **also_cfg}
    validate_effects(planted)  # together: the requires of each (top_load_friction: axial_load)
    known = {f.name for f in dataclasses.fields(ModelSettings)} - {
        "fidelity",
        "out_dt_s",
        "t_end_s",
    }
    for k in model_overrides or {}:
        if k not in known:
            raise InputError("unknown model setting", key=f"model_overrides.{k}")
    settings = {**TRUE_MODEL_SETTINGS, **dict(model_overrides or {})}
    model = ModelSettings(**{**settings, "fidelity": fidelity, "out_dt_s": FINE_DT_S})
    step = model.dt_switching_s if fidelity == "switching" else model.dt_averaged_s
    if abs(FINE_DT_S / step - round(FINE_DT_S / step)) > 1e-9:
        raise InputError(f"the solver step must divide {FINE_DT_S:g} s", key="dt")

    plan = _prepare(
        out_dir, template=template, model=model, settings=settings,
        slowing_torque_Nm=slowing_torque_Nm, seed=seed, n_low=n_low, n_high=n_high,
    )  # fmt: skip
    alphas = [float(alpha_nominal * x) for x in plan.lot]

    def configure(cfg: Any) -> Any:
        if planted:  # merged with the template's effects, switched on together
            eff = {k: dict(v) for k, v in cfg.effects.items()}
            for name, params in planted.items():
                eff.setdefault(name, {}).update(params)
            cfg = cfg.replace(effects=eff)
        return cfg

    cfgs, n_samples = _run_configs(plan, alphas, t_slow_true, configure)
    tests = _write_runs(plan, cfgs, n_samples, alphas, lambda cs: simulate_batch(cs, fidelity))

    truth: dict[str, Any] = {
        "generator": "capper_tune.twin.synthetic",
        "complete": True,
        "seed": int(seed),
        "template": str(plan.tpl.resolve()),
        "effect": eff_name,
        "effect_params": eff_params,
        "also": also_cfg,
        "alpha_nominal": float(alpha_nominal),
        "alpha_note": "alpha relative to this campaign's own characteristic f "
        "(fitted to its tester files), the one config_for_test uses",
        "slowing_torque_set_Nm": float(slowing_torque_Nm),
        "slowing_torque_true_Nm": float(t_slow_true),
        "fidelity": fidelity,
        "model_settings": {k: float(v) for k, v in settings.items()},
        "lot_spread": LOT_SPREAD,
        **_truth_common(plan),
        "tests": tests,
    }
    (plan.out / _TRUTH).write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    (plan.out / "README.md").write_text(_readme(truth), encoding="utf-8")
    return truth


# --------------------------------------------------------------------------------------
# the steps of a campaign, shared with the foreign-form generator (twin/synthetic/foreign.py)
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Plan:
    """A campaign folder before its runs: the copied files, the tester exports and the
    test plan are written; the random draws are made (in the fixed order)."""

    out: Path
    tpl: Path
    lab: Any  # the folder loaded back: its own characteristic f
    machine: Any
    ch0: Any  # the template's characteristic
    ch: Any  # the campaign's own characteristic (fitted to its tester files)
    model: Any
    settings: dict[str, float]
    rows: list[dict[str, Any]]
    rng: np.random.Generator
    tester_scale: np.ndarray
    tester_onset: np.ndarray
    lot: np.ndarray
    eng: np.ndarray
    m_trig: np.ndarray
    counter: np.ndarray
    reopen_f: np.ndarray


def _prepare(
    out_dir: str | Path,
    *,
    template: str | Path | None,
    model: Any,
    settings: Mapping[str, float],
    slowing_torque_Nm: float,
    seed: int,
    n_low: int,
    n_high: int,
    sample_spread: float = LOT_SPREAD,
) -> _Plan:
    """Write the files that do not depend on the runs and make the random draws.

    ``sample_spread`` is the lognormal sd of the capping samples' lot factors (the tester
    samples keep :data:`LOT_SPREAD`); the default draws exactly what it always did.
    """
    from capper_tune.io.cam import load_cam
    from capper_tune.io.campaign import bundled_lab_path, load_lab
    from capper_tune.twin.config import characteristic_for_lab

    tpl = Path(template) if template is not None else bundled_lab_path()
    out = Path(out_dir)
    _check_out_dir(out, tpl)
    tlab = load_lab(tpl)
    ch0 = characteristic_for_lab(tlab)
    machine = tlab.machine
    rng = np.random.default_rng(seed)

    # --- copied files (truth.json first marks the folder as a synthetic campaign) ---
    for sub in ("cam", "runs", "torque_char"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    (out / _TRUTH).write_text(json.dumps({"generator": "capper_tune.twin.synthetic", "complete": False}))
    for old in (out / "runs").glob("test_*.csv"):
        old.unlink()
    shutil.copyfile(tpl / "machine.toml", out / "machine.toml")
    sheets = {}
    for series, (sheet, _) in SERIES.items():
        src = tpl / "cam" / sheet
        if not src.is_file():
            raise InputError(f"template has no cam sheet {sheet}", path=src)
        shutil.copyfile(src, out / "cam" / sheet)
        sheets[series] = load_cam(out / "cam" / sheet)

    # --- random draws, in a fixed order ---
    n_tests = n_low + n_high
    tester_scale = np.exp(rng.normal(0.0, LOT_SPREAD, len(TESTER_SAMPLES)))
    tester_onset = rng.uniform(*TESTER_ONSET_RANGE_DEG, len(TESTER_SAMPLES))
    lot = np.exp(rng.normal(0.0, sample_spread, n_tests))
    eng = rng.uniform(*ENGAGEMENT_RANGE_DEG, n_tests)
    trig_lo, trig_hi = (round(x / FINE_DT_S) for x in TRIGGER_RANGE_S)
    m_trig = rng.integers(trig_lo, trig_hi + 1, n_tests)
    counter = rng.uniform(*COUNTER_RANGE_DEG, n_tests)
    reopen_f = np.exp(rng.normal(0.0, REOPEN_SPREAD, n_tests))

    # --- tester exports ---
    for s, a, o in zip(TESTER_SAMPLES, tester_scale, tester_onset, strict=True):
        ang, tq = _tester_curve(ch0, float(a), float(o), rng)
        text = _tester_text(s, machine.container.neck_finish, ang, tq)
        (out / "torque_char" / f"sample_{s}.txt").write_bytes(text.encode("latin-1"))
    for old in (out / "torque_char").glob("*.txt"):
        if old.stem.removeprefix("sample_") not in TESTER_SAMPLES:
            old.unlink()

    # --- test plan ---
    rows = []
    for i in range(n_tests):
        series = "low" if i < n_low else "high"
        cam = sheets[series]
        rows.append({
            "test": i + 1,
            "series": series,
            "sample": f"P{i + 1:02d}",
            "cam_sheet": SERIES[series][0],
            "cam_speed_deg_s": math.degrees(cam.cam_speed_rad_s),
            "gearing_factor": float(cam.gearing_factor),
            "closure_speed_rpm": SERIES[series][1],
            "slowing_torque_Nm": float(slowing_torque_Nm),
            "rotation_start_cam_deg": ROTATION_START_CAM_DEG,
            "current_limit_rot_A": float(machine.rotational.mechanics.current_limit_A),
        })  # fmt: skip
    (out / "tests.csv").write_text(_plan_text(rows), encoding="utf-8", newline="")
    (out / "reopen.csv").unlink(missing_ok=True)

    # --- the runs are simulated with the campaign's own characteristic ---
    lab = load_lab(out)
    ch = characteristic_for_lab(lab)
    return _Plan(out, tpl, lab, machine, ch0, ch, model, dict(settings), rows, rng,
                 tester_scale, tester_onset, lot, eng, m_trig, counter, reopen_f)  # fmt: skip


def _run_configs(
    plan: _Plan, alphas: Sequence[float], t_slow_true: float, configure: Callable[[Any], Any]
) -> tuple[list[Any], list[int]]:
    """Each test's config (its own alpha, engagement angle, the true slowing torque, the
    stall timer, the trace's length), passed through ``configure`` (the planted effects);
    and each trace's number of samples."""
    cfgs = []
    n_samples = []
    for i, r in enumerate(plan.rows):
        cfg, n = _test_config(plan.lab, r["test"], plan.model, alphas[i], float(plan.eng[i]), t_slow_true)
        n_samples.append(n)
        cfgs.append(configure(cfg))
    return cfgs, n_samples


def _test_config(lab: Any, test: int, model: Any, alpha: float, engagement_deg: float, t_slow_true: float) -> tuple[Any, int]:
    """The true config of one test (before its planted effects) and its trace's samples."""
    from capper_tune.twin.config import config_for_test

    cfg = config_for_test(lab, test, model=model)
    n = round((cfg.recipe.cycle_s + TRACE_EXTRA_S) / SAMPLE_PERIOD_S)
    cfg = cfg.replace(
        alpha=float(alpha),
        engagement_angle_deg=float(engagement_deg),
        slowing_torque_Nm=float(t_slow_true),
        stall_release_s=SWITCH_OFF_DELAY_S,
        t_end_s=n * SAMPLE_PERIOD_S + 2 * FINE_DT_S,
    )
    return cfg, n


def _write_runs(
    plan: _Plan,
    cfgs: Sequence[Any],
    n_samples: Sequence[int],
    alphas: Sequence[float],
    simulate: Callable[[Sequence[Any]], Sequence[Any]],
) -> dict[str, dict[str, Any]]:
    """Simulate the tests (``simulate(configs)`` -> results with ``.data``, the fine output
    rows, and ``.summary``, the core's summary keys) and write the traces and
    ``reopen.csv``; returns the per-test truth."""
    tests: dict[str, dict[str, Any]] = {}
    reopen_lines = ["sample,opening_torque_Nm"]
    for k0 in range(0, len(cfgs), 4):  # small batches keep the fine outputs' memory low
        results = simulate(cfgs[k0 : k0 + 4])
        for k, res in enumerate(results, start=k0):
            r, cfg = plan.rows[k], cfgs[k]
            summ = res.summary
            if not summ["stalled"]:
                raise InputError(
                    f"test {r['test']}: the simulated head never stops (effect too strong?)",
                    key="effect_params",
                )
            cols, ev = _trace_columns(
                res,
                cfg,
                plan.machine,
                m_trigger=int(plan.m_trig[k]),
                n_samples=n_samples[k],
                counter_offset_rad=math.radians(float(plan.counter[k])),
                rng=plan.rng,
            )
            (plan.out / "runs" / f"test_{r['test']:02d}.csv").write_text(
                _format_trace(r["test"], cols), encoding="utf-8", newline=""
            )
            tests[str(r["test"])] = {
                "series": r["series"],
                "sample": r["sample"],
                "alpha": float(alphas[k]),
                "lot_factor": float(plan.lot[k]),
                "engagement_angle_deg": float(plan.eng[k]),
                "counter_offset_deg": float(plan.counter[k]),
                **ev,
                "final_wrap_angle_deg": float(summ["final_wrap_angle_deg"]),
                "closure_time_ms": float(summ["closure_time_ms"]),
                "closure_torque_Nm": float(summ["closure_torque_Nm"]),
            }
            opening = float(summ["closure_torque_Nm"]) * REOPEN_RATIO * float(plan.reopen_f[k])
            reopen_lines.append(f"{r['sample']},{opening:.2f}")
    (plan.out / "reopen.csv").write_text("\n".join(reopen_lines) + "\n", encoding="utf-8", newline="")
    return tests


def _truth_common(plan: _Plan) -> dict[str, Any]:
    """The truth fields every generator writes alike (tester, characteristic, noise,
    drive switch-off)."""
    return {
        "tester": {
            s: {"lot_factor": float(a), "onset_deg": float(o)}
            for s, a, o in zip(TESTER_SAMPLES, plan.tester_scale, plan.tester_onset, strict=True)
        },
        "characteristic": {
            "coeffs": list(plan.ch.coeffs),
            "theta_max_rad": plan.ch.theta_max_rad,
            "template_coeffs": list(plan.ch0.coeffs),
            "template_theta_max_rad": plan.ch0.theta_max_rad,
        },
        "noise": dict(NOISE),
        "drive_switch_off": {
            "held_for_s": SWITCH_OFF_DELAY_S,
            "note": "a stall timer: once the head has been held this long the drive switches "
            "the spindle off (the model's stall_release_s); the logged speed reference then "
            "ramps to 0 and the drive is disabled",
        },
    }


def _readme(truth: Mapping[str, Any]) -> str:
    eff = truth["effect"] or "none (null case)"
    return (
        "# Synthetic capping test campaign\n\n"
        "Generated by `capper_tune.twin.synthetic.generate_campaign` from the project's own model "
        f"(seed {truth['seed']}, fidelity `{truth['fidelity']}`), in the formats of the lab "
        "campaign. It is not measured data.\n\n"
        f"Planted effect: {eff}. The ground truth is in `truth.json` (outside the lab "
        "formats; the loaders ignore it).\n"
    )
