"""Synthetic campaigns whose planted effect is *not* in the effect library's exact forms
(issue 13, item 7): :func:`generate_foreign_campaign`.

The campaign is made exactly as :func:`capper_tune.twin.synthetic.generate_campaign` makes
its own (the same files, writers, random draws in the same order, noise, trigger, counter
offset, drive switch-off, reopening torques; see :mod:`capper_tune.twin.synthetic`), except
for three things:

- each test is simulated by the plain-Python reference model
  (:func:`capper_tune.twin.reference.simulate_reference`, averaged fidelity, on the fine
  output grid) with its ``extra_torque`` hook set to a torque form outside the library
  (:data:`FORMS`); the reference agrees with the Rust core step by step, so without a form
  the runs are the core's;
- every machine has a head spring that presses on the cap from contact (the library's
  ``axial_load`` in every test's config, core ``top_load_k`` and ``top_load_preload``, with
  no friction of its own: the vertical channel shows its force, as on the shared
  campaigns); ``force_squared_friction`` takes its friction from that force;
- the cap samples' alphas are a population relative to the tester curves: lognormal around
  ``alpha_mean`` with the relative spread ``alpha_spread`` (default 1 and 0.04, as the
  shared campaigns' samples spread).

``truth.json`` holds what :func:`generate_campaign`'s does (``effect`` is None: no library
effect is planted), plus ``form`` and ``form_params``, ``head_spring``, ``nearest`` (the
library effect that should be named), ``planted``/``meaning``/``samples`` in the shared
campaigns' layout, and ``planted_size``: the form's size
(:func:`capper_tune.identify.effect_size.effect_size`, mean and RMS of its torque over the
engaged part of each test) on the noiseless runs.

Command line::

    python -m capper_tune.twin.synthetic.foreign OUT_DIR --form viscous_engaged_sqrt \
        [--param c_Nm_per_sqrt_rad_s=0.02] [--n-low 4 --n-high 4 --seed 1]
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from capper_tune.errors import InputError
from capper_tune.twin.synthetic._format import FINE_DT_S
from capper_tune.twin.synthetic.campaign import (
    _TRUTH,
    LOT_SPREAD,
    TRUE_MODEL_SETTINGS,
    _prepare,
    _run_configs,
    _test_config,
    _truth_common,
    _write_runs,
)

__all__ = ["DEFAULT_HEAD_SPRING", "FORMS", "ForeignForm", "FormSpec", "generate_foreign_campaign", "main", "reference_summary", "simulate_foreign", "true_config"]


def _triangle(x: float) -> float:
    """Triangle wave of period 2 pi in [-1, 1], in phase with sin(x) (zero and rising at 0)."""
    return (2.0 / math.pi) * math.asin(max(-1.0, min(1.0, math.sin(x))))


@dataclass(frozen=True)
class FormSpec:
    """A foreign torque form: its parameters (defaults = the planted values), what they
    mean, and the library effect nearest to it (the one a diagnose should name)."""

    name: str
    doc: str
    params: Mapping[str, float]
    meaning: Mapping[str, str]
    nearest: str
    also_near: tuple[str, ...] = ()


FORMS: dict[str, FormSpec] = {
    f.name: f
    for f in (
        FormSpec(
            "viscous_engaged_sqrt",
            "c sqrt(omega) on the spindle while the thread is engaged: a viscous-like drag "
            "with a foreign speed law.",
            {"c_Nm_per_sqrt_rad_s": 0.02},
            {"c_Nm_per_sqrt_rad_s": "Nm / sqrt(rad/s), drag c sqrt(omega) while the thread is engaged"},
            "engaged_viscous_friction",
            ("viscous_friction",),
        ),
        FormSpec(
            "periodic_mean_engaged",
            "m + A tri(k (theta_wrap - theta_eng) + phi) while the thread is engaged: a "
            "periodic torque with a mean part, locked to the engagement, a triangle wave "
            "(peaks +-A) instead of a sine.",
            {"mean_Nm": 0.05, "amp_Nm": 0.12, "periods_per_rev": 3.0, "phase_rad": 0.0},
            {
                "mean_Nm": "Nm, mean part, while the thread is engaged",
                "amp_Nm": "Nm, peak of the triangle swing",
                "periods_per_rev": "periods per revolution of wrap angle since engagement",
                "phase_rad": "rad, phase of the swing at engagement (0: rising through the mean)",
            },
            "engagement_periodic_torque",
        ),
        FormSpec(
            "force_squared_friction",
            "c F^2 on the spindle while the thread is engaged, F the head spring's axial "
            "force on the cap: a friction growing with the square of the force.",
            {"c_Nm_per_N2": 1.2e-5},
            {"c_Nm_per_N2": "Nm/N^2, friction c F^2 from the head's axial force while engaged"},
            "top_load_friction",
        ),
    )
}

#: the head spring every foreign machine has: the core's axial load, without friction
DEFAULT_HEAD_SPRING: dict[str, float] = {"stiffness_N_per_m": 2.0e4, "preload_N": 70.0}


@dataclass(frozen=True)
class ForeignForm:
    """A planted foreign torque form at its parameters; called as the reference model's
    ``extra_torque`` hook (and as an effect-size law)."""

    name: str
    params: Mapping[str, float]

    def __post_init__(self) -> None:
        if self.name not in FORMS:
            raise InputError(f"unknown foreign form; known: {', '.join(FORMS)}", key="form")
        spec = FORMS[self.name]
        for k in self.params:
            if k not in spec.params:
                raise InputError(f"unknown parameter; known: {', '.join(spec.params)}", key=f"form_params.{k}")
        full = {**spec.params, **{k: float(v) for k, v in self.params.items()}}
        for k, v in full.items():
            if not math.isfinite(v):
                raise InputError("must be finite", key=f"form_params.{k}")
        object.__setattr__(self, "params", full)

    def __call__(self, omega: float, theta_wrap: float, theta_eng: float, f_axial: float,
                 contact: bool, engaged: bool, rotating: bool) -> float:  # fmt: skip
        if not engaged:
            return 0.0
        p = self.params
        if self.name == "viscous_engaged_sqrt":
            return p["c_Nm_per_sqrt_rad_s"] * math.sqrt(max(omega, 0.0))
        if self.name == "periodic_mean_engaged":
            x = p["periods_per_rev"] * (theta_wrap - theta_eng) + p["phase_rad"]
            return p["mean_Nm"] + p["amp_Nm"] * _triangle(x)
        return p["c_Nm_per_N2"] * f_axial * f_axial  # force_squared_friction


# --------------------------------------------------------------------------------------
# one test, by the reference model
# --------------------------------------------------------------------------------------


def _contact_time(run: Mapping[str, Any]) -> float:
    from capper_tune.twin.reference_tables import CamProfile

    cam = CamProfile(np.asarray(run["cam_angle"], dtype=np.float64), np.asarray(run["cam_height"], dtype=np.float64))
    phi = cam.first_down_crossing(float(run["params"]["y_contact"]))
    if phi is None:
        raise InputError("the cam never descends to the contact height", key="y_contact")
    return phi / float(run["params"]["cam_speed"])


def reference_summary(rows: np.ndarray, run: Mapping[str, Any], t_contact: float) -> dict[str, float]:
    """The core's summary keys a campaign's writer reads, from reference rows (as
    ``summarise`` in ``rust/src/model/output.rs``): ``stalled``, ``t_contact_s``,
    ``t_slowing_s`` (the first step after contact where the speed reference falls: the
    slowing step, the output being on the solver's grid), ``t_stop_s``,
    ``final_wrap_angle_deg``, ``closure_time_ms``, ``closure_torque_Nm``."""
    from capper_tune.twin.reference import OUTPUT_NAMES

    c = {n: i for i, n in enumerate(OUTPUT_NAMES)}
    t, wrap = rows[:, c["time_s"]], rows[:, c["wrap_angle_rad"]]
    ref = rows[:, c["rot_speed_ref_rad_s"]]
    n = len(t)
    out_dt = float(run["params"]["out_dt"])
    fall = np.nonzero((t[1:] >= t_contact) & (ref[1:] < ref[:-1]))[0]
    t_slow = float(t[fall[0] + 1]) if len(fall) else math.nan
    final = float(wrap[-1])
    tail = min(max(round(0.02 / out_dt), 1), n - 1)
    stalled = abs(final - float(wrap[n - 1 - tail])) < math.radians(0.1)
    nan = math.nan
    s = {"stalled": bool(stalled), "t_contact_s": t_contact, "t_slowing_s": t_slow, "t_stop_s": nan,
         "final_wrap_angle_deg": math.degrees(final), "closure_time_ms": nan, "closure_torque_Nm": nan}  # fmt: skip
    if not stalled:
        return s
    thr = final - math.radians(0.5)
    for i in range(1, n):
        if t[i] >= t_contact and wrap[i] >= thr:
            a, b = wrap[i - 1], wrap[i]
            w = min(max((thr - a) / (b - a), 0.0), 1.0) if b > a else 1.0
            s["t_stop_s"] = float(t[i - 1] + w * (t[i] - t[i - 1]))
            break
    s["closure_time_ms"] = (s["t_stop_s"] - t_slow) * 1e3
    t0 = s["t_stop_s"] + 0.02
    sp, iq, load = rows[:, c["head_speed_rad_s"]], rows[:, c["iq_ref_rot_A"]], rows[:, c["load_torque_Nm"]]
    m = (t[1:] >= t0) & (t[1:] < t0 + 0.01) & (iq[1:] != 0.0) & (sp[1:] == 0.0) & (sp[:-1] == 0.0)
    if m.any():
        s["closure_torque_Nm"] = sum(load[1:][m].tolist()) / int(m.sum())  # as the core: in order
    else:
        s["closure_torque_Nm"] = float(np.max(load[t >= s["t_stop_s"]]))
    return s


def simulate_foreign(cfg: Any, form: ForeignForm | None) -> SimpleNamespace:
    """One test by the reference model (averaged fidelity) with ``form`` as its extra
    torque (None: the config alone, as the core runs it); ``.data`` (the output rows, SI),
    ``.summary`` (:func:`reference_summary`) and ``.run`` (the core run dict)."""
    from capper_tune.twin.reference import simulate_reference

    run = cfg.to_core("averaged")
    rows = simulate_reference(run, float(run["params"]["t_end"]), "averaged", extra_torque=form)
    return SimpleNamespace(data=rows, summary=reference_summary(rows, run, _contact_time(run)), run=run)


def true_config(lab: Any, truth: Mapping[str, Any], test: int) -> Any:
    """The config a foreign campaign simulated test ``test`` with (from its ``truth.json``
    and the campaign folder loaded back), with the head spring; run it with
    :func:`simulate_foreign` and the truth's form to get the noiseless run again."""
    from capper_tune.twin.config import ModelSettings

    model = ModelSettings(**{**truth["model_settings"], "fidelity": "averaged", "out_dt_s": FINE_DT_S})
    tt = truth["tests"][str(test)]
    cfg, _ = _test_config(lab, test, model, tt["alpha"], tt["engagement_angle_deg"], truth["slowing_torque_true_Nm"])
    return _with_spring(cfg, truth.get("head_spring"))


def _with_spring(cfg: Any, spring: Mapping[str, float] | None) -> Any:
    return cfg.with_effect("axial_load", **spring) if spring else cfg


# --------------------------------------------------------------------------------------
# the campaign
# --------------------------------------------------------------------------------------


def generate_foreign_campaign(
    out_dir: str | Path,
    form: str,
    form_params: Mapping[str, float] | None = None,
    *,
    head_spring: Mapping[str, float] | None = DEFAULT_HEAD_SPRING,
    alpha_mean: float = 1.0,
    alpha_spread: float = 0.04,
    slowing_torque_Nm: float = 0.6,
    seed: int = 0,
    n_low: int = 4,
    n_high: int = 4,
    template: str | Path | None = None,
    model_overrides: Mapping[str, Any] | None = None,
    progress: Any = None,
) -> dict[str, Any]:
    """Write a campaign whose machine has the foreign torque form ``form`` (see
    :data:`FORMS`; ``form_params`` override its planted values) and return its truth.

    ``head_spring``: ``{"stiffness_N_per_m", "preload_N"}`` of the axial load every test
    has (None: no head spring); ``alpha_mean``, ``alpha_spread``: the cap samples'
    population (lognormal, relative sd); ``progress``: called with a line per simulated test.
    The rest as :func:`capper_tune.twin.synthetic.generate_campaign` (the runs are always
    the averaged fidelity).
    """
    import dataclasses

    from capper_tune.identify.effect_size import effect_size
    from capper_tune.twin.config import ModelSettings

    ff = ForeignForm(form, dict(form_params or {}))
    if n_low < 0 or n_high < 0 or n_low + n_high < 1:
        raise InputError("need at least one test (n_low, n_high >= 0)", key="n_low")
    if n_low + n_high > 99:
        raise InputError("at most 99 tests (runs/test_NN.csv)", key="n_high")
    for key, v in (("alpha_mean", alpha_mean), ("slowing_torque_Nm", slowing_torque_Nm)):
        if not (v > 0 and math.isfinite(v)):
            raise InputError("must be a positive number", key=key)
    if not (alpha_spread >= 0 and math.isfinite(alpha_spread)):
        raise InputError("must be a number >= 0", key="alpha_spread")
    spring = None
    if head_spring is not None:
        if set(head_spring) != set(DEFAULT_HEAD_SPRING):
            raise InputError(f"needs exactly {', '.join(DEFAULT_HEAD_SPRING)}", key="head_spring")
        spring = {k: float(v) for k, v in head_spring.items()}
        if not all(math.isfinite(v) and v >= 0 for v in spring.values()):
            raise InputError("must be finite and >= 0", key="head_spring")
    if form == "force_squared_friction" and not spring:
        raise InputError("force_squared_friction needs the head spring's axial force", key="head_spring")
    known = {f.name for f in dataclasses.fields(ModelSettings)} - {"fidelity", "out_dt_s", "t_end_s"}
    for k in model_overrides or {}:
        if k not in known:
            raise InputError("unknown model setting", key=f"model_overrides.{k}")
    settings = {**TRUE_MODEL_SETTINGS, **dict(model_overrides or {})}
    model = ModelSettings(**{**settings, "fidelity": "averaged", "out_dt_s": FINE_DT_S})
    if abs(FINE_DT_S / model.dt_averaged_s - round(FINE_DT_S / model.dt_averaged_s)) > 1e-9:
        raise InputError(f"the solver step must divide {FINE_DT_S:g} s", key="dt")

    plan = _prepare(out_dir, template=template, model=model, settings=settings, slowing_torque_Nm=slowing_torque_Nm,
                    seed=seed, n_low=n_low, n_high=n_high, sample_spread=alpha_spread)  # fmt: skip
    alphas = [float(alpha_mean * x) for x in plan.lot]
    cfgs, n_samples = _run_configs(plan, alphas, slowing_torque_Nm, lambda c: _with_spring(c, spring))
    sized: list[tuple[np.ndarray, dict[str, Any]]] = []

    def simulate(batch: Sequence[Any]) -> list[SimpleNamespace]:
        out = []
        for cfg in batch:
            r = simulate_foreign(cfg, ff)
            sized.append((r.data, r.run))
            if progress is not None:
                progress(f"simulated test {len(sized)}/{len(cfgs)} (reference model, {form})")
            out.append(r)
        return out

    def simulate_and_size(batch: Sequence[Any]) -> list[SimpleNamespace]:
        res = simulate(batch)
        for k in range(len(sized) - len(res), len(sized)):  # keep only what the size needs
            data, run = sized[k]
            sized[k] = (data[:: round(1e-3 / FINE_DT_S)].copy(), {"params": dict(run["params"], out_dt=1e-3)})
        return res

    tests = _write_runs(plan, cfgs, n_samples, alphas, simulate_and_size)
    size = effect_size(sized, ff)
    spec = FORMS[form]
    truth: dict[str, Any] = {
        "generator": "capper_tune.twin.synthetic.foreign",
        "complete": True,
        "seed": int(seed),
        "template": str(plan.tpl.resolve()),
        "effect": None,
        "effect_params": {},
        "also": {},
        "form": form,
        "form_doc": spec.doc,
        "form_params": dict(ff.params),
        "nearest": spec.nearest,
        "also_near": list(spec.also_near),
        "planted": dict(ff.params),
        "meaning": dict(spec.meaning),
        "planted_size": {
            "mean_Nm": size["mean_Nm"],
            "rms_Nm": size["rms_Nm"],
            "per_test": {str(r["test"]): {"mean_Nm": s["mean_Nm"], "rms_Nm": s["rms_Nm"]} for r, s in zip(plan.rows, size["tests"], strict=True)},
            "note": "capper_tune.identify.effect_size: the form's mean and RMS torque over each test's engaged part "
            "(engagement to stop), averaged over the tests, on the noiseless runs (every 1 ms)",
        },
        "head_spring": spring,
        "head_spring_note": "the library's axial_load in every test's config (core top_load_k, top_load_preload), without friction",
        "alpha_mean": float(alpha_mean),
        "alpha_spread": float(alpha_spread),
        "alpha_note": "alpha relative to this campaign's own characteristic f (fitted to its tester files), the one config_for_test uses",
        "slowing_torque_set_Nm": float(slowing_torque_Nm),
        "slowing_torque_true_Nm": float(slowing_torque_Nm),
        "fidelity": "averaged",
        "simulator": "capper_tune.twin.reference.simulate_reference (extra_torque = the form)",
        "model_settings": {k: float(v) for k, v in settings.items()},
        "lot_spread": LOT_SPREAD,
        **_truth_common(plan),
        "samples": [{"test": int(t), "alpha": v["alpha"], "engagement_deg": v["engagement_angle_deg"]} for t, v in tests.items()],
        "tests": tests,
    }
    (plan.out / _TRUTH).write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    (plan.out / "README.md").write_text(
        "# Synthetic capping test campaign with a foreign torque form\n\n"
        "Generated by `capper_tune.twin.synthetic.foreign.generate_foreign_campaign` with the plain-Python "
        f"reference model (seed {seed}), in the formats of the lab campaign. It is not measured data.\n\n"
        f"Planted: `{form}` ({spec.doc}), {json.dumps(ff.params)}; nearest library effect `{spec.nearest}`. "
        "The ground truth is in `truth.json` (outside the lab formats; the loaders ignore it).\n",
        encoding="utf-8",
    )
    return truth


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m capper_tune.twin.synthetic.foreign OUT_DIR --form NAME [--param K=V ...]``."""
    from capper_tune.twin.synthetic.cli import _param

    ap = argparse.ArgumentParser(
        prog="python -m capper_tune.twin.synthetic.foreign",
        description="Generate a synthetic capping campaign whose effect is outside the effect library's forms.",
    )
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--form", required=True, choices=sorted(FORMS))
    ap.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--spring", type=_param, action="append", default=[], metavar="NAME=VALUE",
                    help=f"head spring ({', '.join(DEFAULT_HEAD_SPRING)}); default {DEFAULT_HEAD_SPRING}")
    ap.add_argument("--no-spring", action="store_true", help="no head spring (not with force_squared_friction)")
    ap.add_argument("--alpha-mean", type=float, default=1.0)
    ap.add_argument("--alpha-spread", type=float, default=0.04)
    ap.add_argument("--slowing-torque", type=float, default=0.6, help="set on the machine [Nm]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-low", type=int, default=4)
    ap.add_argument("--n-high", type=int, default=4)
    ap.add_argument("--template", type=Path, default=None, help="lab folder to start from")
    a = ap.parse_args(argv)
    spring = None if a.no_spring else {**DEFAULT_HEAD_SPRING, **dict(a.spring)}
    try:
        truth = generate_foreign_campaign(
            a.out_dir, a.form, dict(a.param), head_spring=spring, alpha_mean=a.alpha_mean, alpha_spread=a.alpha_spread,
            slowing_torque_Nm=a.slowing_torque, seed=a.seed, n_low=a.n_low, n_high=a.n_high, template=a.template, progress=print,
        )  # fmt: skip
    except InputError as e:
        print(f"error: {e}")
        return 2
    ps = truth["planted_size"]
    print(f"wrote {len(truth['tests'])} tests to {a.out_dir} (truth: {a.out_dir / _TRUTH}); planted {a.form} "
          f"{truth['form_params']}: size {ps['mean_Nm']:.4f} Nm mean, {ps['rms_Nm']:.4f} Nm RMS; nearest {truth['nearest']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
