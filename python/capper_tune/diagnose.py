"""Closing the loop: ``capper-tune diagnose`` (DESIGN.md, "Closing the loop").

1. **Base.** The fit of :mod:`capper_tune.fit` on the reference test (its stored study is
   reused): this is "before". The reference check (:func:`capper_tune.fit.reference_check`)
   says how typical the reference sample is of its series, since every prediction carries
   its difference from the others.
2. **Residuals.** Every test is simulated with the base; residuals (simulation minus
   measurement) are formed in time and against the wrap angle for the rotational torque,
   the angle, the speed, the vertical torque and the vertical position, and the torque
   residual is correlated with candidate regressors (speed, its sign, periodic terms in
   the wrap angle, the axial load seen by the measured vertical torque, the time since
   the slowing, the acceleration).
3. **Candidates.** Each effect of the library (:mod:`capper_tune.effects`, model code in
   the Rust core) is fitted *together with the base parameters* on the reference test, in
   its own optuna study, batched through ``simulate_batch``. The loss adds the vertical
   torque to the fit loss, so an effect that couples the axes must also explain the
   vertical channel:
   (angle/2 deg)^2 + (closure-angle RMS/1 deg)^2 + (torque-angle RMS/0.03 Nm)^2
   + (vertical-torque RMS/0.03 Nm)^2 + (torque at the slowing/0.02 Nm)^2.
   The closure enters as the wrap-angle trajectory from the slowing to 50 ms past the
   stop rather than as the stop time, which is ill-conditioned when the head creeps into
   its seat; the torque at the slowing is what the slowing logic's threshold and latency
   show. The study starts with the effect off, then the point *traced from the residuals*
   (:func:`initial_guess`: linear least squares of the measured torque on alpha f and the
   effect's own signature, and for the top load the axial force read off the vertical
   torque), then Sobol scans (the effect's own parameters around the current and the
   nominal base, then everything), then CMA-ES from the best point. With
   ``slowing_latency`` the slowing torque is pinned to the value set on the controller (a
   latency and a lower threshold are the same thing on one test; only the set threshold
   plus the latency carries over to another speed). ``data_driven_term`` is a sparse
   regression (scikit-learn LassoCV) of the reference test's torque residual on features
   of the measured signals, after which the base parameters are refitted around it.
4. **Evidence.** A candidate is scored on the tests it was *not* fitted on: evidence =
   1 - (1 + L_cand) / (1 + L_null), the relative drop of the typical held-out loss, where
   L is the geometric mean of (1 + loss) over the held-out tests, minus 1 (per-test loss
   ratios: no single test far off the scale, or flipping regime, decides). The null is
   the round's best model without a new effect: the current model refitted with the same
   budget, or any candidate's fitted base with its effect switched off, whichever has the
   lower held-out loss, so an optimiser's luck is not counted as evidence. It must also
   win on an information criterion: delta-BIC = BIC(candidate) - BIC(null) from the
   normalised residual vectors of all tests (torque against angle per 5 deg, vertical
   torque and closure angle every 10 ms, the final angle and the torque at the slowing),
   with k the number of fitted parameters. (On the reference test alone some effects
   cannot be told apart from the base parameters: a slowing latency and a higher
   threshold trigger at the same moment.)
5. **Acceptance.** A candidate clears the bar if evidence >= 0.25 *and* delta-BIC <= -10
   ("very strong" on the Kass-Raftery scale); of those, the one with the most evidence is
   accepted. ``data_driven_term`` is the
   fallback for what the library does not name: it is tried in a round only when no named
   effect clears the bar. The search repeats with the accepted effects kept (and
   refitted), up to ``--max-effects``. If nothing clears the bar, the report says "no
   missing effect found".
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd
from cmaes import CMA
from scipy.optimize import lsq_linear
from tqdm import tqdm

from capper_tune import _core
from capper_tune.config import characteristic_for_lab
from capper_tune.effects import EFFECTS
from capper_tune.errors import InputError
from capper_tune.fit import (
    FIT_PARAMS,
    Case,
    _clean,
    _print_table,
    case_metrics,
    prepare_cases,
    reference_check,
    reference_check_text,
    run_fit,
    series_summary,
)
from capper_tune.lab import Lab, load_lab
from capper_tune.metrics import METRICS, sim_comparison
from capper_tune.paths import check_output, check_study_name
from capper_tune.sim import SimResult, simulate, simulate_batch
from capper_tune.studies import open_study

__all__ = ["ACCEPT_EVIDENCE", "ACCEPT_DBIC", "CandidateResult", "evidence_of", "diagnose_command", "run_diagnose"]

ACCEPT_EVIDENCE = 0.25
ACCEPT_DBIC = -10.0
DEFAULT_TRIALS = 240
BATCH = 8
DIAG_SCALES = {
    "final_angle_error_deg": 2.0,
    "closure_angle_rms_deg": 1.0,
    "torque_angle_rms_Nm": 0.03,
    "vert_torque_rms_Nm": 0.03,
    "slowing_torque_error_Nm": 0.02,
}
_R2D = 180.0 / math.pi


def vert_residual(case: Case, res: SimResult, step_s: float | None = None) -> np.ndarray:
    """Vertical-torque residual (sim - meas) over the measured capping window [Nm], taken
    relative to its mean over the 50 ms before contact. The reference level removes what
    the axial force cannot explain (a holding torque that differs from the nominal m g s),
    so the channel tests the axial reaction of the cap."""
    cm, em = case.measured
    cs, _ = sim_comparison(res)
    t = cm["t_s"].to_numpy()
    d = np.interp(t, cs["t_s"], cs["vert_torque_Nm"]) - cm["vert_torque_Nm"].to_numpy()
    pre = (t >= em.t_contact_s - 0.05) & (t < em.t_contact_s)
    m = (t >= em.t_contact_s) & (t <= em.t_stop_s)
    r = d[m] - (d[pre].mean() if pre.any() else 0.0)
    if step_s:
        k = max(int(round(step_s / max(np.median(np.diff(t)), 1e-6))), 1)
        r = r[::k]
    return r


#: the closure window reaches this far past the measured stop [s]
CLOSURE_TAIL_S = 0.05


def closure_angle_residual(case: Case, res: SimResult, step_s: float | None = None) -> np.ndarray:
    """Wrap-angle residual (sim - meas) [deg] from the measured slowing to 50 ms after the
    measured stop: the closure as a trajectory. It carries the closure timing (5 ms late at
    a closure speed of 30 rpm is 0.9 deg) without the ill-conditioning of the stop time:
    when the head creeps into its seat (a load that relaxes as the cap advances, such as a
    top load through a compliance), the time at which it comes within 0.5 deg of its final
    angle can move by hundreds of milliseconds for a fraction of a degree."""
    cm, em = case.measured
    cs, _ = sim_comparison(res)
    t = cm["t_s"].to_numpy()
    m = (t >= em.t_slowing_s) & (t <= em.t_stop_s + CLOSURE_TAIL_S)
    r = np.interp(t[m], cs["t_s"], cs["wrap_deg"]) - cm["wrap_deg"].to_numpy()[m]
    if step_s:
        k = max(int(round(step_s / max(np.median(np.diff(t)), 1e-6))), 1)
        r = r[::k]
    return r


def closure_angle_rms(case: Case, res: SimResult) -> float:
    """RMS of :func:`closure_angle_residual` [deg]."""
    r = closure_angle_residual(case, res)
    return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")


def vert_torque_rms(case: Case, res: SimResult) -> float:
    """RMS of :func:`vert_residual` [Nm]."""
    r = vert_residual(case, res)
    return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")


def _torque_before(cf: pd.DataFrame, t: float, lead: float = 0.002) -> float:
    """Rotational torque ``lead`` before ``t``, interpolated on the 1 kHz log [Nm]. Taken
    just before the event: right after it the torque falls by a newton-metre within a
    millisecond, so any window reaching past it is biased."""
    if not math.isfinite(t):
        return float("nan")
    return float(np.interp(t - lead, cf["t_s"].to_numpy(), cf["torque_Nm"].to_numpy()))


def slowing_torque_error(case: Case, res: SimResult) -> float:
    """Torque at which the speed reference starts to drop, sim minus meas [Nm]: the
    observable of the slowing logic (threshold plus any latency)."""
    cs, es = sim_comparison(res)
    cm, em = case.measured
    return _torque_before(cs, es.t_slowing_s) - _torque_before(cm, em.t_slowing_s)


def diag_metrics(case: Case, res: SimResult) -> dict[str, float]:
    m = case_metrics(case, res)
    m["vert_torque_rms_Nm"] = vert_torque_rms(case, res)
    m["closure_angle_rms_deg"] = closure_angle_rms(case, res)
    m["slowing_torque_error_Nm"] = slowing_torque_error(case, res)
    return m


def diag_loss(m: Mapping[str, float]) -> float:
    return sum(1e4 if not math.isfinite(m[k]) else (m[k] / s) ** 2 for k, s in DIAG_SCALES.items())


def heldout_loss(ms: Sequence[Mapping[str, float]]) -> float:
    """The typical held-out loss: the geometric mean of (1 + L) over the held-out tests,
    minus 1. A geometric mean compares models by their per-test loss ratios, so neither a
    test whose loss is far off the scale (a base that mimics a missing effect can be
    hundreds of degrees off in the closure of another speed) nor one test flipping regime
    (the head seating during the slowing ramp or after it) outweighs the others; the 1 is
    the loss of errors at their resolution scales, below which ratios mean nothing."""
    return float(np.expm1(np.mean([np.log1p(min(diag_loss(m), 1e8)) for m in ms])))


def evidence_of(h_cand: float, h_cur: float) -> float:
    """1 - (1 + L_cand) / (1 + L_cur): the relative drop of the typical held-out loss."""
    return 1.0 - (1.0 + h_cand) / (1.0 + h_cur)


@dataclass
class Model:
    """A model variant: base parameters and the effects switched on."""

    base: dict[str, float]
    effects: dict[str, dict[str, Any]] = field(default_factory=dict)

    def changes(self) -> dict[str, Any]:
        return {**self.base, "effects": self.effects}

    @property
    def k(self) -> int:
        n = len(self.base)
        for name, p in self.effects.items():
            n += len(p.get("coeffs", {})) if name == "data_driven_term" else len(p)
        return n


@dataclass
class CandidateResult:
    name: str
    model: Model
    ref_loss: float
    heldout_loss: float
    evidence: float
    delta_bic: float
    accepted: bool = False
    equation: str | None = None

    def as_report(self) -> dict[str, Any]:
        d = {
            "name": self.name,
            "params": self.model.effects.get(self.name, {}),
            "base": self.model.base,
            "evidence": self.evidence,
            "delta_bic": self.delta_bic,
            "ref_loss": self.ref_loss,
            "heldout_loss": self.heldout_loss,
            "accepted": self.accepted,
        }
        if self.equation:
            d["equation"] = self.equation
        return d


def _run(cases: Sequence[Case], model: Model) -> list[SimResult | Exception]:
    cfgs = [c.config.replace(**model.changes()) for c in cases]
    return simulate_batch(cfgs, "averaged", return_exceptions=True)


def _losses(cases: Sequence[Case], model: Model) -> tuple[list[dict[str, float]], list[SimResult | Exception]]:
    res = _run(cases, model)
    out = []
    for c, r in zip(cases, res, strict=True):
        out.append(dict.fromkeys((*METRICS, *DIAG_SCALES), float("nan")) if isinstance(r, Exception) else diag_metrics(c, r))
    return out, res


def residual_vector(case: Case, res: SimResult) -> np.ndarray:
    """Normalised residuals on the reference test for the information criterion."""
    from capper_tune.metrics import torque_angle_curve

    cs, es = sim_comparison(res)
    cm, em = case.measured
    a, b = torque_angle_curve(cs, es), torque_angle_curve(cm, em)
    common = a.index.intersection(b.index)
    r_tq = (a[common] - b[common]).to_numpy() / 0.03
    r_v = vert_residual(case, res, step_s=0.01) / 0.03
    r_c = closure_angle_residual(case, res, step_s=0.01) / 1.0
    ev = np.array([(es.final_wrap_deg - em.final_wrap_deg) / 2.0, slowing_torque_error(case, res) / 0.02])
    v = np.concatenate([r_tq, r_v, r_c, ev])
    return np.where(np.isfinite(v), v, 100.0)


def bic(cases: Sequence[Case], results: Sequence[SimResult | Exception], k: int) -> float:
    """BIC of a model from the normalised residual vectors of all tests (the reference and
    the held-out ones): n ln(RSS/n) + k ln n. A failed run counts as residuals of 100."""
    parts = [np.full(50, 100.0) if isinstance(r, Exception) else residual_vector(c, r) for c, r in zip(cases, results, strict=True)]
    v = np.concatenate(parts)
    n = len(v)
    return float(n * math.log(max(float(np.sum(v * v)) / n, 1e-12)) + k * math.log(n))


def _bic_of(cases: Sequence[Case], model: Model) -> float:
    return bic(cases, _run(cases, model), model.k)


# --------------------------------------------------------------------------------------
# candidate fitting
# --------------------------------------------------------------------------------------


def _pins_slowing(model: Model, name: str | None) -> bool:
    """With a slowing-logic latency in the model, the slowing torque is the value set on the
    machine controller, not a free parameter: on one test a latency and a lower threshold
    trigger at the same moment, and it is the set threshold plus the latency that carries
    over to another speed."""
    return name == "slowing_latency" or "slowing_latency" in model.effects


def _space(model: Model, name: str | None, fixed: Mapping[str, float]) -> list[tuple[str, float, float, bool, float]]:
    """(key, low, high, log, x0) of every free parameter: base, accepted effects, candidate."""
    pinned = {"slowing_torque_Nm"} if _pins_slowing(model, name) else set()
    sp = [(f"base.{k}", lo, hi, False, float(np.clip(model.base[k], lo, hi))) for k, (lo, hi) in FIT_PARAMS.items() if k not in pinned]
    for eff in [*model.effects, *([name] if name else [])]:
        if eff == "data_driven_term":
            continue
        for p in EFFECTS[eff].params:
            if (p.name in fixed and eff == name) or not p.searched:
                continue
            cur = model.effects.get(eff, {}).get(p.name)
            if cur is None:
                cur = math.sqrt(p.low * p.high) if p.log else p.low + 0.1 * (p.high - p.low)
            sp.append((f"{eff}.{p.name}", p.low, p.high, p.log, float(np.clip(cur, p.low, p.high))))
    return sp


def _to_model(params: Mapping[str, float], template: Model, name: str, fixed: Mapping[str, float]) -> Model:
    base = dict(template.base)
    eff = {k: dict(v) for k, v in template.effects.items()}
    if name and name != "data_driven_term":
        eff.setdefault(name, {}).update(fixed)
    for key, v in params.items():
        grp, p = key.split(".", 1)
        if grp == "base":
            base[p] = v
        else:
            eff.setdefault(grp, {})[p] = v
    return Model(base, eff)


#: the loss a failed run is told to CMA-ES (optuna records the trial as FAIL)
FAILED_LOSS = 1e8


def _to_unit(v: float, lo: float, hi: float, log: bool) -> float:
    v = float(np.clip(v, lo, hi))
    return (math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo)) if log else (v - lo) / (hi - lo)


def _from_unit(u: float, lo: float, hi: float, log: bool) -> float:
    u = float(np.clip(u, 0.0, 1.0))
    return float(np.clip(math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))), lo, hi)) if log else float(lo + u * (hi - lo))


def _popsize(d: int) -> int:
    """CMA-ES's default population 4 + 3 ln d, rounded up to a multiple of the batch's
    two cores."""
    n = 4 + int(3 * math.log(max(d, 1)))
    return n + (n % 2)


def fit_candidate(ref: Case, model: Model, name: str | None, *, trials: int, seed: int, storage: str | None, study_name: str, fixed: Mapping[str, float] | None = None, guess: Mapping[str, float] | None = None, progress: bool = True) -> tuple[Model, float]:
    """Fit ``name`` together with the base (and already accepted) parameters on the reference
    test; returns the best model and its reference loss."""
    fixed = dict(fixed or {})
    if _pins_slowing(model, name):
        model = Model({**model.base, "slowing_torque_Nm": ref.config.recipe.slowing_torque_Nm}, model.effects)
    sp = _space(model, name, fixed)
    # the study is keyed by everything that defines it, so a stored one is reused only
    # when it is the same search (resume), never a stale one
    key = json.dumps([sp, model.base, model.effects, fixed, guess, ref.test, ref.config.cap.engagement_angle_deg, trials, seed], sort_keys=True, default=str)
    study_name = f"{study_name}-{hashlib.sha1(key.encode()).hexdigest()[:8]}"
    x0 = {k: x for k, _, _, _, x in sp}
    study = open_study(storage, study_name, optuna.samplers.RandomSampler(seed=seed))
    own = [(k, lo, hi, log) for k, lo, hi, log, _ in sp if name and k.startswith(f"{name}.")]
    every = [(k, lo, hi, log) for k, lo, hi, log, _ in sp]
    n_own, n_all = (16 if own else 0), 32
    n_guess = 2 if guess else 0
    n_scan = 1 + n_guess + 2 * n_own + n_all
    # the base at its nominal values (the set slowing torque, alpha 1, no engagement
    # offset): with the missing effect present, the base need not distort to mimic it
    nominal = dict(x0)
    for k, lo, hi, _, _ in sp:
        if k == "base.slowing_torque_Nm":
            nominal[k] = float(np.clip(ref.config.recipe.slowing_torque_Nm, lo, hi))
        elif k == "base.alpha":
            nominal[k] = float(np.clip(1.0, lo, hi))
        elif k == "base.engagement_offset_deg":
            nominal[k] = float(np.clip(0.0, lo, hi))
    # the start point traced from the residuals (initial_guess), with the rest of the base
    # at the current model and at its nominal values
    guess_points = []
    if guess:
        bounds = {k: (lo, hi) for k, lo, hi, _, _ in sp}
        for centre in (x0, nominal):
            pt = dict(centre)
            pt.update({k: float(np.clip(v, *bounds[k])) for k, v in guess.items() if k in bounds and math.isfinite(v)})
            guess_points.append(pt)
    if not study.trials:
        # Stage 1, a scan: the candidate at its "off" point first (so it never ends worse on
        # the reference test than the model it extends), the traced start points, a
        # scrambled Sobol design of its own
        # parameters with the rest at the current model (effects such as a latency have
        # narrow valleys that a local search from one start point misses), the same with
        # the base at its nominal values, then a Sobol design over everything.
        start = dict(x0)
        if name and name != "data_driven_term":
            for p in EFFECTS[name].params:
                k = f"{name}.{p.name}"
                if k in start and p.low <= p.off <= p.high:
                    start[k] = p.off
        study.enqueue_trial(start)
        for pt in guess_points:
            study.enqueue_trial(pt)
        from scipy.stats import qmc

        # the Sobol designs; over every free parameter last: with an effect present, the
        # base parameters' best values can be far from those of the model without it
        for group, count, centre in ((own, n_own, x0), (own, n_own, nominal), (every, n_all, x0)):
            if not group or not count:
                continue
            u = qmc.Sobol(d=len(group), scramble=True, seed=seed).random(count)
            for row in u:
                pt = dict(centre)
                for (k, lo, hi, log), v in zip(group, row, strict=True):
                    pt[k] = _from_unit(v, lo, hi, log)
                study.enqueue_trial(pt)

    def n_done() -> int:
        return len([t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE])

    done = n_done()
    bar = tqdm(total=trials, initial=done, desc=f"  {name or 'refit current model'}", unit="trial", disable=not progress, leave=False)
    warnings.filterwarnings("ignore", message="Heartbeat of storage")  # ask/tell: heartbeats need optimize()

    def evaluate(n: int) -> list[tuple[np.ndarray, float]]:
        """Ask n trials (enqueued points first), simulate them in one batch, tell; returns
        each trial's point in the unit cube and its loss."""
        batch = [study.ask() for _ in range(n)]
        models = []
        for t in batch:
            ps = {k: t.suggest_float(k, lo, hi, log=log) for k, lo, hi, log, _ in sp}
            models.append(_to_model(ps, model, name, fixed))
        res = simulate_batch([ref.config.replace(**m.changes()) for m in models], "averaged", return_exceptions=True)
        vals = []
        for t, r in zip(batch, res, strict=True):
            x = np.array([_to_unit(t.params[k], lo, hi, log) for k, lo, hi, log, _ in sp])
            if isinstance(r, Exception):
                study.tell(t, state=optuna.trial.TrialState.FAIL)
                vals.append((x, FAILED_LOSS))
                continue
            v = diag_loss(diag_metrics(ref, r))
            study.tell(t, v)
            vals.append((x, v))
        bar.n = min(n_done(), trials)
        bar.refresh()
        return vals

    # Stage 1: the scan (enqueued above; a resumed study finishes what is left of it)
    while done < min(n_scan, trials):
        evaluate(min(BATCH, n_scan - done))
        done = n_done()
    # Stage 2: CMA-ES over all free parameters, in the space scaled to [0, 1] (sigma0 = 0.1
    # is a tenth of a range), from the best point so far and, as a second run with half of
    # the budget, from the point traced from the residuals (or without one, from the base
    # at its nominal values): a run from the best scan point alone can settle in a valley
    # where the base mimics a missing effect.
    starts = [dict(study.best_trial.params), guess_points[-1] if guess else nominal]
    for i, st in enumerate(starts):
        budget = (trials - done) // (len(starts) - i)
        if budget <= 0:
            continue
        es = CMA(mean=np.array([_to_unit(st[k], lo, hi, log) for k, lo, hi, log, _ in sp]), sigma=0.1,
                 bounds=np.tile([0.0, 1.0], (len(sp), 1)), seed=seed + i, population_size=_popsize(len(sp)))
        used = 0
        while used < budget:
            xs = [es.ask() for _ in range(es.population_size)]
            for x in xs:
                study.enqueue_trial({k: _from_unit(u, lo, hi, log) for (k, lo, hi, log, _), u in zip(sp, x, strict=True)})
            es.tell(evaluate(len(xs)))
            used += len(xs)
        done = n_done()
    bar.close()
    best = study.best_trial
    return _to_model(best.params, model, name, fixed), float(best.value)


