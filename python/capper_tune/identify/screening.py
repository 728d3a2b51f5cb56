"""The campaign diagnose's screening helpers: the start points of a candidate's search
(the model's optimum with the new effect off, :func:`off_point`, and at points of the new
parameters' ranges, :func:`warm_points`; the slowing-torque line search's start and bracket,
:func:`line_start`) and the scoring of the screened candidates against
the model's best known point (:func:`rescore`); the final model's point (:func:`best_point`,
:func:`best_of_folds`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from capper_tune.identify.campaign import space_for

if TYPE_CHECKING:
    from capper_tune.identify.campaign import FitOutcome

__all__ = ["LINE_WIDEN", "best_of_folds", "best_point", "line_start", "n_effect_dims", "off_point", "rescore", "warm_points"]

#: the slowing-torque line search from a candidate's traced point
#: (:func:`~capper_tune.identify.campaign._line_search`) spans the slowing torques of
#: ``_Search.traced_point``'s points (the model's, its multiples and the recipe's), widened
#: by this factor either side: they bracket the valley, but it is narrower than their
#: spacing (on a foreign campaign with a triangle ripple, the traced ripple scored +235 at
#: 1.1 times the model's slowing torque, -72 at the recipe's, and -132 between them,
#: against the model's -86)
LINE_WIDEN = 0.15


def n_effect_dims(space: Any) -> int:
    """The effect parameters of a search space (its keys "<effect>.<param>")."""
    return sum(1 for k in space if "." in k)


def off_point(best: Mapping[str, float], space: Mapping[str, tuple]) -> list[dict[str, float]]:
    """The model's optimum with the new parameters where their effect does nothing (each
    parameter's ``off``, clipped into its range): the model the candidate extends, so that
    a candidate's optimum is never worse than the model's (its Delta BIC at most
    p ln(5 n)) where ``off`` is inside the range, and close to it where it is not."""
    from capper_tune.twin.effects import EFFECTS

    p = dict(best)
    for k, v in space.items():
        if k not in best and "." in k:
            e, name = k.split(".", 1)
            off = next(q.off for q in EFFECTS[e].params if q.name == name)
            p[k] = float(np.clip(off, float(v[0]), float(v[1])))
    return [p] if len(p) > len(best) else []


def rescore(screened: list[tuple[float, list[str], Any, dict[str, Any]]], cur_value: float, kappa: float, n_obs: int,
            value_without: Any) -> float:
    """Score each screened candidate against the model's own maximum as well as the round
    knows it, and return that value.

    A candidate's search also moves the model's parameters, and its optimum with the new
    effect taken out (``value_without(fo)``, the model's value there) is a point of the
    model. Where one scores better than the model's fit (``cur_value``), every candidate's
    Delta BIC = (V_cand - V_ref) / kappa + p ln(n_obs) is taken against the best such
    point (the likelihood ratio of nested models is taken at both maxima), so that what a
    search found for the model is not counted as the effect's. ``screened`` holds
    (Delta BIC, group, fit, row) and is updated in place (``row["delta_bic"]``,
    ``row["model_value_without"]``)."""
    ref = cur_value
    for _d, _g, fo, row in screened:
        row["model_value_without"] = float(value_without(fo))
        ref = min(ref, row["model_value_without"])
    if ref < cur_value:
        for i, (_d, group, fo, row) in enumerate(screened):
            row["delta_bic"] = (fo.profile.value - ref) / kappa + n_effect_dims(space_for(group)) * math.log(n_obs)
            screened[i] = (row["delta_bic"], group, fo, row)
    return ref


def warm_points(best: Mapping[str, float], space: Mapping[str, tuple]) -> list[dict[str, float]]:
    """The model's optimum with the new parameters at 10 %, 35 % and 65 % of their ranges
    (on the log for log parameters)."""
    out = []
    for u in (0.1, 0.35, 0.65):
        p = dict(best)
        for k, v in space.items():
            if k not in best:
                lo, hi = float(v[0]), float(v[1])
                lg = bool(v[2]) if len(v) > 2 else False
                p[k] = math.exp(math.log(lo) + u * math.log(hi / lo)) if lg else lo + u * (hi - lo)
        out.append(p)
    return out


def line_start(traced: Sequence[Mapping[str, float]]) -> tuple[Mapping[str, float] | None, tuple[float, float] | None]:
    """The start of the slowing-torque line search (the traced point: the first of
    ``_Search.traced_point``'s points) and its bracket (the span of their slowing torques,
    widened by LINE_WIDEN either side); (None, None) without a traced point."""
    ts = [float(p["slowing_torque_Nm"]) for p in traced if "slowing_torque_Nm" in p]
    if not ts:
        return None, None
    return traced[0], (min(ts) * (1.0 - LINE_WIDEN), max(ts) * (1.0 + LINE_WIDEN))


def best_point(full: FitOutcome, screened: Sequence[tuple[float, list[str], FitOutcome, dict[str, Any]]], sp_m: Mapping[str, tuple],
                rnd: int, local_profile: Any, centers: Sequence[float], log: Any) -> tuple[FitOutcome, dict[str, Any]]:
    """The final model at the best point of its own form that the last round found: the
    search of the candidate whose optimum, with its effect taken out, scores the model
    best (``model_value_without``, :func:`rescore`), re-profiled on the model's alpha grids:
    the full-data estimate, its samples' alphas and the jackknife's centre (its value below
    the model's own fit: the better optimum of the same objective). The folds are moved by
    :meth:`_Search.fold_best_points`, from their own searches."""
    _d, group, fo, row = min(screened, key=lambda x: x[3]["model_value_without"])
    point = dataclasses.replace(full, shared={k: fo.shared[k] for k in sp_m})
    point = dataclasses.replace(point, profile=local_profile(point, centers))
    log(f"final model: the best point of its form found in round {rnd + 1} ({'+'.join(group)}'s search with its effect out), "
        f"value {point.profile.value:.4g} against its own fit's {full.profile.value:.4g}")
    return point, {"round": rnd + 1, "search": "+".join(group), "value": float(point.profile.value), "fit_value": float(full.profile.value),
                   "group": group, "fit": fo}


def best_of_folds(full: FitOutcome, fits: Sequence[FitOutcome], local_profile: Any, centers: Sequence[float], log: Any
                  ) -> tuple[FitOutcome, dict[str, Any]] | None:
    """The final model at the best of its own point and its folds' optima, each scored on
    all the tests (``local_profile`` on the model's alpha grids around ``centers``), or
    None where its own point scores best.

    A fold's optimum was searched without the fold's tests. As a start point for the fit on
    all the tests it is as good as any, since that fit sees every test anyway; the folds'
    held-out predictions keep their own optima. On the bundled lab (session 19) fold 2's
    optimum scored -28.8 on all 20 tests against the final model's 34.3: the fit on all the
    tests had stopped in a worse basin of the same objective."""
    own = local_profile(full, centers)
    best = None
    for k, fo in enumerate(fits):
        point = dataclasses.replace(full, shared=dict(fo.shared))
        pf = local_profile(point, centers)
        if pf.value < (best[0] if best is not None else own.value):
            best = (float(pf.value), k, point, pf)
    if best is None:
        log(f"final model: no fold's optimum scores better on all the tests than its own point ({own.value:.4g})")
        return None
    v, k, point, pf = best
    log(f"final model: fold {k + 1}'s optimum scores {v:.4g} on all the tests against the model's own point's {own.value:.4g}: taken")
    return dataclasses.replace(point, profile=pf), {"round": None, "search": f"fold {k + 1}'s optimum", "value": v, "fit_value": float(own.value)}
