"""The campaign diagnose's last search stage: line searches along the base parameters from a
fit's optimum, for the final model and each of its folds.

Why. The engagement offset shifts the characteristic f along the wrap angle and each
sample's alpha scales it, so the objective has a long, flat valley in which a later
offset and a larger alpha seat every cap at nearly the same angle. Nelder-Mead crawls
along it slowly. On the bundled lab (session 19) the final model stopped at an offset of
+13 deg and alpha_mean 1.52, value -34.9, while offsets of 0-9 deg at a slowing torque of
0.71-0.72 Nm scored -53 to -55 with alpha_mean 1.09-1.38. There the torque-angle RMS at
each sample's own alpha was 0.035-0.067 Nm, against 0.091. The slowing torque's valley is
narrow, and it moves with the offset.

How. From the fit's best point, with its other parameters held:

1. the engagement offset on a grid of :data:`OFFSET_GRID` points over its whole range,
   the slowing torque searched at each grid point (at most :data:`GRID_SLOWING_TRIALS`),
   since its valley moves with the offset, then each effect parameter's line there (at
   most :data:`GRID_EFFECT_TRIALS`, within the bounds of step 3); then scipy's bounded Brent within one grid
   step either side of the best (at most :data:`REFINE_TRIALS`), the slowing torque held;
2. the slowing torque by bounded Brent within +-:data:`SLOWING_SPAN` (relative) of the
   best (at most ``LINE_TRIALS``, to ``LINE_XATOL_NM``);
3. each effect parameter by bounded Brent within a factor :data:`EFFECT_FACTOR` of the
   best (log parameters) or +-:data:`EFFECT_SPAN` of its range (at most
   :data:`EFFECT_TRIALS`).

The cycle repeats, the offset's line within half the previous window and without the
grid, until a cycle gains less than :data:`CYCLE_GAIN` (at most :data:`MAX_CYCLES`). On
the lab's fold 4 (session 19) the first two steps took the fold's objective from 15.2 to
-9.8; the spring's stiffness and preload then took it to -52.8, and a second cycle to
-57.8.

The final model's line searches run from its own point and, where it scores better on the
model's objective, from the best of the folds' optima (:func:`final_starts`), after the
folds have taken theirs; the better end is kept.

Each evaluation profiles the samples' alphas on the fit's own local grids (its best
point's alphas as the centres). A point is taken only where it scores better than the
fit's best point on that same objective. A fold is polished on its own training tests
only, so its held-out predictions stay cross-validated.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from capper_tune.identify.campaign import (
    LINE_TRIALS,
    LINE_XATOL_NM,
    SHARED_PARAMS,
    CampaignFit,
    FitOutcome,
)
from capper_tune.progress import progress_bar

__all__ = ["CYCLE_GAIN", "GRID_EFFECT_TRIALS", "GRID_SLOWING_TRIALS", "MAX_CYCLES", "OFFSET_GRID", "REFINE_TRIALS", "SLOWING_SPAN", "final_starts", "polish", "polish_final", "polish_folds",
           "polish_full"]

#: points of the engagement offset's grid over its range (every 10 deg on -30..30)
OFFSET_GRID = 7
#: at each of the grid's offsets, the slowing torque's line (bounded Brent, this many
#: evaluations at most): its valley is narrow and moves with the offset. Searching it at
#: every offset of the refining lines too (session 19, on the lab) cost 1,232 points
#: against 548, and left the typical held-out loss at 5.39 against 5.09
GRID_SLOWING_TRIALS = 5
#: Brent's evaluations within one grid step either side of the grid's best offset
REFINE_TRIALS = 6
#: at each of the grid's offsets, after the slowing torque's line, each effect
#: parameter's line (bounded Brent, this many evaluations at most; 0: none): a grid step
#: moves the effect parameters' optimum with it, as it moves the slowing torque's
GRID_EFFECT_TRIALS = 4
#: the slowing torque's line: +- this fraction of the best point's
SLOWING_SPAN = 0.08
#: an effect parameter's line: within this factor either side (log parameters), or +- this
#: fraction of its range (the others), at most EFFECT_TRIALS evaluations
EFFECT_FACTOR = 1.5
EFFECT_SPAN = 0.25
EFFECT_TRIALS = 6
#: the cycles of line searches stop once one gains less than this (the objective's units),
#: or after MAX_CYCLES
CYCLE_GAIN = 0.5
MAX_CYCLES = 3
_OFFSET = "engagement_offset_deg"
_SLOWING = "slowing_torque_Nm"


def _brent(f: Any, a: float, b: float, maxiter: int, xatol: float) -> None:
    from scipy.optimize import minimize_scalar

    if b > a:
        minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": xatol, "maxiter": maxiter})


def polish(cf: CampaignFit, shared: Mapping[str, float], space: Mapping[str, tuple[float, float, bool]] | None = None,
           tick: Any = None) -> tuple[dict[str, float], Any, Any, int]:
    """The line searches of the module docstring from ``shared`` on ``cf``'s objective,
    cycle after cycle (at most :data:`MAX_CYCLES`) until one gains less than
    :data:`CYCLE_GAIN`. ``space``: the searched parameters' bounds and log flags
    (:func:`~capper_tune.identify.campaign.space_for`; default the base parameters').
    ``tick``: called once a point evaluated (a progress bar's ``update``), if given.

    Returns the best point, its profile, the profile at ``shared`` itself, and the number
    of points evaluated."""
    space = dict(space if space is not None else {k: (lo, hi, False) for k, (lo, hi) in SHARED_PARAMS.items()})
    start = cf.profile(dict(shared))
    best: list[Any] = [start.value, dict(shared), start]
    n = 0

    def value(point: dict[str, float]) -> float:
        nonlocal n
        n += 1
        p = cf.profile(point)
        if tick is not None:
            tick()
        if p.value < best[0]:
            best[:] = [p.value, dict(point), p]
        return float(p.value)

    def line(key: str, a: float, b: float, maxiter: int, xatol: float, log: bool = False, origin: Any = None, ev: Any = value) -> None:
        """Bounded Brent in ``key`` on ``ev`` (default :func:`value`), the other
        parameters those of ``origin`` (default the best point)."""
        base = dict(best[1] if origin is None else origin)
        if log:
            _brent(lambda u: ev({**base, key: float(math.exp(u))}), math.log(a), math.log(b), maxiter, xatol)
        else:
            _brent(lambda x: ev({**base, key: float(x)}), a, b, maxiter, xatol)

    def effect_lines(trials: int, origin: Any, ev: Any = value) -> None:
        """Each effect parameter's line (step 3) from the point ``origin()`` gives when
        its line starts, on ``ev``."""
        for key, (lo, hi, lg) in space.items():
            if key in (_OFFSET, _SLOWING) or key not in shared:
                continue
            o = origin()
            x0 = o[key]
            if lg:
                line(key, max(lo, x0 / EFFECT_FACTOR), min(hi, x0 * EFFECT_FACTOR), trials, 1e-3, True, o, ev)
            else:
                w = EFFECT_SPAN * (hi - lo)
                line(key, max(lo, x0 - w), min(hi, x0 + w), trials, 1e-3 * (hi - lo), False, o, ev)

    def offset_value(base: dict[str, float], x: float) -> None:
        """The objective at offset x, the slowing torque searched there, then each effect
        parameter's line (:data:`GRID_EFFECT_TRIALS`), each from the best point at x."""
        here: list[Any] = [math.inf, {**base, _OFFSET: x}]

        def at(point: dict[str, float]) -> float:
            w = value(point)
            if w < here[0]:
                here[:] = [w, point]
            return w

        at(here[1])
        if _SLOWING in shared:
            s_lo, s_hi, _l = space.get(_SLOWING, (*SHARED_PARAMS[_SLOWING], False))
            x0, at_x = base[_SLOWING], dict(here[1])
            _brent(lambda u: at({**at_x, _SLOWING: float(u)}), max(s_lo, x0 * (1 - SLOWING_SPAN)), min(s_hi, x0 * (1 + SLOWING_SPAN)),
                   GRID_SLOWING_TRIALS, LINE_XATOL_NM)
        if GRID_EFFECT_TRIALS:
            effect_lines(GRID_EFFECT_TRIALS, lambda: here[1], at)

    for cycle in range(MAX_CYCLES):
        at = best[0]
        if _OFFSET in shared:
            lo, hi, _lg = space.get(_OFFSET, (*SHARED_PARAMS[_OFFSET], False))
            base = dict(best[1])
            if cycle == 0:
                for x in np.linspace(lo, hi, OFFSET_GRID):
                    offset_value(base, float(x))
            step = (hi - lo) / (OFFSET_GRID - 1) / (1 + cycle)
            x0 = best[1][_OFFSET]
            base = dict(best[1])
            _brent(lambda x, base=base: value({**base, _OFFSET: float(x)}), max(lo, x0 - step), min(hi, x0 + step), REFINE_TRIALS, 0.25)
        if _SLOWING in shared:
            lo, hi, _lg = space.get(_SLOWING, (*SHARED_PARAMS[_SLOWING], False))
            x0 = best[1][_SLOWING]
            line(_SLOWING, max(lo, x0 * (1 - SLOWING_SPAN)), min(hi, x0 * (1 + SLOWING_SPAN)), LINE_TRIALS, LINE_XATOL_NM)
        effect_lines(EFFECT_TRIALS, lambda: best[1])
        if at - best[0] < CYCLE_GAIN:
            break
    return best[1], best[2], start, n


def polish_folds(fits: list[FitOutcome], cases: Sequence[Any], fold_of: Mapping[int, int], make_fit: Any, predict: Any,
                 pred: dict[int, dict[str, Any]], per_fold: list[dict[str, Any]], log: Any, space: Mapping[str, Any] | None = None,
                 tick: Any = None) -> tuple[list[FitOutcome], int]:
    """Polish each fold's fit (:func:`polish` on ``make_fit(fo)``, the fold's own objective
    on its training tests) and, where that finds a better point, predict the fold's
    held-out tests again from it at its alpha_mean (``predict(held, shared, mean)`` returns
    one metrics dict a test). Updates ``pred`` and ``per_fold`` in place; returns the fold
    fits and the points evaluated. ``tick``: as in :func:`polish`."""
    fits = list(fits)
    total = 0
    for k, fo in enumerate(fits):
        point, pf, start, n = polish(make_fit(fo), fo.shared, space, tick)
        total += n
        if not pf.value < start.value:
            log(f"  fold {k + 1}: the line searches found no better point ({start.value:.4g})")
            continue
        log(f"  fold {k + 1}: {start.value:.4g} -> {pf.value:.4g} (offset {fo.shared.get(_OFFSET, math.nan):+.2f} -> "
            f"{point.get(_OFFSET, math.nan):+.2f} deg, slowing torque {fo.shared.get(_SLOWING, math.nan):.4f} -> "
            f"{point.get(_SLOWING, math.nan):.4f} Nm)")
        fits[k] = dataclasses.replace(fo, shared=point, profile=pf, jackknife_shared=None)
        held = [c for c in cases if fold_of[c.test] == k]
        for c, m in zip(held, predict(held, fits[k], point, pf.mean), strict=True):
            pred[c.test] = {"after": m}
        per_fold[k] = {**{kk: v for kk, v in per_fold[k].items() if kk not in fo.shared and kk != "jackknife_point"}, **point,
                       "alpha_mean": pf.mean, "alpha_sd": pf.sd, "polished": {"from": float(start.value), "to": float(pf.value)}}
    return fits, total


def final_starts(cf: CampaignFit, own: Mapping[str, float], fold_points: Sequence[Mapping[str, float]]
                 ) -> tuple[list[tuple[str, dict[str, float]]], Any]:
    """Where the final model's line searches start: its own point ``own``, and the best of
    the folds' optima where that scores better on ``cf`` (the objective on all the tests).
    A fold's optimum was searched without its tests, but as a start for the fit on all
    the tests it is as good as any. The lines run from each, and the better end is kept:
    on the bundled lab (session 20) they ended at -47.6 from the model's own point and at
    -71.4 from fold 2's optimum (-62.6 there), while on the shared campaign ``topload``
    they ended at 6.0 from the model's own point and at 33.1 from fold 2's (37.0 there).

    Returns the starts, each with its name, and the profile at ``own``."""
    own_pf = cf.profile(dict(own))
    scored = [(float(cf.profile(dict(p)).value), k) for k, p in enumerate(fold_points)]
    starts = [("its own point", dict(own))]
    v0, k0 = min(scored, default=(math.inf, -1))
    if v0 < own_pf.value:
        starts.append((f"fold {k0 + 1}'s optimum ({v0:.4g})", dict(fold_points[k0])))
    return starts, own_pf


def polish_full(s: Any, model: list[str], full: FitOutcome, fold_fits: Sequence[FitOutcome] = ()) -> FitOutcome:
    """The accepted model's fit on all the tests after the line searches (from its own point
    and, where one scores better, from the best of ``fold_fits``' optima: :func:`final_starts`),
    for the next round of the campaign diagnose's search ``s`` to screen from. Why: a
    round's fit stops in a basin of the offset-alpha valley, and a candidate warm started
    there is scored against the model at that point. On the bundled lab (session 26) round 1
    accepted the axial load and its friction at a value of 111 on all the tests, where the
    line searches after the rounds reach -76; round 2 fitted the thread's speed weakening
    at s = 0.025 from 111 (session 12), while from the final model's point a coordinate
    search with it reached -130 against -86 without it. The folds are left as they are
    (their cross-validation is the round's)."""
    from capper_tune.identify.campaign import space_for

    cf = CampaignFit(full.cases, s.prior_cv, s.fidelity, centers=list(full.profile.alpha), vert=True, mean_prior=s.mean_prior)
    starts, own = final_starts(cf, full.shared, [fo.shared for fo in fold_fits])
    bar = progress_bar(desc="line searches", unit="point", enabled=s.progress, leave=False)
    ends = _from_starts(cf, starts, space_for(model), bar.update)
    bar.close()
    v_end, name, point, pf, _n = min(ends, key=lambda e: e[0])
    s.log(f"the model on all the tests before the next round, line searches from {name}: {own.value:.4g} -> {v_end:.4g} "
          f"({sum(e[4] for e in ends)} points)")
    return dataclasses.replace(full, shared=point, profile=pf) if pf.value < own.value else full


def _from_starts(cf: CampaignFit, starts: Sequence[tuple[str, dict[str, float]]], space: Mapping[str, tuple[float, float, bool]],
                 tick: Any, log: Any = None, own_value: float = math.nan) -> list[tuple[float, str, dict[str, float], Any, int]]:
    """:func:`polish` from each of :func:`final_starts`' starts on ``cf``; each end as (value,
    start's name, point, profile, points evaluated), logged against ``own_value`` if ``log``."""
    ends = []
    for name, first in starts:
        point, pf, _start, n_k = polish(cf, first, space, tick)
        ends.append((float(pf.value), name, point, pf, n_k))
        if log is not None:
            log(f"  the model on all the tests, from {name}: {own_value:.4g} -> {pf.value:.4g}")
    return ends


def polish_final(s: Any, model: list[str], full: FitOutcome, fits: list[FitOutcome], pred: dict[int, dict[str, Any]],
                  per_fold: list[dict[str, Any]], centers: Sequence[float], kappa: float, best_info: dict[str, Any] | None) -> tuple:
    """The final model's fit and its folds' (of the campaign diagnose's search ``s``) after the line searches of
    :mod:`capper_tune.identify.polish`, each on its own objective; the folds whose point
    moved predict their held-out tests again. Returns the fits, the predictions, the
    per-fold rows, the typical held-out loss and the final model's point record."""
    from capper_tune.identify.campaign import space_for

    def fit_of(fo: FitOutcome, cen: Sequence[float] | None = None) -> CampaignFit:
        return CampaignFit(fo.cases, s.prior_cv, s.fidelity, centers=list(fo.profile.alpha if cen is None else cen), vert=True,
                           mean_prior=s.mean_prior)

    def predict(held: Sequence[Any], fo: FitOutcome, point: Mapping[str, float], mean: float) -> list[dict[str, float]]:
        return s.predict(held, fo.settings, point, mean)

    before = s.heldout(pred)
    pred = {t: dict(v) for t, v in pred.items()}  # the base model's predictions stay as they were
    per_fold = [dict(r) for r in per_fold]
    s.log("line searches along the engagement offset and the slowing torque from the final model's folds' optima (polish.py):")
    space = space_for(model)
    # one bar over every point the line searches evaluate (their count is not known
    # beforehand: each Brent search stops at its tolerance)
    bar = progress_bar(desc="line searches", unit="point", enabled=s.progress, leave=False)
    tick = bar.update

    def log(msg: str) -> None:  # a line printed while the bar is up: clear it first, then redraw it
        with bar.external_write_mode():
            s.log(msg)

    fits, n = polish_folds(fits, s.cases, s.fold_of, fit_of, predict, pred, per_fold, log, space, tick)
    s._mend_failed_folds(fits, per_fold, model, {c.test: float(a) for c, a in zip(s.cases, full.profile.alpha, strict=True)}, kappa)
    # the model on all the tests, from its own point and, where it scores better on the
    # model's objective, from the best of the (polished) folds' optima; the better end is
    # kept (:func:`final_starts`)
    cf = fit_of(full, centers)
    starts, own = final_starts(cf, full.shared, [fo.shared for fo in fits])
    ends = _from_starts(cf, starts, space, tick, log, own.value)
    n_full = len(fits) + sum(e[4] for e in ends)
    bar.close()
    v_end, name, point, pf, _n = min(ends, key=lambda e: e[0])
    cur_cv = s.heldout(pred)
    s.log(f"  the model on all the tests: {own.value:.4g} -> {v_end:.4g} (from {name}); {n + n_full} points in all; "
          f"typical held-out loss {before:.4g} -> {cur_cv:.4g}")
    if pf.value < own.value:
        was = (best_info or {}).get("search")
        how = "the line searches" if name == "its own point" else f"the line searches from {name.split(' (')[0]}"
        full = dataclasses.replace(full, shared=point, profile=pf)
        best_info = {"round": (best_info or {}).get("round"), "search": f"{was + ', then ' if was else ''}{how}",
                     "value": float(pf.value), "fit_value": float(own.value)}
    return full, fits, pred, per_fold, cur_cv, best_info
