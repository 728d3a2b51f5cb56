"""The campaign fit, ``capper-tune fit --tests SPEC``: one twin for the whole campaign
(the fit itself; the cross-validated predictions, the report and the command are in
:mod:`capper_tune.identify.campaign_run`).

Every machine parameter is shared by all the tests (the slowing torque and the
engagement-detector offset); each cap sample i gets its own torque-load rate alpha_i,
drawn from a population N(alpha_mean, alpha_sd) whose mean and spread are estimated.
Both speed series may be mixed.

**The likelihood.** A test's fit loss L_i (:func:`capper_tune.identify.cases.fit_loss`,
the squared errors of final angle, closure time and torque-angle RMS over their scales
2 deg, 5 ms, 0.05 Nm) is read as -2 log-likelihood: the scales are taken as the errors'
standard deviations. The population adds (alpha_i - mean)^2 / sd^2 + log sd^2.

**The search.** An optuna study over the shared parameters: a scrambled Sobol stage,
then Nelder-Mead (scipy) from its best point, each of its evaluations a trial of the
study. Each trial profiles every test's
alpha_i with the shared parameters fixed, all tests in one batch of the core per round
(:func:`capper_tune.twin.sim.simulate_batch`, ended early after the head stops; the
loss's terms are those of the full run):

1. each test's loss is evaluated on a coarse geometric grid of alpha over its bounds
   (:data:`COARSE_POINTS`; the loss in alpha can have several basins: the head seating
   during the slowing ramp or after it), then on a fine grid spanning half a coarse step
   either side of the coarse minimum (:data:`BRACKET_POINTS`); both grids depend on the
   shared parameters only, so a trial's value does not depend on the trials before it;
2. (alpha_mean, alpha_sd) and each alpha_i by EM over those loss curves
   (:func:`population_em`): alpha_i minimises L_i(alpha) + (alpha - mean)^2 / sd^2 (the
   1-D profile of each test, refined by a local parabola, which also gives its posterior
   variance v_i), mean is the mean of the alpha_i and sd^2 the mean of
   (alpha_i - mean)^2 + v_i. The tester curves' relative spread of alpha enters as a weak
   prior on sd: a scaled inverse chi-square with :data:`PRIOR_NU` pseudo-tests (a prior,
   not a constraint: with 20 tests the data outweigh it 10 to 1). Where alpha_i lands
   off the fine grid (drawn by the population) fine points are added around it;
3. the trial's value is -2 log of the joint posterior at the EM point,
   sum_i [L_i(alpha_i) + (alpha_i - mean)^2 / sd^2 + log sd^2] + the prior term.

**Cross-validation.** K folds by test (tests ordered by series, then number, dealt round
robin, so each fold holds both series). Each fold is fitted without its tests (settings
read off its own tests, its own study). A held-out test is predicted from the fold's
population, never from its own alpha: ``after`` is the run at alpha = alpha_mean, and the
90 % interval of the final wrap angle and of the closure time is the range of the runs
at the population's quantiles 5 %, 15 %, ..., 95 % (:data:`INTERVAL_PROBS`; exact for an
output monotone in alpha). Parameter uncertainty is not drawn (the intervals cover the
population only).

**Intervals of the shared parameters (95 %)**: profile likelihood, read off the full
fit's study: the range of each parameter over the trials whose value is within 3.84
(chi-square, 1 dof) of the best, the other parameters (and every alpha) profiled out,
times the loss's dispersion (:func:`dispersion`: its sum over the residual degrees of
freedom, when above 1; the loss's scales are tolerances, not measured error sds).
A range that reaches within 2 % of a search bound is reported ``identifiable: false``.
This is only as good as the study's cover of the region (Sobol stage plus Nelder-Mead), and
the loss scales taken as standard deviations.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import optuna

from capper_tune.errors import InputError
from capper_tune.identify.campaign_loss import (  # noqa: F401  (re-exported: the campaign's loss lives there)
    SPIN_SCALE,
    VERT_SCALE,
    _Measured,
    _measured,
    fast_free_spin_error,
    fast_loss_metrics,
    fast_vert_rms,
    free_spin_window,
    spin_term,
    vert_term,
)
from capper_tune.identify.cases import (
    Case,
    fit_loss,
)
from capper_tune.identify.drive import measured_settings
from capper_tune.identify.population import (  # noqa: F401  (re-exported: the campaign's population lives there)
    PRIOR_NU,
    _local_min,
    _local_mins,
    joint_value,
    population_em,
)
from capper_tune.io.campaign import Lab
from capper_tune.paths import check_study_name
from capper_tune.progress import progress_bar
from capper_tune.studies import TrialCounter, count_trials, open_study, tag_trial
from capper_tune.trial_rows import store_trials
from capper_tune.twin.sim import simulate_alphas

__all__ = [
    "ALPHA_BOUNDS", "DEFAULT_CAMPAIGN_TRIALS", "DEFAULT_FOLDS", "SHARED_PARAMS", "CampaignFit", "FitOutcome",
    "assign_folds", "dispersion", "fast_loss_metrics", "fit_campaign", "joint_value", "population_em", "profile_intervals",
    "space_for", "split_params",
]

#: the shared (machine) parameters and their search ranges: those of ``fit --test``
SHARED_PARAMS: dict[str, tuple[float, float]] = {"slowing_torque_Nm": (0.2, 1.6), "engagement_offset_deg": (-30.0, 30.0)}
#: bounds of each sample's alpha: wider than ``fit --test``'s (0.4, 2.5), since a sample's
#: alpha also takes up what the model lacks (on the lab, with ``fit --test``'s bounds,
#: every low-series sample ended at 2.5); a sample at a bound is flagged in the report
ALPHA_BOUNDS = (0.3, 4.0)
DEFAULT_CAMPAIGN_TRIALS = 30
#: trials of the first (Sobol) stage; then Nelder-Mead from the best point, steps of
#: NM_STEP of each range
EXPLORE_TRIALS = 12
NM_STEP = 0.08
#: the parameter of the line search from a traced start point (:func:`_line_search`), its
#: trials at most and its tolerance [Nm]
LINE_PARAM = "slowing_torque_Nm"
LINE_TRIALS = 8
LINE_XATOL_NM = 0.004
DEFAULT_FOLDS = 5
#: points of the coarse alpha grid over ALPHA_BOUNDS (geometric), and of the fine grid
#: around each test's coarse minimum (half a coarse step either side)
COARSE_POINTS = 12
BRACKET_POINTS = 7
#: most extensions of a sample's points per trial
MAX_ROUNDS = 3
#: the local alpha grid of :meth:`CampaignFit.profile_local`: points and relative half-span
LOCAL_POINTS = 7
LOCAL_SPAN = 0.15
#: probabilities of the population at which a held-out test is run for its 90 % interval
INTERVAL_PROBS = (0.05, 0.15, 0.3, 0.5, 0.7, 0.85, 0.95)
#: chi-square (1 dof) 95 % quantile, for the profile-likelihood intervals
CHI2_95 = 3.841
#: a 95 % interval that comes this close to a search bound (fraction of the range) reaches it
BOUND_MARGIN = 0.02


# --------------------------------------------------------------------------------------
# the search space: the shared base parameters and effect parameters
# --------------------------------------------------------------------------------------

#: a search space: name -> (low, high) or (low, high, log); effect parameters are named
#: ``"<effect>.<param>"`` (the names of :data:`capper_tune.twin.effects.EFFECTS`)
Space = Mapping[str, tuple]


def space_for(effects: Sequence[str]) -> dict[str, tuple[float, float, bool]]:
    """The shared base parameters plus the searched parameters of ``effects``."""
    from capper_tune.twin.effects import EFFECTS

    out: dict[str, tuple[float, float, bool]] = {k: (lo, hi, False) for k, (lo, hi) in SHARED_PARAMS.items()}
    for e in effects:
        if e not in EFFECTS:
            raise InputError(f"unknown effect; known: {', '.join(EFFECTS)}", key="--candidates")
        for p in EFFECTS[e].params:
            if p.searched:
                out[f"{e}.{p.name}"] = (float(p.low), float(p.high), bool(p.log))
    return out


def _dims(space: Space) -> list[tuple[str, float, float, bool]]:
    return [(k, float(v[0]), float(v[1]), bool(v[2]) if len(v) > 2 else False) for k, v in space.items()]


def split_params(params: Mapping[str, float], fixed_effects: Mapping[str, Mapping[str, float]] | None = None
                 ) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """Split a flat parameter dict into the base parameters and ``{effect: {param: value}}``
    (``fixed_effects`` underneath the searched ones)."""
    base: dict[str, float] = {}
    eff: dict[str, dict[str, float]] = {k: dict(v) for k, v in (fixed_effects or {}).items()}
    for k, v in params.items():
        if "." in k:
            e, p = k.split(".", 1)
            eff.setdefault(e, {})[p] = float(v)
        else:
            base[k] = float(v)
    return base, eff


# --------------------------------------------------------------------------------------
# profiling the samples' alphas for given shared parameters
# --------------------------------------------------------------------------------------


@dataclass
class Profile:
    """The samples' alphas and the population for given shared parameters."""

    mean: float
    sd: float
    alpha: np.ndarray
    alpha_var: np.ndarray
    loss: np.ndarray  # each test's fit loss at its alpha
    value: float
    runs: int