# --------------------------------------------------------------------------------------
# residual analysis and the data-driven term
# --------------------------------------------------------------------------------------


def _features(case: Case, lab: Lab) -> tuple[pd.DataFrame, np.ndarray]:
    """Measured-signal features (as in ``_core.DATA_DRIVEN_FEATURES``) on the moving part of
    the capping window, and the mask of usable samples (away from the slowing transient)."""
    cm, em = case.measured
    ch = characteristic_for_lab(lab)
    th = np.radians(cm["wrap_deg"].to_numpy())
    om = cm["speed_rpm"].to_numpy() * 2 * math.pi / 60
    eng = math.radians(case.config.cap.engagement_angle_deg)
    pitch = lab.machine.container.thread_pitch_mm * 1e-3 * lab.machine.container.thread_starts
    y = cm["height_mm"].to_numpy() * 1e-3
    zc = np.maximum(case.config.recipe.contact_height_mm * 1e-3 - pitch / (2 * math.pi) * np.maximum(th - eng, 0.0), 0.0)
    feats = pd.DataFrame(
        {
            "omega": om,
            "sign_omega": (om > 0.5).astype(float),
            "omega_sq": om * om,
            "f_theta": ch.evaluate(th - eng),
            "theta_wrap": th,
            "sin_theta": np.sin(th),
            "cos_theta": np.cos(th),
            "sin_2theta": np.sin(2 * th),
            "cos_2theta": np.cos(2 * th),
            "compression": np.maximum(zc - y, 0.0),
        }
    )
    t = cm["t_s"].to_numpy()
    mask = (t >= em.t_contact_s) & (t <= em.t_stop_s - 0.005) & ~((t > em.t_slowing_s - 0.005) & (t < em.t_slowing_s + 0.04))
    return feats, mask


