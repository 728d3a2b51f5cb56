"""A recipe as an optuna trial: its parameters, objective values, constraint and user
attributes, written through optuna's public ``add_trials`` (or :mod:`capper_tune.trial_rows`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import optuna
import pandas as pd

from capper_tune.sweep.runs import STAT_OUTCOMES
from capper_tune.sweep.spec import RECIPE_COLUMNS, SweepSpec
from capper_tune.sweep.stats import recipe_stats
from capper_tune.trial_rows import store_trials as _store_trials


def _num_attr(x: Any) -> Any:
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer | np.bool_):
        return x.item()
    return x


def _trial_attrs(row: Mapping[str, Any], key: str) -> dict[str, Any]:
    """User attrs of a recipe's trial: the outcome statistics over the draws, its full
    recipe, the robustness counts, and its place in the sweep."""
    attrs: dict[str, Any] = {
        c: {s: _num_attr(row[f"{c}_{s}"]) for s in ("mean", "std", "min", "max")} for c in STAT_OUTCOMES
    }
    attrs["in_window_fraction"] = _num_attr(row["in_window_fraction"])
    attrs["failed_runs"] = int(row["failed_runs"])
    attrs["recipe_settings"] = {c: _num_attr(row[c]) for c in (*RECIPE_COLUMNS, "slowing_torque_model_Nm")}
    attrs["sweep"] = {"key": key, "recipe": int(row["recipe"])}
    return attrs


def _constraint_attr(row: Mapping[str, Any]) -> dict[str, Any]:
    """The torque-window constraint (feasible <= 0: every draw stopped inside the window),
    stored where optuna's constrained samplers store it and optuna-dashboard reads it."""
    return {"constraints": (float(row["violation"]),)}


def _values(row: Mapping[str, Any], spec: SweepSpec) -> list[float]:
    return [float(row[f"obj_{o}"]) for o in spec.objectives]


def _study_recipes(study: optuna.Study, key: str) -> dict[int, int]:
    """recipe index -> trial number of this sweep's complete trials."""
    out = {}
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)):
        sw = t.user_attrs.get("sweep")
        if isinstance(sw, dict) and sw.get("key") == key:
            out[int(sw["recipe"])] = t.number
    return out


def _add_trials(study: optuna.Study, spec: SweepSpec, key: str, part: pd.DataFrame, have: dict[int, int]) -> int:
    """Trials for the recipes of a part that the study does not hold yet."""
    st = recipe_stats(part, spec)
    st = st[~st["recipe"].isin(list(have))]
    if st.empty:
        return 0
    dists: dict[str, optuna.distributions.BaseDistribution] = {p.name: p.distribution() for p in spec.swept}
    trials = []
    for row in st.to_dict("records"):
        params = {p.name: float(np.clip(row[p.name], p.low, p.high)) for p in spec.swept}
        trials.append(optuna.trial.create_trial(params=params, distributions=dists, values=_values(row, spec),
                                                user_attrs=_trial_attrs(row, key), system_attrs=_constraint_attr(row)))
    numbers = _store_trials(study, trials) or [-1] * len(trials)
    for r, num in zip(st["recipe"], numbers, strict=True):
        have[int(r)] = num  # -1: recorded; run_sweep reads the trial numbers back at the end
    return len(trials)
