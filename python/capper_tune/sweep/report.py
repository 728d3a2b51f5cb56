"""The sweep report: the robust best recipes and the Pareto front, JSON-ready."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pandas as pd

from capper_tune.sweep.run import SweepResult
from capper_tune.sweep.spec import OBJECTIVES, RECIPE_COLUMNS, SweepSpec
from capper_tune.sweep.trials import _num_attr

__all__ = ["sweep_report"]



def _recipe_entry(row: Mapping[str, Any], spec: SweepSpec) -> dict[str, Any]:
    r = {
        "recipe": int(row["recipe"]),
        "trial": None if pd.isna(row.get("trial")) else int(row["trial"]),
        "settings": {c: _num_attr(row[c]) for c in (*RECIPE_COLUMNS, "slowing_torque_model_Nm")},
        "objectives": {o: _num_attr(row[f"obj_{o}"]) for o in OBJECTIVES},
        "closure_torque_Nm": {s: _num_attr(row[f"closure_torque_Nm_{s}"]) for s in ("mean", "std", "min", "max")},
        "cycle_time_s": {s: _num_attr(row[f"cycle_time_s_{s}"]) for s in ("mean", "std", "max")},
        "angle_past_engagement_deg": {s: _num_attr(row[f"angle_past_engagement_deg_{s}"]) for s in ("mean", "std")},
        "in_window_fraction": _num_attr(row["in_window_fraction"]),
        "failed_runs": int(row["failed_runs"]),
    }
    return r


def sweep_report(res: SweepResult, top: int = 10) -> dict[str, Any]:
    """The JSON report: robust best recipes (every draw stopped inside the torque window;
    then the shortest mean cycle time, then the smallest angle spread), the Pareto front of
    mean cycle time against torque-window error with the spread, and the bookkeeping."""
    rec, spec = res.recipes, res.spec
    robust = _robust(rec).sort_values(["obj_cycle_time_s", "obj_angle_spread_deg"], kind="stable")
    best: dict[str, Any]
    if robust.empty:
        near = rec.sort_values(["in_window_fraction", "obj_cycle_time_s"], ascending=[False, True], kind="stable").head(top)
        best = {"count": 0, "message": "no recipe kept every draw inside the torque window",
                "closest": [_recipe_entry(r, spec) for r in near.to_dict("records")]}
    else:
        best = {"count": len(robust), "recipes": [_recipe_entry(r, spec) for r in robust.head(top).to_dict("records")]}
    front = rec[rec["pareto"]].sort_values("obj_cycle_time_s", kind="stable")
    rfront = rec[rec["robust_pareto"]].sort_values("obj_cycle_time_s", kind="stable")
    n_runs = len(res.frame)
    return {
        "spec": spec.as_dict(),
        "spec_file": spec.source or "(bundled default)",
        "key": res.key,
        "twin": res.twin.describe(),
        "draws": {"alpha_sd": float(spec.alpha_std_scale * res.twin.alpha_std_rel * res.twin.alpha),
                  "alpha": res.twin.alpha_draws(spec.alpha_std_scale),
                  "engagement_deg": list(spec.engagement_deg or (0.0, 360.0 / res.twin.config.machine.container.thread_starts)),
                  "common_random_numbers": True},
        "objectives": {o: OBJECTIVES[o] for o in spec.objectives},
        "counts": {"recipes": len(rec), "samples": spec.samples, "runs": n_runs,
                   "failed_runs": int(rec["failed_runs"].sum()),
                   "errored_runs": int(res.frame["error"].notna().sum()) if n_runs else 0,
                   "runs_simulated": res.runs_simulated, "runs_reused": res.runs_reused},
        "study": {"name": res.study.study_name, "trials": int(rec["trial"].notna().sum()), "directions": list(spec.objectives)},
        "executor": res.where,
        "timings_s": res.timings,
        "runs_per_s": res.runs_simulated / res.timings["total_s"] if res.timings.get("total_s") else None,
        "robust_best": best,
        "pareto_front": {"x": "cycle_time_s", "y": "torque_error_Nm",
                         "recipes": [_recipe_entry(r, spec) for r in front.to_dict("records")]},
        "robust_front": {"x": "cycle_time_s", "y": "angle_spread_deg", "among": "robust recipes",
                         "recipes": [_recipe_entry(r, spec) for r in rfront.to_dict("records")]},
    }


def _robust(rec: pd.DataFrame) -> pd.DataFrame:
    """Recipes whose every draw stopped inside the torque window."""
    return rec[(rec["in_window_fraction"] >= 1.0) & (rec["failed_runs"] == 0)]


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return _num_attr(x)