def _torque_residual(case: Case, res: SimResult) -> np.ndarray:
    cm, _ = case.measured
    cs, _ = sim_comparison(res)
    return np.interp(cm["t_s"], cs["t_s"], cs["torque_Nm"]) - cm["torque_Nm"].to_numpy()


def data_driven_coeffs(ref: Case, res: SimResult, lab: Lab) -> tuple[dict[str, float], str]:
    """Sparse regression (LassoCV) of the missing torque (measured - simulated) on measured
    features; returns coefficients in feature units and the equation."""
    from sklearn.linear_model import LassoCV

    feats, mask = _features(ref, lab)
    target = -_torque_residual(ref, res)[mask]
    X = feats[mask].to_numpy()
    mu, sd = X.mean(axis=0), X.std(axis=0)
    sd[sd == 0] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reg = LassoCV(cv=5, random_state=0, max_iter=20000).fit((X - mu) / sd, target)
    coef = reg.coef_ / sd
    intercept = float(reg.intercept_ - np.sum(coef * mu))
    names = list(_core.DATA_DRIVEN_FEATURES)
    out = {n: float(c) for n, c in zip(names, coef, strict=True) if abs(c) > 1e-12}
    # the intercept acts while the cap turns: carry it on sign_omega
    out["sign_omega"] = out.get("sign_omega", 0.0) + intercept
    eq = "tau_dd [Nm] = " + " + ".join(f"{c:.4g}*{n}" for n, c in out.items() if abs(c) > 1e-12)
    return out, eq