@dataclass
class CampaignFit:
    """The campaign fit on a set of cases; call :meth:`profile` for shared parameters."""

    cases: list[Case]
    prior_cv: float
    fidelity: str = "averaged"
    threads: int | None = None
    meas: list[_Measured] = field(default_factory=list)
    #: effect parameters held fixed (``{effect: {param: value}}``), merged under the searched ones
    fixed_effects: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    #: add the vertical channel's term (:func:`vert_term`) and the free spin's
    #: (:func:`spin_term`) to each test's loss (the campaign diagnose: an axial force shows
    #: on the vertical channel, a friction whenever the spindle turns before contact, and
    #: neither in the three fit terms)
    vert: bool = False
    #: per-test alpha centres: when given, each test's alpha is profiled on a local grid
    #: around its centre (:meth:`profile_local`) instead of the coarse-then-fine grid
    centers: Sequence[float] | None = None
    #: (m0, tau): the tester's prior N(m0, tau^2) on alpha_mean (None: no prior on the mean)
    mean_prior: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        self.meas = [_measured(c) for c in self.cases]

    def losses(self, shared: Mapping[str, float], points: Sequence[Sequence[float]]) -> list[list[float]]:
        """The fit loss of each test at each of its alphas (one batch of the core)."""
        base, eff = split_params(shared, self.fixed_effects)
        extra = {"effects": eff} if eff else {}
        # once a test; each alpha replaces the cap only
        cfgs = [c.config.replace(**base, **extra) if len(al) else c.config for c, al in zip(self.cases, points, strict=True)]
        end = 0.03 + 2.0 * self.cases[0].config.model.out_dt_s + 1e-3 if self.cases else 0.0
        res = simulate_alphas(cfgs, points, self.fidelity, threads=self.threads, return_exceptions=True, end_after_stop_s=end)
        out: list[list[float]] = [[] for _ in self.cases]
        for i, rs in enumerate(res):
            for r in rs:
                if isinstance(r, Exception):
                    out[i].append(3e4)
                    continue
                v = fit_loss(fast_loss_metrics(self.meas[i], r))
                if self.vert:
                    v += vert_term(fast_vert_rms(self.meas[i], r)) + spin_term(fast_free_spin_error(self.meas[i], r))
                out[i].append(v)
        return out

    def profile(self, shared: Mapping[str, float]) -> Profile:
        if self.centers is not None:
            return self.profile_local(shared)
        n = len(self.cases)
        lo_b, hi_b = ALPHA_BOUNDS
        # a coarse grid over the bounds finds each test's basin (the loss in alpha can have
        # several: the head seating during the slowing or after it), then a fine grid
        # spans half a coarse step either side of the coarse minimum; both depend on the
        # shared parameters only, so a trial's value does not depend on the trials before
        coarse = np.geomspace(lo_b, hi_b, COARSE_POINTS)
        vals0 = [np.asarray(v) for v in self.losses(shared, [coarse] * n)]
        runs = COARSE_POINTS * n
        center = np.array([coarse[int(np.argmin(v))] for v in vals0])
        ratio = (hi_b / lo_b) ** (1.0 / (COARSE_POINTS - 1))
        half = 0.5 * (ratio - 1.0)
        k = np.linspace(-half, half, BRACKET_POINTS)
        fine = [np.setdiff1d(np.unique(np.clip(c * (1.0 + k), lo_b, hi_b)), coarse) for c in center]
        vals1 = self.losses(shared, fine)
        runs += sum(len(x) for x in fine)
        pts, vals = [], []
        for i in range(n):
            x = np.concatenate([coarse, fine[i]])
            y = np.concatenate([vals0[i], vals1[i]])
            o = np.argsort(x)
            pts.append(x[o])
            vals.append(y[o])
        prior_abs = self.prior_cv * float(np.median(center))  # the tester's relative spread at this level
        for _ in range(MAX_ROUNDS):
            mean, sd, alpha, var, lmin = population_em(pts, vals, prior_abs, mean_prior=self.mean_prior)
            # a sample whose alpha sits where its points are sparse (off the fine grid,
            # drawn there by the population): add fine points around it
            ext = []
            for i, (x, a_i) in enumerate(zip(pts, alpha, strict=True)):
                j = int(np.clip(np.searchsorted(x, a_i), 1, len(x) - 1))
                fine_step = 2.0 * half * a_i / (BRACKET_POINTS - 1)
                if x[j] - x[j - 1] > 1.5 * fine_step:
                    ext.append((i, np.clip(a_i + fine_step * np.arange(-2, 3), lo_b, hi_b)))
            if not ext:
                break
            more: list[Sequence[float]] = [[] for _ in range(n)]
            for i, e in ext:
                more[i] = np.setdiff1d(np.unique(e), pts[i])
            got = self.losses(shared, more)
            runs += sum(len(x) for x in more)
            for i, _e in ext:
                x = np.concatenate([pts[i], more[i]])
                y = np.concatenate([vals[i], got[i]])
                o = np.argsort(x)
                pts[i], vals[i] = x[o], y[o]
        mean, sd, alpha, var, lmin = population_em(pts, vals, prior_abs, mean_prior=self.mean_prior)
        value = joint_value(lmin, alpha, mean, sd, prior_abs, mean_prior=self.mean_prior)
        return Profile(mean, sd, alpha, var, lmin, value, runs)


    def profile_local(self, shared: Mapping[str, float]) -> Profile:
        """The population on a local grid around each test's alpha centre: LOCAL_POINTS
        points spanning +-LOCAL_SPAN (relative), extended by LOCAL_POINTS // 2 points past
        an edge where a test's minimum sits at it (up to MAX_ROUNDS + 1 times), then the EM
        as in :meth:`profile`. Cheaper than the coarse grid (one basin only: the one around
        the centre, which a previous fit of the campaign found; with :attr:`mean_prior`, a
        second grid around the prior's mean, extended the same way past its edges); the
        grid depends on the centres and the shared parameters only."""
        assert self.centers is not None
        n = len(self.cases)
        lo_b, hi_b = ALPHA_BOUNDS
        rel = np.linspace(-LOCAL_SPAN, LOCAL_SPAN, LOCAL_POINTS)
        step = rel[1] - rel[0]
        # with the tester's prior on the mean, a second grid around the prior's mean: the
        # basin of a model whose effects explain what the centres' alphas had taken up
        m0 = self.mean_prior[0] if self.mean_prior is not None else None
        pts = [np.unique(np.clip(np.concatenate([float(c) * (1.0 + rel)] + ([m0 * (1.0 + rel)] if m0 is not None else [])), lo_b, hi_b))
               for c in self.centers]
        vals = [np.asarray(v) for v in self.losses(shared, pts)]
        runs = sum(len(x) for x in pts)
        half = LOCAL_POINTS // 2
        for _ in range(MAX_ROUNDS + 1):
            more: list[Sequence[float]] = [[] for _ in range(n)]
            for i, (x, y) in enumerate(zip(pts, vals, strict=True)):
                k = int(np.argmin(y))
                c = float(self.centers[i])
                # the step of the grid the minimum is on; extend past it where the next
                # point is more than 1.5 steps away (an edge: of the grid, or of one of the
                # two grids, facing the gap between them)
                h = (c if m0 is None or abs(x[k] - c) <= abs(x[k] - m0) else m0) * step
                gap_lo = x[k] - x[k - 1] if k > 0 else math.inf
                gap_hi = x[k + 1] - x[k] if k < len(x) - 1 else math.inf
                if gap_lo > 1.5 * h and x[k] > lo_b * 1.0001:
                    more[i] = np.setdiff1d(np.unique(np.clip(x[k] - h * np.arange(1, half + 1), lo_b, hi_b)), x)
                elif gap_hi > 1.5 * h and x[k] < hi_b * 0.9999:
                    more[i] = np.setdiff1d(np.unique(np.clip(x[k] + h * np.arange(1, half + 1), lo_b, hi_b)), x)
            if not any(len(m) for m in more):
                break
            got = self.losses(shared, more)
            runs += sum(len(m) for m in more)
            for i in range(n):
                if len(more[i]):
                    x = np.concatenate([pts[i], more[i]])
                    y = np.concatenate([vals[i], got[i]])
                    o = np.argsort(x)
                    pts[i], vals[i] = x[o], y[o]
        prior_abs = self.prior_cv * float(np.median(self.centers))
        mean, sd, alpha, var, lmin = population_em(pts, vals, prior_abs, mean_prior=self.mean_prior)
        value = joint_value(lmin, alpha, mean, sd, prior_abs, mean_prior=self.mean_prior)
        return Profile(mean, sd, alpha, var, lmin, value, runs)


