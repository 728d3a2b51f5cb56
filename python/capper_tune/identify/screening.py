"""The campaign diagnose's screening helpers: the start points of a candidate's search
(the model's optimum with the new effect off, :func:`off_point`, and at points of the new
parameters' ranges, :func:`warm_points`; the slowing-torque line search's start and bracket,
:func:`line_start`) and the scoring of the screened candidates against
the model's best known point (:func:`rescore`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from capper_tune.identify.campaign import space_for

__all__ = ["LINE_WIDEN", "line_start", "n_effect_dims", "off_point", "rescore", "warm_points"]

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