def axial_force_estimate(case: Case, res: SimResult, lab: Lab) -> tuple[np.ndarray, np.ndarray]:
    """The axial force the measured vertical torque shows, where the model has none [N]:
    F = (T_v,sim - T_v,meas) / s over the capping window (each relative to its level before
    contact; s = lead / 2 pi [m/rad]), since the axial force loads the screw with s F.
    Returns the force on the measured time axis (0 outside contact..stop) and the mask of
    the window."""
    cm, em = case.measured
    cs, _ = sim_comparison(res)
    s = lab.machine.vertical.mechanics.screw_lead_mm * 1e-3 / (2 * math.pi)
    t = cm["t_s"].to_numpy()
    d = np.interp(t, cs["t_s"], cs["vert_torque_Nm"]) - cm["vert_torque_Nm"].to_numpy()
    pre = (t >= em.t_contact_s - 0.05) & (t < em.t_contact_s)
    win = (t >= em.t_contact_s) & (t <= em.t_stop_s)
    f = np.where(win, (d - (d[pre].mean() if pre.any() else 0.0)) / s, 0.0)
    return f, win


def initial_guess(ref: Case, res: SimResult, lab: Lab, name: str, fixed: Mapping[str, float]) -> dict[str, float] | None:
    """A start point for ``name`` traced from the residuals of the current model on the
    reference test, by linear least squares on measured signals (``None`` where the effect
    has no linear signature). The measured torque while the head turns steadily (contact to
    stop, without the slowing transient) is regressed as

        T_meas - T_other = alpha f(theta - theta_eng) + sum_j c_j phi_j

    with T_other what the current model adds to alpha f (the no-load torque before the
    slowing, and the torque of the effects it has already, read off its own run) and phi
    the effect's own signature: omega (viscous), 1 (Coulomb), sin and cos of k theta
    (periodic), and for the top load the axial force F = F0 + k x, where F0 and k
    come first from a regression of the force in the vertical torque (see
    :func:`axial_force_estimate`) on the compression x of the head-cap compliance. Returns
    the effect's parameters and ``base.alpha``, keyed as the candidate study's space."""
    feats, _ = _features(ref, lab)
    cm, em = ref.measured
    t = cm["t_s"].to_numpy()
    om = feats["omega"].to_numpy()
    th = np.radians(cm["wrap_deg"].to_numpy())
    steady = ((t >= em.t_contact_s + 0.005) & (t <= em.t_slowing_s - 0.005)) | ((t >= em.t_slowing_s + 0.04) & (t <= em.t_stop_s - 0.005))
    steady &= om > 0.5
    if steady.sum() < 20:
        return None
    # What the current model adds to alpha f: the no-load torque before the slowing and,
    # when it has effects already, their torque read off its own run (its resistant torque
    # minus alpha f and the no-load torque, where that run's head moves)
    t_nl = lab.machine.rotational.mechanics.no_load_torque_Nm
    other = np.where(t < em.t_slowing_s, t_nl, 0.0)
    if res.config.effects:
        ts = res.si("time_s")
        theta_eng = math.radians(max(res.config.cap.engagement_angle_deg + res.config.cap.engagement_offset_deg, 0.0))
        f_sim = np.where(ts >= res.summary["t_contact_s"], characteristic_for_lab(lab).evaluate(res.si("wrap_angle_rad") - theta_eng), 0.0)
        extra = res.si("load_torque_Nm") - res.config.cap.alpha * f_sim - np.where(ts < res.summary["t_slowing_s"], t_nl, 0.0)
        other = other + np.interp(t, ts, np.where(res.si("head_speed_rad_s") > 0.5, extra, 0.0))
    y = cm["torque_Nm"].to_numpy() - other
    f = feats["f_theta"].to_numpy()
    out: dict[str, float] = {}
    if name == "viscous_friction":
        cols, keys = [om], ["b_Nms_per_rad"]
    elif name == "coulomb_friction":
        cols, keys = [np.ones_like(om)], ["torque_Nm"]
    elif name == "angle_periodic_torque":
        k = float(fixed.get("harmonic_per_rev", 1.0))
        cols, keys = [np.sin(k * th), np.cos(k * th)], ["_sin", "_cos"]
    elif name == "top_load_friction":
        fv, win = axial_force_estimate(ref, res, lab)
        x = feats["compression"].to_numpy()
        w = win & (t >= em.t_contact_s + 0.005)
        if w.sum() < 20:
            return None
        (f0, kk), *_ = np.linalg.lstsq(np.column_stack([np.ones(w.sum()), x[w]]), fv[w], rcond=None)
        out["preload_N"], out["stiffness_N_per_m"] = float(f0), float(kk)
        engaged = th >= math.radians(ref.config.cap.engagement_angle_deg)
        cols, keys = [np.where(engaged, f0 + kk * x, 0.0)], ["mu_r_m"]
    else:
        return None
    # alpha and the effect's coefficients are >= 0 (the periodic term's sin and cos are not)
    A = np.column_stack([f, *cols])[steady]
    lo = [-np.inf if k.startswith("_") else 0.0 for k in ["alpha", *keys]]
    coef = lsq_linear(A, y[steady], bounds=(lo, np.inf)).x
    out["alpha"] = float(coef[0])
    for key, c in zip(keys, coef[1:], strict=True):
        out[key] = float(c)
    if name == "angle_periodic_torque":
        a, b = out.pop("_sin"), out.pop("_cos")
        out["amplitude_Nm"], out["phase_rad"] = math.hypot(a, b), math.atan2(b, a)
    guess = {f"{name}.{k}": v for k, v in out.items() if k != "alpha"}
    guess["base.alpha"] = out["alpha"]
    return guess