# --------------------------------------------------------------------------------------
# settings, folds, the study
# --------------------------------------------------------------------------------------


def campaign_settings(lab: Lab, cases: Sequence[Case]) -> dict[str, float]:
    """The model settings read off the traces (:func:`capper_tune.identify.drive.measured_settings`),
    over a set of tests: the median of each, and the speed sensor's error (amplitude,
    harmonic, phase together) of the test with the median amplitude."""
    per = []
    for c in cases:
        row = lab.plan.row(c.test)
        per.append(measured_settings(lab.trace(c.test), c.alignment, lab.machine, row.current_limit_rot_A))
    out: dict[str, float] = {}
    dist = [p for p in per if "speed_dist_amp_rpm" in p]
    if dist:
        dist.sort(key=lambda p: p["speed_dist_amp_rpm"])
        pick = dist[(len(dist) - 1) // 2]
        out.update({k: pick[k] for k in ("speed_dist_amp_rpm", "speed_dist_per_rev", "speed_dist_phase_rad")})
    for k in ("rot_ref_ramp_rpm_per_s", "stall_release_s", "rot_kp", "rot_ki"):
        v = [p[k] for p in per if k in p]
        if v:
            out[k] = float(statistics.median(v))
    return out


def assign_folds(cases: Sequence[Case], k: int) -> dict[int, int]:
    """Test -> fold (0..k-1): the tests ordered by series, then number, dealt round robin
    (each fold holds both series when they have at least k tests)."""
    if k < 2:
        raise InputError(f"must be >= 2, got {k}", key="--folds")
    if k > len(cases):
        raise InputError(f"{k} folds for {len(cases)} tests: at most one fold per test", key="--folds")
    order = sorted(cases, key=lambda c: (c.series, c.test))
    return {c.test: j % k for j, c in enumerate(order)}


def _with_settings(cases: Sequence[Case], settings: Mapping[str, float]) -> list[Case]:
    return [dataclasses.replace(c, config=c.config.replace(**settings)) for c in cases]


def _sobol(seed: int) -> optuna.samplers.BaseSampler:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return optuna.samplers.QMCSampler(qmc_type="sobol", scramble=True, seed=seed, warn_independent_sampling=False)


@dataclass
class FitOutcome:
    shared: dict[str, float]
    profile: Profile
    study: optuna.Study
    settings: dict[str, float]
    cases: list[Case]
    trials: list[tuple[dict[str, float], float]]
    #: the fold's jackknife estimate where it is not ``shared`` (a search failure: another
    #: fold's optimum scores better on this fold's own objective, see
    #: :meth:`capper_tune.identify.campaign_diagnose._Search.cv`)
    jackknife_shared: dict[str, float] | None = None


def fit_campaign(lab: Lab, cases: Sequence[Case], *, trials: int, prior_cv: float, storage: str | None, study_name: str,
                 seed: int = 0, fidelity: str = "averaged", progress: bool = True, desc: str = "", space: Space | None = None,
                 warm: Sequence[Mapping[str, float]] = (), centers: Sequence[float] | None = None,
                 explore: int | None = None, kind: str = "fit-tests", settings: Mapping[str, float] | None = None,
                 vert: bool = False, mean_prior: tuple[float, float] | None = None,
                 last: Sequence[Mapping[str, float]] = (), line: Mapping[str, float] | None = None,
                 line_bracket: tuple[float, float] | None = None) -> FitOutcome:
    """Fit the shared parameters and the population on ``cases`` (see the module docstring).

    ``space``: the searched parameters (default :data:`SHARED_PARAMS`; effect parameters as
    ``"<effect>.<param>"``, see :func:`space_for`); ``warm``: points enqueued as the first
    trials (a previous fit's optimum); ``centers``: each case's alpha centre for the local
    profile (:meth:`CampaignFit.profile_local`); ``explore``: trials of the Sobol stage;
    ``settings``: the measured settings (default: read off ``cases``); ``last``: points
    evaluated once each after the search, within ``trials`` (the search's Nelder-Mead
    starts from the best of the search, not from them); ``line``: a point from which the
    slowing torque alone is searched (:func:`_line_search`, over ``line_bracket`` [Nm],
    at most LINE_TRIALS trials of the budget) after the Sobol stage, before Nelder-Mead."""
    settings = dict(settings) if settings is not None else campaign_settings(lab, cases)
    cs = _with_settings(cases, settings)
    dims = _dims(space if space is not None else SHARED_PARAMS)
    cf = CampaignFit(cs, prior_cv, fidelity, centers=centers, vert=vert, mean_prior=mean_prior)
    stored = open_study(storage, check_study_name(study_name), _sobol(seed))
    stored.set_user_attr("kind", kind)
    stored.set_user_attr("tests", [c.test for c in cases])
    stored.set_user_attr("measured_settings", settings)
    # A new search runs in memory and its trials go to the storage in one write at its end
    # (:func:`capper_tune.trial_rows.store_trials`), so a killed search leaves nothing
    # part-done and its rerun makes the same trials (a part-done Nelder-Mead resumed from a
    # new simplex). It saved 7 s of the lab diagnose's 10 min (session 20), though py-spy
    # had put a third of the Python samples in the storage. A search found part-done in the
    # storage (an older run's) goes on there.
    fresh = count_trials(stored, states=tuple(optuna.trial.TrialState)) == 0
    study = optuna.create_study(storage=optuna.storages.InMemoryStorage(), study_name=stored.study_name, sampler=_sobol(seed),
                                direction="minimize") if fresh else stored
    if count_trials(study) == 0:
        for w in warm:
            study.enqueue_trial({k: float(np.clip(w[k], lo, hi)) for k, lo, hi, _ in dims if k in w}, skip_if_exists=False)

    def objective(trial: optuna.Trial) -> float:
        tag_trial(trial)
        sh = {k: trial.suggest_float(k, lo, hi, log=lg) for k, lo, hi, lg in dims}
        p = cf.profile(sh)
        trial.set_user_attr("alpha_mean", p.mean)
        trial.set_user_attr("alpha_sd", p.sd)
        trial.set_user_attr("runs", p.runs)
        return p.value

    done = count_trials(study)
    n_search = max(trials - len(last), 1)
    if done < n_search:
        bar = progress_bar(total=n_search, initial=done, desc=desc or f"fit {study_name}", unit="trial", enabled=progress, leave=False)
        try:
            n_explore = explore if explore is not None else min(EXPLORE_TRIALS, max(n_search // 3, 1))
            n_explore = min(max(n_explore + len(warm) if done == 0 else n_explore, 1), n_search)
            if done < n_explore:
                study.optimize(objective, n_trials=n_explore - done, callbacks=[TrialCounter(n_explore, bar)])
            if line is not None and line_bracket is not None and not study.user_attrs.get("line_done"):
                _line_search(study, objective, n_search, bar, dims, line, line_bracket)
                study.set_user_attr("line_done", True)
            if count_trials(study) < n_search:
                _nelder_mead(study, objective, n_search, bar, dims)
        finally:
            bar.close()
    for w in last:
        q = {k: float(np.clip(w[k], lo, hi)) for k, lo, hi, _ in dims if k in w}
        if not any(t.params == q for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))):
            study.enqueue_trial(q, skip_if_exists=False)
            study.optimize(objective, n_trials=1)
    if fresh:
        store_trials(stored, study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)))
        if study.user_attrs.get("line_done"):
            stored.set_user_attr("line_done", True)
        study = stored
    best = study.best_trial
    shared = {k: float(best.params[k]) for k, *_ in dims}
    prof = cf.profile(shared)  # the best point's alphas (the bracket centred on them)
    hist = [({k: float(t.params[k]) for k, *_ in dims}, float(t.value))
            for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)) if all(k in t.params for k, *_ in dims)]
    return FitOutcome(shared, prof, study, settings, cs, hist)


