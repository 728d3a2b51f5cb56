"""``capper-tune diagnose --tests SPEC``: the campaign diagnose. Which physical effects does
the whole campaign show, held out test by test?

The model is the campaign fit of :mod:`capper_tune.identify.campaign` (the slowing torque,
the engagement offset and every effect shared by all the tests; each cap sample its own
alpha_i from a population N(alpha_mean, alpha_sd)), with effects of the library
(:data:`capper_tune.twin.effects.EFFECTS`) added one at a time, greedily:

1. **The base fit**: no effects, the coarse-then-fine alpha profile
   (:meth:`~capper_tune.identify.campaign.CampaignFit.profile`). Its alpha_i are the
   centres of every later fit's local alpha grid
   (:meth:`~capper_tune.identify.campaign.CampaignFit.profile_local`; a model that adds an
   effect moves each alpha_i, the grid follows it past its edges).
2. **Screening** (each round): every candidate effect not yet in the model (with its
   ``requires`` when the model lacks them) is fitted on all the tests together with the
   model's effects, warm started from the model's optimum (after round 1, the accepted
   model's fit after the line searches of step 4a, :func:`~capper_tune.identify.polish.polish_full`;
   the candidate's parameters
   traced from the residuals, :meth:`_Search.traced_point`, there also at slowing torques
   of :data:`SLOWING_LINE` times the model's and at the recipe's, and at three points of
   their range, then a Sobol stage, the slowing torque alone searched from the traced point
   (:func:`~capper_tune.identify.campaign._line_search`, over the span of those slowing
   torques), Nelder-Mead, and last the model's optimum with the new
   effect off, :func:`_off_point`, so that a candidate is never scored worse than the
   model it extends). Its score is the BIC over all tests:
   Delta BIC = (V_cand - V_model) / kappa + p ln(5 n), V the joint -2 log posterior at the
   optimum (the loss's scales taken as standard deviations), kappa the model's
   overdispersion (:func:`~capper_tune.identify.campaign.dispersion`), p the candidate's
   parameters, 5 n the loss terms. The loss of a test is the fit's three terms (final
   angle, closure time, torque-angle RMS over 2 deg, 5 ms, 0.05 Nm) plus the vertical
   torque residual's RMS over 0.03 Nm (where an axial force shows) and the mean torque
   error of the free spin before contact over 0.01 Nm (where a friction whenever the
   spindle turns shows, apart from the load, at each series' own speed)
   (:func:`diagnose_loss`).
3. **Acceptance by cross-validation over tests**: the candidates with Delta BIC < 0, best
   first (at most :data:`CV_TRIES` identifiable ones a round, and :data:`CV_MAX` in all:
   one found not identifiable does not use up a try), are refitted in K folds by test, each fold
   without its own tests (started from the model's fit of the same fold, never from the
   full fit; local alpha grids around the training tests' alpha_i). Each held-out test is predicted at its fold's alpha_mean,
   never its own alpha_i. A candidate is accepted when its typical held-out loss is lower
   than the model's, and every one of its parameters is identifiable.
4. **Uncertainty of every parameter**: a delete-a-fold jackknife over tests. The K fold
   refits of the cross-validation are K estimates theta_k, each without one fold's
   tests; var = (K - 1) / K sum (theta_k - mean)^2, the 95 % interval theta_hat +-
   t(0.975, K - 1) sd (log parameters on their log), and the correlation matrix from the
   same covariance. A parameter whose interval reaches its search bound (within 2 % of the
   range) is not identifiable, and its effect is not accepted on its strength. The spread
   holds the optimiser's own scatter too (each fold is a search of a few dozen trials).
4a. **The last search stage** (after the rounds, :mod:`capper_tune.identify.polish`): line
   searches from the final model's optimum and each of its folds', each on its own
   objective (the engagement offset on a grid, the slowing torque and each effect
   parameter searched at each grid point, then each parameter's line, in cycles); a fold that moves predicts its held-out
   tests again. Then the final model takes the best of its point and the folds' optima,
   scored on all the tests (:func:`~capper_tune.identify.screening.best_of_folds`).
5. **The predictions with intervals**: each held-out test's 90 % interval of the final
   wrap angle and the closure time is the 5-95 % range of its predictive mixture
   (:mod:`capper_tune.identify.predictive`): the shared parameters drawn from the
   jackknife normal around the fold's optimum and importance-weighted by the fold's
   quasi-likelihood, alpha from the population profiled at each draw, and the model's
   discrepancy, its variance estimated on the other folds' held-out errors.

The greedy search is the method; its cost is about ``(1 + rounds x candidates + (rounds + 1)
x folds)`` campaign fits of a few dozen trials, each trial one batch of the core over all
the tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from capper_tune.errors import InputError
from capper_tune.identify import predictive
from capper_tune.identify.campaign import (
    LINE_TRIALS,
    FitOutcome,
    _with_settings,
    assign_folds,
    dispersion,
    fit_campaign,
    space_for,
    spin_term,
    vert_term,
)
from capper_tune.identify.campaign_plots import campaign_plots
from capper_tune.identify.campaign_report import _changes, _dmetrics, build_report, print_summary
from capper_tune.identify.campaign_run import (
    _clean,
    _full_runs,
    campaign_cases,
    check_folds,
    resolve_folds,
    tester_mean_prior,
)
from capper_tune.identify.cases import Case, fit_loss
from capper_tune.identify.jackknife import Jackknife
from capper_tune.identify.polish import polish_final, polish_full
from capper_tune.identify.screening import best_of_folds, rescore
from capper_tune.identify.screening import best_point as _best_point
from capper_tune.identify.screening import line_start as _line
from capper_tune.identify.screening import n_effect_dims as _n_effect_dims
from capper_tune.identify.screening import off_point as _off_point
from capper_tune.identify.screening import warm_points as _warm_points
from capper_tune.identify.testspec import parse_tests, spec_label
from capper_tune.io.campaign import Lab, load_lab
from capper_tune.paths import check_output, check_study_name, write_text
from capper_tune.publish import artifact_dir

__all__ = ["DEFAULT_CANDIDATES", "run_campaign_diagnose", "campaign_diagnose_command"]

#: the candidates, in the order they are tried (those of the library that exist).
#: ``compression_friction`` is not among them (``--candidates`` takes it): on the lab it
#: scored best in round 1 but its preload was not identifiable, and on
#: ../shared/campaigns/topload it took one of the round's CV_TRIES from ``axial_load``
#: (README, "Campaign diagnose"). ``thread_speed_weakening`` is (session 26): session 12
#: left it out after round 2 fitted it at s = 0.025 on the lab, from the round-1 fit's
#: point; from session 25's final model's point, a coordinate search with it reached
#: -130 against -86 without it, so the rounds now screen from the accepted model's
#: line-searched point (:func:`polish_full`).
DEFAULT_CANDIDATES = (
    "axial_load", "top_load_friction", "viscous_friction", "engaged_viscous_friction", "coulomb_friction", "stribeck_friction",
    "engaged_friction",
    "angle_periodic_torque", "engagement_periodic_torque", "slowing_latency", "torque_constant_scale", "inertia_scale",
    "thread_speed_weakening",
)
#: trials of the base fit; of a fit with effects: BASE + PER_DIM per effect parameter
BASE_TRIALS = 30
TRIALS_BASE = 14
TRIALS_PER_DIM = 6
#: trials of a base model's fold (Sobol stage FOLD_EXPLORE, then Nelder-Mead); a fold of a
#: model with effects has the full fit's budget
FOLD_BASE = 20
FOLD_EXPLORE = 8
#: a fold of a model with effects searches this many times the full fit's budget (its
#: optimum is one of the jackknife's estimates, which decide identifiability)
FOLD_BUDGET_FACTOR = 1
#: rounds of the greedy search, candidates cross-validated per round at most
DEFAULT_ROUNDS = 2
CV_TRIES = 2
#: candidates cross-validated per round at most, counting those found not identifiable
#: (which do not take one of the CV_TRIES: the search goes on down the list past them)
CV_MAX = 4
#: the fewest parameter draws per fold the intervals take (``--interval-draws``)
MIN_DRAWS = 4
#: the version of the diagnose loss (part of every study's key)
LOSS_VERSION = "fit3+vert+spin"
#: the version of the search's points (part of every study's key): "+off-last", the
#: model's own optimum (the new effect off, :func:`_off_point`) is evaluated after the
#: search (first, it was the Nelder-Mead's start wherever the other start points scored
#: worse, and the search stayed by it: on ``../shared/campaigns/viscous`` b = 0.0004
#: against 0.0039 without it)
SEARCH_VERSION = "+off-last+load-traced+slowing-line+recipe+slowing-brent+polished-rounds"
#: the traced start point is also tried at these multiples of its slowing torque, and at
#: the recipe's (:meth:`_Search.traced_point`; on ``../shared/campaigns/ripple`` the
#: engagement-locked ripple lowered the loss only with the slowing torque moved with it,
#: from 0.76 to 0.68 Nm; on ``viscous`` the traced drag, 0.0083 Nm s/rad against a planted
#: 0.008, scored 109,000 at the base model's 0.38 Nm and its multiples)
SLOWING_LINE = (0.9, 1.1)
#: trials of the traced point's slowing-torque line: its multiples and the recipe's
SLOWING_TRIALS = len(SLOWING_LINE) + 1
#: a fold's search failed where another fold's optimum beats its own on its own objective
#: by more than this many times ln(5 n) per new parameter (:meth:`_Search._mend_failed_folds`)
FOLD_FAILURE_MARGIN = 1.0
#: trials added to a candidate's budget for that point
OFF_TRIALS = 1
#: what ``--tester-prior`` adds to the loss's version (its studies are other studies)
TESTER_PRIOR_VERSION = "+mean-prior+nominal-start+two-grids"
#: trials added to each candidate's budget by ``--tester-prior`` (its second traced start point)
TESTER_PRIOR_TRIALS = 2


def diagnose_loss(m: Mapping[str, float]) -> float:
    """One test's diagnose loss: the fit loss's three terms plus the vertical channel's
    (:func:`~capper_tune.identify.campaign.vert_term`) and the free spin's
    (:func:`~capper_tune.identify.campaign.spin_term`)."""
    return fit_loss(m) + vert_term(m.get("vert_torque_rms_Nm", float("nan"))) + spin_term(m.get("free_spin_torque_error_Nm", float("nan")))


def _typical(ms: Sequence[Mapping[str, float]]) -> float:
    """The typical diagnose loss of a set of tests: geometric mean of (1 + L) minus 1 (one
    test far off, or a failed run, does not swamp the rest)."""
    return float(np.expm1(np.mean([math.log1p(min(diagnose_loss(m), 1e8)) for m in ms])))


def _candidates(names: Sequence[str] | None) -> list[str]:
    from capper_tune.twin.effects import EFFECTS

    if names is None:
        return [c for c in DEFAULT_CANDIDATES if c in EFFECTS]
    bad = [c for c in names if c not in EFFECTS or c == "data_driven_term"]
    if bad:
        raise InputError(f"unknown effect(s) {', '.join(bad)}; known: {', '.join(e for e in EFFECTS if e != 'data_driven_term')}", key="--candidates")
    return list(names)


def _requires(name: str) -> tuple[str, ...]:
    from capper_tune.twin.effects import EFFECTS

    return tuple(getattr(EFFECTS[name], "requires", ()) or ())


class _Search:
    """The state of one campaign diagnose: the cases, the folds, the fits."""

    def __init__(self, lab: Lab, cases: list[Case], folds: int, prior_cv: float, storage: str | None, name: str, seed: int,
                 fidelity: str, progress: bool, trials: int | None, log: Any, tester_prior: bool = False,
                 draws: int = predictive.N_DRAWS) -> None:
        self.lab, self.cases, self.folds, self.prior_cv = lab, cases, folds, prior_cv
        self.draws = draws
        # --tester-prior: the tester's prior on alpha_mean, the nominal start point and the
        # alpha grid around the prior's mean (off: the search as before, None throughout)
        self.mean_prior = tester_mean_prior(lab, prior_cv) if tester_prior else None
        self.storage, self.name, self.seed, self.fidelity, self.progress, self.log = storage, name, seed, fidelity, progress, log
        self.trials = trials
        self.fold_of = assign_folds(cases, folds)
        self.n_obs = 5 * len(cases)
        # the studies are keyed by what defines them (the tests as measured and aligned, the
        # budget, the loss), so a stored one is resumed only by the same search, never
        # reused for another campaign in the same storage
        key = json.dumps([LOSS_VERSION + SEARCH_VERSION + (TESTER_PRIOR_VERSION if tester_prior else ""), str(lab.root.resolve()), [(c.test, c.alignment.engagement_angle_rad, c.measured[1].final_wrap_deg)
                          for c in cases], folds, seed, fidelity, trials], default=str)
        self.key = hashlib.sha1(key.encode()).hexdigest()[:8]

    def _budget(self, space: Mapping[str, Any], fold: bool = False) -> int:
        d = _n_effect_dims(space)
        if fold and d == 0:
            return self.trials if self.trials is not None else FOLD_BASE
        base = self.trials if self.trials is not None else (BASE_TRIALS if d == 0 else TRIALS_BASE + OFF_TRIALS + SLOWING_TRIALS + (TESTER_PRIOR_TRIALS if self.mean_prior else 0))
        return (base + TRIALS_PER_DIM * d) * (FOLD_BUDGET_FACTOR if fold else 1)

    def traced_point(self, full: FitOutcome, group: Sequence[str], space: Mapping[str, tuple], tester: bool = False) -> list[dict[str, float]]:
        """A start point for the group's new effect traced from the residuals of the current
        model (:func:`capper_tune.identify.diagnose.residuals.initial_guess`, a linear
        regression of each test's measured torque on the effect's signature, at the test's
        own alpha_i): the median over the tests of each parameter. A periodic effect is
        traced at each whole harmonic of its range and the harmonic with the largest median
        amplitude kept, its phase the circular mean (the harmonic and the phase make the
        loss multimodal, which a few dozen trials from fixed points miss). Empty when the
        effect has no linear signature.

        ``tester``: the second hypothesis, the nominal machine: each cap as the tester
        curves say (alpha at the prior's mean, not regressed), on the detector's own
        engagement (offset 0), with the slowing torque set in the recipe, so that every
        torque beyond alpha f is the effect's. Where the current model's alphas, offset
        and slowing torque have taken up the missing torque (along the loss's ridge in
        alpha and offset), the first start point traces only what is left of the effect;
        the search starts from both and keeps the better."""
        from capper_tune.identify.diagnose.residuals import initial_guess

        name = group[-1]
        res = _full_runs(full.cases, [_changes(full.shared, a) for a in full.profile.alpha], self.fidelity)
        ok = [(c, r) for c, r in zip(full.cases, res, strict=True) if not isinstance(r, Exception)]

        def traced(fixed: Mapping[str, float]) -> list[dict[str, float]]:
            out = []
            for c, r in ok:
                g = initial_guess(c, r, self.lab, name, fixed, alpha_fixed=self.mean_prior[0] if tester and self.mean_prior else None,
                                  load_torque=True)
                if g:
                    out.append(g)
            return out

        key_h = f"{name}.harmonic_per_rev"
        if key_h in space:
            lo, hi = int(math.ceil(space[key_h][0])), int(math.floor(space[key_h][1]))
            best: tuple[float, int, list[dict[str, float]]] | None = None
            for k in range(lo, hi + 1):
                gs = traced({"harmonic_per_rev": float(k)})
                if gs:
                    amp = float(np.median([g.get(f"{name}.amplitude_Nm", 0.0) for g in gs]))
                    if best is None or amp > best[0]:
                        best = (amp, k, gs)
            if best is None:
                return []
            _, k, gs = best
            ph = [g[f"{name}.phase_rad"] for g in gs if f"{name}.phase_rad" in g]
            point = {key: float(np.median([g[key] for g in gs if key in g])) for key in gs[0] if key.startswith(f"{name}.")}
            point[key_h] = float(k)
            if ph:
                point[f"{name}.phase_rad"] = math.atan2(float(np.mean(np.sin(ph))), float(np.mean(np.cos(ph))))
        else:
            gs = traced({})
            if not gs:
                return []
            keys = {k for g in gs for k in g if not k.startswith("base.")}
            point = {key: float(np.median([g[key] for g in gs if key in g])) for key in keys}
        out = dict(full.shared)
        if tester:
            out["engagement_offset_deg"] = 0.0
            out["slowing_torque_Nm"] = float(np.median([c.config.recipe.slowing_torque_Nm for c in full.cases]))
        for key, v in point.items():
            if key in space and math.isfinite(v):
                out[key] = float(np.clip(v, float(space[key][0]), float(space[key][1])))
        for key in space:
            out.setdefault(key, _warm_points(full.shared, space)[0][key])
        if tester or "slowing_torque_Nm" not in space:
            return [out]
        # the traced effect changes the motor torque the slowing trigger sees (a ripple's
        # crest, a friction's offset), so the model's slowing torque no longer fires where
        # the traces slow down: the same point at slowing torques either side of it, and at
        # the recipe's own (where the model's had moved far to stand in for the effect)
        lo, hi = float(space["slowing_torque_Nm"][0]), float(space["slowing_torque_Nm"][1])
        recipe = float(np.median([c.config.recipe.slowing_torque_Nm for c in full.cases]))
        line = [out["slowing_torque_Nm"] * f for f in SLOWING_LINE] + [recipe]
        return [out] + [{**out, "slowing_torque_Nm": float(np.clip(v, lo, hi))} for v in line]

    def nominal_point(self, full: FitOutcome, group: Sequence[str], space: Mapping[str, tuple]) -> list[dict[str, float]]:
        """The second traced start point (``traced_point(tester=True)``), with ``--tester-prior`` only."""
        return self.traced_point(full, group, space, tester=True) if self.mean_prior else []

    def label(self, model: Sequence[str]) -> str:
        return ("__".join(model) if model else "base") + f"-{self.key}"

    def fit_full(self, model: Sequence[str], warm: Sequence[Mapping[str, float]] = (), centers: Sequence[float] | None = None,
                 last: Sequence[Mapping[str, float]] = (), traced: Sequence[Mapping[str, float]] = ()) -> FitOutcome:
        space = space_for(model)
        start, bracket = _line(traced)
        return fit_campaign(self.lab, self.cases, trials=self._budget(space) + (LINE_TRIALS if start else 0), prior_cv=self.prior_cv,
                            storage=self.storage, line=start, line_bracket=bracket,
                            study_name=check_study_name(f"{self.name}-{self.label(model)}"), seed=self.seed, fidelity=self.fidelity,
                            progress=self.progress, desc=f"fit {'+'.join(model) or 'base'}", space=space, warm=warm, centers=centers,
                            explore=4 if warm else None, kind="diagnose-tests", vert=True, mean_prior=self.mean_prior, last=last)

    def cv(self, model: Sequence[str], full: FitOutcome, prev: Sequence[FitOutcome] | None = None, group: Sequence[str] = (),
           kappa: float = 1.0) -> tuple[dict[int, dict[str, Any]], list[dict[str, Any]], list[FitOutcome]]:
        """K-fold predictions of ``model`` at each fold's alpha_mean; also the per-fold rows
        and the fold fits.

        Each fold is a fit of its own without its tests, never started from the full fit
        (whose optimum has seen them): the base model's folds from a Sobol stage, a model
        with new effects (``group``) from the previous model's fit of the same fold
        (``prev``) with the new parameters traced from the fold's own tests
        (:meth:`traced_point`) and at the warm points of :func:`_warm_points`, the budget
        of the full fit. Only the alpha grid's centres come from the full fit (where each test's
        alpha is looked for; the profile extends past a grid's edge)."""
        space = space_for(model)
        alpha_of = {c.test: float(a) for c, a in zip(self.cases, full.profile.alpha, strict=True)}
        pred: dict[int, dict[str, Any]] = {}
        per_fold = []
        fits: list[FitOutcome] = []
        for k in range(self.folds):
            train = [c for c in self.cases if self.fold_of[c.test] != k]
            held = [c for c in self.cases if self.fold_of[c.test] == k]
            warm, line = [], []
            if prev is not None:
                line = self.traced_point(prev[k], group, space) if group else []
                warm = line + (self.nominal_point(prev[k], group, space) if group else []) + _warm_points(prev[k].shared, space)
            start, bracket = _line(line)
            fo = fit_campaign(self.lab, train, trials=self._budget(space, fold=True) + (LINE_TRIALS if start else 0), prior_cv=self.prior_cv,
                              storage=self.storage, line=start, line_bracket=bracket,
                              study_name=check_study_name(f"{self.name}-{self.label(model)}-fold{k + 1}of{self.folds}"), seed=self.seed,
                              fidelity=self.fidelity, progress=self.progress, desc=f"{'+'.join(model) or 'base'} fold {k + 1}/{self.folds}",
                              space=space, warm=warm, centers=[alpha_of[c.test] for c in train], explore=4 if warm else FOLD_EXPLORE,
                              kind="diagnose-tests", vert=True, mean_prior=self.mean_prior,
                              last=_off_point(prev[k].shared, space) if prev is not None else ())
            for c, m in zip(held, self.predict(held, fo.settings, fo.shared, fo.profile.mean), strict=True):
                pred[c.test] = {"after": m}
            per_fold.append({"fold": k + 1, "held_out": [c.test for c in held], **fo.shared, "alpha_mean": fo.profile.mean,
                             "alpha_sd": fo.profile.sd, "settings": dict(fo.settings)})
            fits.append(fo)
        if prev is not None and group:
            self._mend_failed_folds(fits, per_fold, group, alpha_of, kappa)
        return pred, per_fold, fits

    def fold_best_points(self, model: Sequence[str], group: Sequence[str], fo_g: FitOutcome, fits: list[FitOutcome],
                         pred: dict[int, dict[str, Any]], per_fold: list[dict[str, Any]], kappa: float,
                         cur_cv: float) -> tuple[dict[int, dict[str, Any]], list[dict[str, Any]], list[FitOutcome], float]:
        """The folds' analogue of :func:`_best_point`: the search whose optimum, its effect
        taken out, scored the model best on all the tests (``group``, fitted as ``fo_g``)
        is run in each fold too (:meth:`cv`: without the fold's tests, from the model's fit
        of that fold), and where that fold optimum, its effect taken out, scores the
        fold's own objective better than the model's fold fit, it becomes the fold's fit:
        its held-out tests are predicted again from it, at its alpha_mean. Nothing of the
        held-out tests enters a fold's search, so the predictions stay cross-validated.
        Returns the predictions, the per-fold rows, the fold fits and the typical held-out
        loss."""
        from capper_tune.identify.campaign import CampaignFit

        sp_m = space_for(model)
        _p, _f, fits_g = self.cv([*model, *group], fo_g, prev=fits, group=group, kappa=kappa)
        alpha_of = {c.test: float(a) for c, a in zip(self.cases, fo_g.profile.alpha, strict=True)}
        pred = {t: dict(v) for t, v in pred.items()}  # new entries: the intervals are written into them later
        per_fold, fits = list(per_fold), list(fits)
        moved = []
        for k, (own, other) in enumerate(zip(fits, fits_g, strict=True)):
            train = [c for c in self.cases if self.fold_of[c.test] != k]
            cf = CampaignFit(own.cases, self.prior_cv, self.fidelity, centers=[alpha_of[c.test] for c in train], vert=True,
                             mean_prior=self.mean_prior)
            v_own = cf.profile(own.shared)
            point = {key: other.shared[key] for key in sp_m}
            v_new = cf.profile(point)
            if not v_new.value < v_own.value:
                continue
            moved.append(f"fold {k + 1} {v_own.value:.4g} -> {v_new.value:.4g}")
            fits[k] = dataclasses.replace(own, shared=point, profile=v_new, jackknife_shared=None)
            held = [c for c in self.cases if self.fold_of[c.test] == k]
            for c, m in zip(held, self.predict(held, own.settings, point, v_new.mean), strict=True):
                pred[c.test] = {"after": m}
            per_fold[k] = {"fold": k + 1, "held_out": [c.test for c in held], **point, "alpha_mean": v_new.mean, "alpha_sd": v_new.sd,
                           "best_point_of": "+".join(group), "settings": dict(own.settings)}
        h = self.heldout(pred)
        self.log(f"folds: {'+'.join(group)}'s fold searches with its effect out: " + (", ".join(moved) or "no fold improved")
                 + f"; typical held-out loss {cur_cv:.4g} -> {h:.4g}")
        return pred, per_fold, fits, h

    def _mend_failed_folds(self, fits: list[FitOutcome], per_fold: list[dict[str, Any]], group: Sequence[str], alpha_of: Mapping[int, float],
                           kappa: float = 1.0) -> None:
        """The jackknife's estimate of a fold whose search failed.

        Each fold's optimum is evaluated on every other fold's own objective. Where another
        fold's optimum scores better on fold k's objective than fold k's own optimum by more
        than the model's dispersion ``kappa`` times :data:`FOLD_FAILURE_MARGIN` ln(5 n) per
        new parameter (at least two: what the screening would count as evidence), fold
        k's search stopped in a worse basin: its optimum is not its objective's, and the
        spread it adds is the search's, not the data's. The jackknife then takes the best
        of those optima as fold k's estimate (``jackknife_shared``); its held-out
        predictions keep its own optimum (the other folds have seen its tests). Only a
        minority of the folds is mended, each from a fold that is not itself mended: where
        most folds lose to one, the search disagrees with itself everywhere, and the
        folds' spread stands (on ``../shared/campaigns/viscous`` four folds of five lost to
        fold 2 by 2-15 % of their value: mended, the intervals had zero width).
        Measured on ``../shared/campaigns/ripple`` (engagement-locked ripple): four folds
        within -4.3 to +6.3 of each other's optima on their own objectives, fold 4 worse
        by 31.9 to 37.4 (it stopped at 1.3 per rev where the others found 4)."""
        from capper_tune.identify.campaign import CampaignFit

        margin = kappa * FOLD_FAILURE_MARGIN * max(_n_effect_dims(space_for(group)), 2) * math.log(self.n_obs)
        failed: dict[int, tuple[float, int, float]] = {}
        for k, fo in enumerate(fits):
            train = [c for c in self.cases if self.fold_of[c.test] != k]
            cf = CampaignFit(fo.cases, self.prior_cv, self.fidelity, centers=[alpha_of[c.test] for c in train], vert=True,
                             mean_prior=self.mean_prior)
            own = cf.profile(fo.shared).value
            best_v, best_j = min((cf.profile(fits[j].shared).value, j) for j in range(len(fits)) if j != k)
            if best_v < own - margin:
                failed[k] = (best_v, best_j, own)
        if not failed or 2 * len(failed) >= len(fits) or any(j in failed for _v, j, _o in failed.values()):
            if failed:
                self.log(f"  folds {', '.join(str(k + 1) for k in sorted(failed))} lose to another fold's optimum on their own objectives "
                         f"by more than {margin:.3g}: not a minority, the jackknife keeps each fold's own optimum")
            return
        for k, (best_v, best_j, own) in failed.items():
            fits[k] = dataclasses.replace(fits[k], jackknife_shared=dict(fits[best_j].shared))
            per_fold[k]["jackknife_point"] = {"fold": best_j + 1, "own_value": own, "value": best_v}
            self.log(f"  fold {k + 1}: fold {best_j + 1}'s optimum scores {best_v:.4g} on its objective against its own {own:.4g}: "
                     "a search failure; the jackknife takes that point")

    def intervals(self, model: Sequence[str], full: FitOutcome, fits: Sequence[FitOutcome], pred: dict[int, dict[str, Any]],
                  kappa: float) -> tuple[Jackknife, list[dict[str, Any]]]:
        """Add each held-out test's 90 % intervals to ``pred`` (module docstring, item 5;
        :mod:`capper_tune.identify.predictive`); returns the jackknife and, per fold, the
        draws' effective sample size and the discrepancy sds."""
        space = space_for(model)
        jk = Jackknife.of(full, fits, space)
        outcomes: dict[int, Any] = {}
        draws = []
        for k, fo in enumerate(fits):
            rng = np.random.default_rng(self.seed + k)
            held = _with_settings([c for c in self.cases if self.fold_of[c.test] == k], fo.settings)
            fd = predictive.weighted_draws(fo, jk, space, self.prior_cv, self.fidelity, kappa, self.draws, rng, self.mean_prior)
            draws.append(fd)
            outcomes.update(predictive.draw_outcomes(held, fd, self.fidelity, rng))
        iv, sds = predictive.fold_intervals(outcomes, {t: pred[t]["after"] for t in outcomes}, self.fold_of)
        for t, v in iv.items():
            pred[t]["interval90"] = v
        return jk, predictive.fold_summary(draws, sds)

    def predict(self, held: Sequence[Case], settings: Mapping[str, float], point: Mapping[str, float], mean: float
                ) -> list[dict[str, float]]:
        """The metrics of each held-out test (:func:`_dmetrics`) predicted from ``point`` at
        alpha = ``mean``, with a fold's drive ``settings``."""
        res = _full_runs(_with_settings(held, settings), [_changes(point, mean) for _ in held], self.fidelity)
        return [_dmetrics(c, r) for c, r in zip(held, res, strict=True)]

    def heldout(self, pred: Mapping[int, Mapping[str, Any]]) -> float:
        return _typical([pred[c.test]["after"] for c in self.cases])


def run_campaign_diagnose(lab: Lab, spec: str, *, candidates: Sequence[str] | None = None, trials: int | None = None, folds: int | None = None,
                          rounds: int = DEFAULT_ROUNDS, storage: str | None = None, study: str | None = None, seed: int = 0,
                          fidelity: str = "averaged", progress: bool = True, log: Any = print, tester_prior: bool = False,
                          draws: int = predictive.N_DRAWS) -> dict[str, Any]:
    """The campaign diagnose (see the module docstring); returns the report. ``tester_prior``
    (``--tester-prior``): the tester curves' prior on alpha_mean (:func:`tester_mean_prior`),
    with the nominal start point and the alpha grid around the prior's mean. ``draws``
    (``--interval-draws``): the parameter draws per fold of the 90 % intervals (they
    change the intervals only, never the search, the accepted effects or the fits).
    ``folds``: K (None: :func:`~capper_tune.identify.campaign_run.resolve_folds`)."""
    t0 = time.perf_counter()
    tests = parse_tests(spec, lab.plan.tests)
    cands = _candidates(candidates)
    if trials is not None and trials < 2:
        raise InputError("must be >= 2", key="--trials")
    if rounds < 0:
        raise InputError("must be >= 0", key="--rounds")
    if draws < MIN_DRAWS:
        raise InputError(f"must be >= {MIN_DRAWS}, got {draws}", key="--interval-draws")
    name = check_study_name(study or f"diagnose-tests-{spec_label(spec)}")
    check_folds(folds, tests)
    cases, left_out, prior_cv = campaign_cases(lab, tests, progress=progress, log=log, need=max(3, folds or 0), what="the campaign diagnose")
    folds = resolve_folds(folds, len(cases), log)
    s = _Search(lab, cases, folds, prior_cv, storage, name, seed, fidelity, progress, trials, log, tester_prior=tester_prior, draws=draws)
    log(f"campaign diagnose of {len(cases)} tests, {folds} folds, up to {rounds} effects from: {', '.join(cands)}")

    model: list[str] = []
    full = s.fit_full(model)
    kappa = dispersion(full.profile.loss, len(full.shared), terms=5)
    base_full = full
    pred_base, folds_base, fits_base = s.cv(model, full)
    cur_cv = s.heldout(pred_base)
    centers = list(full.profile.alpha)
    # the model's value on the local grids the candidates are profiled on
    from capper_tune.identify.campaign import CampaignFit

    def local_profile(fo: FitOutcome, cen: Sequence[float]) -> Any:
        return CampaignFit(fo.cases, prior_cv, fidelity, centers=cen, vert=True, mean_prior=s.mean_prior).profile(fo.shared)

    def local_value(fo: FitOutcome, cen: Sequence[float]) -> float:
        return float(local_profile(fo, cen).value)

    cur_value = local_value(full, centers)
    log(f"base: value {cur_value:.4g}, dispersion {kappa:.3g}, typical held-out loss {cur_cv:.4g}")
    history: list[dict[str, Any]] = []
    best_info: dict[str, Any] | None = None  # where the final model's point comes from, if not its own fit
    pred, per_fold, fits = pred_base, folds_base, fits_base
    for rnd in range(rounds):
        # an effect whose requires the model lacks is tried with them (top_load_friction
        # with axial_load); the requires alone are candidates of their own, so the effect
        # must earn its parameters' penalty on top of them
        open_c = [c for c in cands if c not in model]
        if not open_c:
            break
        screened = []
        for c in open_c:
            group = [r for r in _requires(c) if r not in model] + [c]
            sp_g = space_for(model + group)
            traced = s.traced_point(full, group, sp_g)
            warm = traced + s.nominal_point(full, group, sp_g) + _warm_points(full.shared, sp_g)
            fo = s.fit_full(model + group, warm=warm, centers=centers, last=_off_point(full.shared, sp_g), traced=traced)
            p_new = _n_effect_dims(space_for(group))
            dbic = (fo.profile.value - cur_value) / kappa + p_new * math.log(s.n_obs)
            row = {"round": rnd + 1, "effect": c, "with": group[:-1], "value": fo.profile.value, "delta_bic": dbic, "identifiable": None,
                   "params": {k: v for k, v in fo.shared.items() if k.split(".", 1)[0] in group},
                   "alpha_mean": fo.profile.mean, "alpha_sd": fo.profile.sd, "heldout_loss": None, "accepted": False}
            screened.append((dbic, group, fo, row))
            history.append(row)
            log(f"round {rnd + 1}: {'+'.join(group)}: Delta BIC {dbic:+.2f}, params " + ", ".join(f"{k} = {v:.4g}" for k, v in row["params"].items()))
        sp_m = space_for(model)
        ref_value = rescore(screened, cur_value, kappa, s.n_obs,
                            lambda fo, sp_m=sp_m, cen=centers: local_value(dataclasses.replace(fo, shared={k: fo.shared[k] for k in sp_m}), cen))
        if ref_value < cur_value:
            log(f"round {rnd + 1}: the model's value {cur_value:.4g} improved to {ref_value:.4g} by a candidate's search with its effect out; "
                "Delta BIC against that point: " + ", ".join(f"{'+'.join(g)} {r['delta_bic']:+.2f}" for _d, g, _f, r in screened))
        screened.sort(key=lambda x: x[0])
        accepted = None
        tried = 0  # the identifiable candidates cross-validated this round
        for n_cv, (_dbic, group, fo, row) in enumerate(x for x in screened if x[0] < 0):
            if tried >= CV_TRIES or n_cv >= CV_MAX:
                break
            c = group[-1]
            p_c, f_c, fits_c = s.cv(model + group, fo, prev=fits, group=group, kappa=kappa)
            h = s.heldout(p_c)
            unc = Jackknife.of(fo, fits_c, space_for(model + group)).intervals(space_for(model + group))
            row["identifiable"] = all(u["identifiable"] for k, u in unc.items() if k.split(".", 1)[0] in group)
            row["intervals"] = {k: [u["lo95"], u["hi95"]] for k, u in unc.items() if k.split(".", 1)[0] in group}
            row["heldout_loss"] = h
            tried += bool(row["identifiable"])
            ok = h < cur_cv and row["identifiable"]
            log(f"round {rnd + 1}: {c}: typical held-out loss {h:.4g} against {cur_cv:.4g}"
                + ("" if row["identifiable"] else ", not identifiable") + ": " + ("accepted" if ok else "rejected"))
            if ok:
                row["accepted"] = True
                accepted = (group, fo, p_c, f_c, fits_c, h)
                break
        if accepted is None:
            if ref_value < cur_value:
                full, best_info = _best_point(full, screened, sp_m, rnd, local_profile, centers, log)
                pred, per_fold, fits, cur_cv = s.fold_best_points(model, best_info["group"], best_info["fit"], fits, pred, per_fold, kappa,
                                                                  cur_cv)
                best_info = {k: v for k, v in best_info.items() if k not in ("group", "fit")}
            break
        group, full, pred, per_fold, fits, cur_cv = accepted
        model.extend(group)
        if rnd + 1 < rounds:  # the next round screens from the model's best point known
            full = polish_full(s, model, full, fits)
        kappa = dispersion(full.profile.loss, len(full.shared), terms=5)
        centers = list(full.profile.alpha)
        cur_value = full.profile.value

    full, fits, pred, per_fold, cur_cv, best_info = polish_final(s, model, full, fits, pred, per_fold, centers, kappa, best_info)
    moved = best_of_folds(full, fits, local_profile, centers, log)
    if moved is not None:
        full, best_info = moved
    log(f"the 90 % intervals of the held-out predictions (Monte Carlo over the population and the parameters, {draws} draws a fold)")
    t_iv = time.perf_counter()
    kappa_base = dispersion(base_full.profile.loss, len(base_full.shared), terms=5)
    jk_base, draws_base = s.intervals([], base_full, fits_base, pred_base, kappa_base)
    if model:
        jk, draws_after = s.intervals(model, full, fits, pred, kappa)
    elif pred is pred_base and full is base_full:  # nothing accepted, the base fit stands
        jk, draws_after = jk_base, draws_base
    else:  # nothing accepted, the base model at its best point (and its folds at theirs)
        jk, draws_after = s.intervals([], full, fits, pred, kappa_base)
    rep = build_report(s, spec, model, full, jk, pred, per_fold, pred_base, history, cur_cv, s.heldout(pred_base), t0, left_out, cands, rounds)
    log(f"the intervals took {time.perf_counter() - t_iv:.1f} s")
    rep["interval_draws"] = {"before": draws_base, "after": draws_after}
    rep["final_model_point"] = best_info or {"round": None, "search": None, "value": float(full.profile.value), "fit_value": float(full.profile.value)}
    return rep


def campaign_diagnose_command(a: argparse.Namespace) -> int:
    """``capper-tune diagnose --tests SPEC``."""
    lab = load_lab(a.data)
    label = spec_label(a.tests)
    name = check_study_name(getattr(a, "study", None) or f"diagnose-tests-{label}")
    report_path = check_output(a.report or f"out/diagnose-tests-{label}/report.json", [lab.root], "--report")
    plots_dir = Path(a.plots or report_path.parent / "plots")
    check_output(plots_dir / "x.png", [lab.root], "--plots")
    artifacts = artifact_dir(a.storage, getattr(a, "artifacts", None))
    check_output(artifacts / "x", [lab.root], "--artifacts")
    cands = [c.strip() for c in a.candidates.split(",") if c.strip()] if getattr(a, "candidates", None) else None
    rep = run_campaign_diagnose(lab, a.tests, candidates=cands, trials=a.trials, folds=a.folds,
                                rounds=a.max_effects, storage=a.storage, study=name, seed=a.seed, fidelity=a.fidelity,
                                tester_prior=bool(getattr(a, "tester_prior", False)),
                                draws=a.interval_draws if getattr(a, "interval_draws", None) is not None else predictive.N_DRAWS)
    print_summary(rep)
    report_path.parent.mkdir(parents=True, exist_ok=True)
    plots = campaign_plots(rep, plots_dir, lab, a.fidelity)
    for p in plots:
        print(f"wrote plot: {p}")
    write_text(report_path, json.dumps(_clean(rep), indent=2))
    print(f"wrote report: {report_path} ({rep['wall_time_s']:.0f} s)")
    from capper_tune.report_html import write_html
    from capper_tune.summary import campaign_doc

    print(f"wrote page: {write_html(report_path.with_suffix('.html'), campaign_doc(_clean(rep)), plots)}")
    print(f"studies '{name}-*' in {a.storage or 'sqlite:///studies/capper.db'}")
    return 0