def residual_analysis(cases: Sequence[Case], results: Sequence[SimResult | Exception], lab: Lab) -> dict[str, Any]:
    """Correlations of the torque residual with candidate regressors, pooled over tests."""
    rows: dict[str, list[np.ndarray]] = {}
    resid: list[np.ndarray] = []
    s = lab.machine.vertical.mechanics.screw_lead_mm * 1e-3 / (2 * math.pi)
    for c, r in zip(cases, results, strict=True):
        if isinstance(r, Exception):
            continue
        feats, mask = _features(c, lab)
        cm, em = c.measured
        cs, _ = sim_comparison(r)
        t = cm["t_s"].to_numpy()
        tq = _torque_residual(c, r)[mask]
        vres = np.interp(t, cs["t_s"], cs["vert_torque_Nm"]) - cm["vert_torque_Nm"].to_numpy()
        om = feats["omega"].to_numpy()
        acc = np.gradient(pd.Series(om).rolling(15, center=True, min_periods=1).mean().to_numpy(), t)
        reg = {
            "speed": om,
            "sign_speed": feats["sign_omega"].to_numpy(),
            **{f"sin_{k}theta": np.sin(k * np.radians(cm["wrap_deg"].to_numpy())) for k in (1, 2, 3, 4)},
            **{f"cos_{k}theta": np.cos(k * np.radians(cm["wrap_deg"].to_numpy())) for k in (1, 2, 3, 4)},
            "axial_load_from_vertical_torque_N": vres / s,
            "time_since_slowing_s": np.maximum(t - em.t_slowing_s, 0.0),
            "acceleration": acc,
            "f_theta": feats["f_theta"].to_numpy(),
        }
        for k, v in reg.items():
            rows.setdefault(k, []).append(v[mask])
        resid.append(tq)
    y = np.concatenate(resid) if resid else np.zeros(0)
    corr = {}
    for k, vs in rows.items():
        x = np.concatenate(vs)
        corr[k] = float(np.corrcoef(x, y)[0, 1]) if len(y) > 2 and np.std(x) > 0 and np.std(y) > 0 else 0.0
    harm = {k: math.hypot(corr[f"sin_{k}theta"], corr[f"cos_{k}theta"]) for k in (1, 2, 3, 4)}
    return {"torque_residual_correlation": corr, "periodic_strength_by_harmonic": harm, "torque_residual_rms_Nm": float(np.sqrt(np.mean(y * y))) if len(y) else float("nan")}