def _enqueued_value(study: optuna.Study, objective: Any, params: Mapping[str, float], trials: int, bar: Any) -> float:
    """One trial of ``params`` (enqueued, so that the study records it) and its value;
    raises :class:`_Budget` once the study holds ``trials``."""
    if count_trials(study) >= trials:
        raise _Budget
    study.enqueue_trial(dict(params), skip_if_exists=False)
    study.optimize(objective, n_trials=1, callbacks=[TrialCounter(trials, bar)])
    last = study.get_trials(deepcopy=False)[-1]  # (``study.trials`` deep-copies every trial)
    return float(last.value) if last.value is not None else math.inf


def _line_search(study: optuna.Study, objective: Any, trials: int, bar: Any, dims: Sequence[tuple[str, float, float, bool]],
                 start: Mapping[str, float], bracket: tuple[float, float]) -> None:
    """The slowing torque alone searched from ``start`` (scipy's bounded Brent over
    ``bracket``, clipped into its range; at most LINE_TRIALS trials, to LINE_XATOL_NM).

    An effect's torque at the slowing trigger (a friction's offset, a ripple's crest)
    moves the slowing torque at which the model slows where the traces do, and the loss's
    valley in the slowing torque is narrow: on a campaign with a triangle ripple of
    0.12 Nm (3/rev, a mean part of 0.05 Nm), the ripple traced from the residuals scored
    +594 at the model's 0.43 Nm, +235 at 0.47 and -72 at 0.60, against the model's -86,
    and -132 at 0.56 Nm. The other parameters stay at ``start``."""
    from scipy.optimize import minimize_scalar

    key = LINE_PARAM
    lo, hi = next((d[1], d[2]) for d in dims if d[0] == key)
    a, b = max(lo, min(bracket)), min(hi, max(bracket))
    if not b > a:
        return
    rest = {k: float(np.clip(start[k], d_lo, d_hi)) for k, d_lo, d_hi, _ in dims if k in start and k != key}
    budget = min(trials, count_trials(study) + LINE_TRIALS)

    def f(x: float) -> float:
        return _enqueued_value(study, objective, {**rest, key: float(x)}, budget, bar)

    try:
        minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": LINE_XATOL_NM, "maxiter": LINE_TRIALS})
    except _Budget:
        pass


