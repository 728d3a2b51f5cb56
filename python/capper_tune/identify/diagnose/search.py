"""One candidate effect's optuna study: its search space with the base parameters,
the unit-cube map, and :func:`fit_candidate` (traced start, Sobol scans, CMA-ES).
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from collections.abc import Mapping

import numpy as np
import optuna
from cmaes import CMA

from capper_tune.identify.cases import Case
from capper_tune.identify.diagnose.scoring import BATCH, DIAG_SCALES, Model, diag_loss, diag_metrics
from capper_tune.identify.fit import FIT_PARAMS
from capper_tune.progress import advance_to, progress_bar
from capper_tune.publish import loss_metric_name, set_metric_names
from capper_tune.studies import open_study
from capper_tune.twin.effects import EFFECTS
from capper_tune.twin.sim import simulate_batch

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
#: every candidate study's metric name (optuna-dashboard shows it instead of "Objective 0")
DIAG_METRIC = loss_metric_name("diagnose", DIAG_SCALES)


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


def fit_candidate(ref: Case, model: Model, name: str | None, *, trials: int, seed: int, storage: str | None, study_name: str, fixed: Mapping[str, float] | None = None, guess: Mapping[str, float] | None = None, progress: bool = True, studies: list[optuna.Study] | None = None) -> tuple[Model, float]:
    """Fit ``name`` together with the base (and already accepted) parameters on the reference
    test; returns the best model and its reference loss (and appends the study to
    ``studies`` when given)."""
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
    set_metric_names(study, [DIAG_METRIC])
    study.set_user_attr("kind", "diagnose")
    study.set_user_attr("candidate", name or "current model refitted")
    if studies is not None:
        studies.append(study)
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
    bar = progress_bar(total=trials, initial=done, desc=f"  {name or 'refit current model'}", unit="trial", enabled=progress, leave=False)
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
            t.set_user_attr("log10_loss", math.log10(max(v, 1e-12)))  # a missing event costs 1e4
            study.tell(t, v)
            vals.append((x, v))
        advance_to(bar, min(n_done(), trials))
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