# --------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------


def run_diagnose(
    lab: Lab,
    test: int = 6,
    *,
    max_effects: int = 2,
    trials: int = DEFAULT_TRIALS,
    seed: int = 0,
    storage: str | None = None,
    fit_trials: int | None = None,
    candidates: Sequence[str] | None = None,
    progress: bool = True,
    log: Any = print,
) -> dict[str, Any]:
    """The whole loop; returns the report (see module docstring)."""
    t0 = time.perf_counter()
    fr = run_fit(lab, test, storage=storage, seed=seed, progress=progress, **({"trials": fit_trials} if fit_trials else {}))
    ref_model = fr.reference.config.model
    cases = prepare_cases(lab, model=ref_model, progress=progress)
    ref = next(c for c in cases if c.test == test)
    held = [c for c in cases if c.test != test]
    ref_check = reference_check(cases, test)
    log(reference_check_text(ref_check))
    current = Model(dict(fr.fitted))
    base_model = Model(dict(fr.fitted))
    log(f"base fit (study fit-test-{test}): slowing_torque_Nm = {fr.fitted['slowing_torque_Nm']:.4f}, alpha = {fr.fitted['alpha']:.4f}")
    held_m, _ = _losses(held, current)
    cur_held = heldout_loss(held_m)
    cur_bic = _bic_of(cases, current)
    _, base_results = _losses(cases, current)
    analysis_before = residual_analysis(cases, base_results, lab)
    names = list(candidates or EFFECTS)
    accepted: list[str] = []
    all_cands: list[dict[str, Any]] = []
    rounds = []
    for rnd in range(1, max_effects + 1):
        pool = [n for n in names if n not in accepted]
        if not pool:
            break
        # The round's baseline: the current model refitted with the same budget, so that a
        # candidate's evidence is what its effect adds, not a luckier optimiser run.
        null, _ = fit_candidate(ref, current, None, trials=trials, seed=seed, storage=storage, study_name=check_study_name(f"diagnose-test-{test}-r{rnd}-current"), progress=progress)
        hm, _ = _losses(held, null)
        null_held = heldout_loss(hm)
        if null_held < cur_held:
            current, cur_held = null, null_held
            cur_bic = _bic_of(cases, current)
        log(f"round {rnd}: current model refitted, held-out loss {cur_held:.4g}; testing {len(pool)} candidates")
        results: list[CandidateResult] = []
        analysis = residual_analysis(cases, _losses(cases, current)[1], lab) if rnd > 1 else analysis_before
        named = [n for n in pool if n != "data_driven_term"]
        ref_res = simulate(ref.config.replace(**current.changes()))
        # The round's null: the best model without a new effect that the round produced,
        # by held-out loss. Each candidate's fitted base with its effect switched off is one
        # (a candidate study that pins the slowing torque, say, is also a refit of the base);
        # judging against the strongest null keeps an optimiser's luck out of the evidence.
        null_h, null_bic, null_from = cur_held, cur_bic, "current model refitted"
        for name in named + (["data_driven_term"] if "data_driven_term" in pool else []):
            if name == "data_driven_term" and any(
                evidence_of(r.heldout_loss, null_h) >= ACCEPT_EVIDENCE and r.delta_bic + cur_bic - null_bic <= ACCEPT_DBIC for r in results
            ):
                log("  data_driven_term          skipped: a named effect clears the threshold")
                continue
            eq = None
            sname = check_study_name(f"diagnose-test-{test}-r{rnd}-{name}")
            if name == "data_driven_term":
                coeffs, eq = data_driven_coeffs(ref, ref_res, lab)
                seeded = Model(dict(current.base), {**current.effects, "data_driven_term": {"coeffs": coeffs}})
                cand, ref_loss = fit_candidate(ref, seeded, name, trials=max(trials // 2, 16), seed=seed, storage=storage, study_name=sname, progress=progress)
            else:
                fixed = {}
                if name == "angle_periodic_torque":
                    harm = analysis["periodic_strength_by_harmonic"]
                    fixed = {"harmonic_per_rev": float(max(harm, key=harm.get))}
                guess = initial_guess(ref, ref_res, lab, name, fixed)
                cand, ref_loss = fit_candidate(ref, current, name, trials=trials, seed=seed, storage=storage, study_name=sname, fixed=fixed, guess=guess, progress=progress)
            hm, _ = _losses(held, cand)
            h = heldout_loss(hm)
            b = _bic_of(cases, cand) - cur_bic  # relative to the current model for now
            off = Model(dict(cand.base), {k: v for k, v in cand.effects.items() if k != name})
            h_off = heldout_loss(_losses(held, off)[0])
            if h_off < null_h:
                null_h, null_bic, null_from = h_off, _bic_of(cases, off), f"{name} switched off"
            results.append(CandidateResult(name, cand, ref_loss, h, 0.0, b, equation=eq))
            log(f"  {name:24s} held-out loss {h:.4g} (its base alone {h_off:.4g})")
        log(f"  null: {null_from}, held-out loss {null_h:.4g}")
        for r in results:
            r.evidence = evidence_of(r.heldout_loss, null_h)
            r.delta_bic = r.delta_bic + cur_bic - null_bic
            log(f"  {r.name:24s} evidence {r.evidence:+.3f}  dBIC {r.delta_bic:+9.1f}")
        # the strongest candidate that clears both bars (or, if none does, the strongest)
        passing = [r for r in results if r.evidence >= ACCEPT_EVIDENCE and r.delta_bic <= ACCEPT_DBIC]
        best = max(passing or results, key=lambda r: r.evidence)
        ok = bool(passing)
        best.accepted = ok
        for r in results:
            d = r.as_report()
            d["round"] = rnd
            all_cands.append(d)
        rounds.append({"round": rnd, "heldout_loss_before": null_h, "null": null_from, "best": best.name, "accepted": ok})
        if not ok:
            log(f"  best candidate {best.name} does not clear the threshold (evidence >= {ACCEPT_EVIDENCE}, dBIC <= {ACCEPT_DBIC})")
            break
        accepted.append(best.name)
        current = best.model
        cur_held = best.heldout_loss
        cur_bic = _bic_of(cases, current)
        log(f"  accepted {best.name}: " + ", ".join(f"{k} = {v:.4g}" for k, v in current.effects[best.name].items() if not isinstance(v, dict)))
    if not accepted:
        log("no missing effect found")
        current = base_model  # nothing added: "after" is the base fit
    before_m, _ = _losses(cases, base_model)
    after_m, after_res = _losses(cases, current)
    rows = [
        {"test": c.test, "series": c.series, "before": {k: b[k] for k in METRICS}, "after": {k: a[k] for k in METRICS},
         "vert_torque_rms_Nm": {"before": b["vert_torque_rms_Nm"], "after": a["vert_torque_rms_Nm"]}}
        for c, b, a in zip(cases, before_m, after_m, strict=True)
    ]
    sb, sa = series_summary(rows, "before"), series_summary(rows, "after")
    return {
        "reference_test": test,
        "accepted": accepted,
        "message": None if accepted else "no missing effect found",
        "final_model": {"base": current.base, "effects": current.effects},
        "base_fit": fr.fitted,
        "candidates": all_cands,
        "rounds": rounds,
        "reference_check": ref_check,
        "thresholds": {"evidence": ACCEPT_EVIDENCE, "delta_bic": ACCEPT_DBIC},
        "residual_analysis": {"before": analysis_before, "after": residual_analysis(cases, after_res, lab)},
        "tests": rows,
        "summary": {s: {"before": sb[s], "after": sa[s]} for s in sb},
        "wall_time_s": time.perf_counter() - t0,
        "_cases": cases,
        "_models": (base_model, current),
    }


def diagnose_plots(rep: dict[str, Any], lab: Lab, outdir: Path) -> list[Path]:
    """Residuals before/after, torque against wrap angle for measured and both models, the
    evidence of each candidate, residual correlations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from capper_tune.plots import save_figure

    outdir.mkdir(parents=True, exist_ok=True)
    cases: list[Case] = rep["_cases"]
    base, final = rep["_models"]
    paths: list[Path] = []
    res_b = _run(cases, base)
    res_a = _run(cases, final)
    chans = [("torque_Nm", "rotational torque [Nm]"), ("wrap_deg", "wrap angle [deg]"), ("speed_rpm", "head speed [rpm]"),
             ("vert_torque_Nm", "vertical torque [Nm]"), ("height_mm", "vertical position [mm]")]
    fig, axs = plt.subplots(len(chans), 2, figsize=(13, 15), sharex="col")
    for j, (label, results) in enumerate((("before (base fit)", res_b), ("after (with accepted effects)", res_a))):
        for c, r in zip(cases, results, strict=True):
            if isinstance(r, Exception):
                continue
            cm, em = c.measured
            cs, _ = sim_comparison(r)
            m = (cm["t_s"] >= em.t_rot_start_s) & (cm["t_s"] <= em.t_stop_s + 0.05)
            t = cm["t_s"][m].to_numpy()
            for i, (col, yl) in enumerate(chans):
                d = np.interp(t, cs["t_s"], cs[col]) - cm[col][m].to_numpy()
                axs[i, j].plot(t - em.t_contact_s, d, lw=0.6, color="C0" if c.series == "low" else "C3", alpha=0.6)
                axs[i, j].set_ylabel(f"sim - meas\n{yl}", fontsize=8)
        axs[0, j].set_title(label)
        axs[-1, j].set_xlabel("time since contact [s] (blue: low series, red: high)")
    for ax in axs.flat:
        ax.grid(alpha=0.3)
    paths.append(save_figure(fig, outdir / "residuals_time.png", dpi=100))

    from capper_tune.metrics import torque_angle_curve

    show = [c for c in cases if c.test == rep["reference_test"]] + [c for c in cases if c.series != cases[0].series][:1]
    show += [c for c in cases if c.series == cases[0].series and c.test != rep["reference_test"]][:1]
    fig, axs = plt.subplots(1, len(show), figsize=(6 * len(show), 4.5))
    for ax, c in zip(np.atleast_1d(axs), show, strict=True):
        for lbl, results, style in (("measured", None, "k-"), ("base fit", res_b, "C0-"), ("with effects", res_a, "C1-")):
            if results is None:
                cf, ev = c.measured
            else:
                r = results[cases.index(c)]
                if isinstance(r, Exception):
                    continue
                cf, ev = sim_comparison(r)
            cur = torque_angle_curve(cf, ev)
            ax.plot(cur.index * 5.0 + 2.5, cur.to_numpy(), style, label=lbl, lw=1.2)
        ax.set_title(f"test {c.test} ({c.series})")
        ax.set_xlabel("wrap angle [deg]")
        ax.set_ylabel("rotational torque [Nm]")
        ax.grid(alpha=0.3)
        ax.legend()
    paths.append(save_figure(fig, outdir / "torque_vs_angle.png", dpi=110))

    fig, axs = plt.subplots(1, 2, figsize=(13, 4.5))
    cands = rep["candidates"]
    labels = [f"r{c['round']} {c['name']}" for c in cands]
    ev = [c["evidence"] for c in cands]
    colors = ["C2" if c["accepted"] else "C7" for c in cands]
    axs[0].barh(labels, ev, color=colors)
    axs[0].axvline(ACCEPT_EVIDENCE, color="r", ls="--", label=f"threshold {ACCEPT_EVIDENCE}")
    axs[0].set_xlabel("evidence: drop of the typical held-out loss")
    axs[0].legend()
    axs[1].barh(labels, [c["delta_bic"] for c in cands], color=colors)
    axs[1].axvline(ACCEPT_DBIC, color="r", ls="--", label=f"threshold {ACCEPT_DBIC}")
    axs[1].set_xlabel("delta BIC against the null, all tests")
    axs[1].set_xscale("symlog")
    axs[1].legend()
    paths.append(save_figure(fig, outdir / "evidence.png", dpi=110))

    corr = rep["residual_analysis"]["before"]["torque_residual_correlation"]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.barh(list(corr), list(corr.values()))
    ax.set_xlabel("correlation with the torque residual (base fit, all tests)")
    ax.grid(alpha=0.3)
    paths.append(save_figure(fig, outdir / "residual_correlations.png", dpi=110))
    return paths


def diagnose_command(a: argparse.Namespace) -> int:
    lab = load_lab(a.data)
    lab.plan.row(a.test)
    report_path = check_output(a.report or f"out/diagnose-test-{a.test}/report.json", [lab.root], "--report")
    plots_dir = Path(a.plots or f"out/diagnose-test-{a.test}/plots")
    check_output(plots_dir / "x.png", [lab.root], "--plots")
    if a.max_effects < 0:
        raise InputError("must be >= 0", key="--max-effects")
    rep = run_diagnose(lab, a.test, max_effects=a.max_effects, trials=a.trials or DEFAULT_TRIALS, seed=a.seed, storage=a.storage)
    _print_table(rep["tests"], rep["summary"])
    for p in diagnose_plots(rep, lab, plots_dir):
        print(f"wrote plot: {p}")
    out = {k: v for k, v in rep.items() if not k.startswith("_")}
    report_path.write_text(json.dumps(_clean(out), indent=2))
    print(f"wrote report: {report_path}")
    return 0