def _nelder_mead(study: optuna.Study, objective: Any, trials: int, bar: Any, dims: Sequence[tuple[str, float, float, bool]] | None = None) -> None:
    """The second stage: Nelder-Mead (scipy, bounded, on the box scaled to [0, 1], log
    parameters on their log) from the best trial, each evaluation an enqueued trial of the
    study, until it holds ``trials``."""
    from scipy.optimize import minimize

    dims = list(dims if dims is not None else _dims(SHARED_PARAMS))
    names = [d[0] for d in dims]
    logs = np.array([d[3] for d in dims])
    lo = np.array([math.log(d[1]) if d[3] else d[1] for d in dims])
    span = np.array([math.log(d[2]) if d[3] else d[2] for d in dims]) - lo
    b0 = np.array([study.best_trial.params[k] for k in names], dtype=np.float64)
    x0 = (np.where(logs, np.log(np.maximum(b0, 1e-300)), b0) - lo) / span
    budget = trials - count_trials(study)

    def to_param(u: np.ndarray) -> np.ndarray:
        v = lo + span * np.clip(u, 0.0, 1.0)
        return np.where(logs, np.exp(v), v)

    def f(u: np.ndarray) -> float:
        return _enqueued_value(study, objective, {k: float(v) for k, v in zip(names, to_param(u), strict=True)}, trials, bar)

    simplex = np.array([x0] + [np.clip(x0 + NM_STEP * e, 0.0, 1.0) if x0 @ e + NM_STEP <= 1.0 else np.clip(x0 - NM_STEP * e, 0.0, 1.0) for e in np.eye(len(names))])
    try:
        minimize(f, x0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * len(names),
                 options={"initial_simplex": simplex, "maxfev": budget, "xatol": 1e-3, "fatol": 1e-3})
    except _Budget:
        pass


class _Budget(Exception):
    """The study holds its trials."""


def dispersion(losses: Sequence[float], n_shared: int = len(SHARED_PARAMS), terms: int = 3) -> float:
    """The loss's overdispersion: its sum at the fit over the residual degrees of freedom
    (3 loss terms per test, less one alpha per test and the shared parameters), at least
    1. A loss whose scales were the errors' standard deviations would give 1; a larger
    value widens the intervals by that factor (a quasi-likelihood)."""
    n = len(losses)
    dof = max(terms * n - n - n_shared, 1)
    return max(1.0, float(np.sum(losses)) / dof)


def profile_intervals(trials: Sequence[tuple[Mapping[str, float], float]], best: Mapping[str, float], kappa: float = 1.0,
                      space: Space | None = None) -> dict[str, dict[str, Any]]:
    """95 % profile-likelihood intervals of the searched parameters from a study's trials:
    the range of each over the trials within CHI2_95 x ``kappa`` (:func:`dispersion`) of
    the best value (see the module docstring). Base parameters are keyed ``base.<name>``,
    effect parameters ``<effect>.<param>``; a log parameter's bound margin is on its log."""
    vmin = min(v for _, v in trials)
    ok = [p for p, v in trials if v <= vmin + CHI2_95 * kappa]
    out = {}
    for k, lo, hi, lg in _dims(space if space is not None else SHARED_PARAMS):
        xs = [p[k] for p in ok]
        l95, h95 = min(xs), max(xs)
        if lg:
            m = BOUND_MARGIN * math.log(hi / lo)
            inside = math.log(l95 / lo) > m and math.log(hi / h95) > m
        else:
            margin = BOUND_MARGIN * (hi - lo)
            inside = l95 > lo + margin and h95 < hi - margin
        key = k if "." in k else f"base.{k}"
        out[key] = {"value": best[k], "lo95": l95, "hi95": h95, "identifiable": bool(inside),
                            "method": f"profile likelihood over the study's trials, threshold 3.84 x dispersion {kappa:.3g}", "trials_within": len(ok)}
    return out
