"""Outcome statistics: the per-run frame of a batch, each recipe's statistics over its
draws (the objectives), and the Pareto mask.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from capper_tune.sweep.runs import _PEAK_FALLBACK, OUTCOMES, STAT_OUTCOMES
from capper_tune.sweep.spec import RECIPE_COLUMNS, SweepSpec

__all__ = ["pareto_mask", "recipe_stats"]



# --------------------------------------------------------------------------------------
# statistics, study trials
# --------------------------------------------------------------------------------------


def _batch_frame(recipes: pd.DataFrame, rows: np.ndarray, dr: pd.DataFrame, slowing_model: np.ndarray,
                 vals: np.ndarray, errs: list[str | None], window: tuple[float, float],
                 trials: Sequence[int] | None = None) -> pd.DataFrame:
    """The parquet rows of a batch: recipes ``rows`` x every draw, recipe-major."""
    m = len(dr)
    rr = np.repeat(rows, m)
    d: dict[str, Any] = {"recipe": rr.astype(np.int64), "sample": np.tile(np.arange(m, dtype=np.int64), len(rows))}
    if trials is not None:
        d["trial"] = np.repeat(np.asarray(trials, dtype=np.int64), m)
    pos = recipes.index.get_indexer(rows)
    for c in RECIPE_COLUMNS:
        d[c] = np.repeat(recipes[c].to_numpy()[pos], m)
    d["slowing_torque_model_Nm"] = np.repeat(slowing_model[pos], m)
    d["alpha"] = np.tile(dr["alpha"].to_numpy(), len(rows))
    d["engagement_angle_deg"] = np.tile(dr["engagement_angle_deg"].to_numpy(), len(rows))
    for j, c in enumerate(OUTCOMES):
        d[c] = vals[:, j]
    stalled = vals[:, OUTCOMES.index("stalled")] > 0.5
    d["stalled"] = stalled
    d["angle_past_engagement_deg"] = d["final_wrap_angle_deg"] - d["engagement_angle_deg"]
    tq = d["closure_torque_Nm"]
    with np.errstate(invalid="ignore"):
        d["in_window"] = stalled & (tq >= window[0]) & (tq <= window[1])
    d["error"] = pd.array(errs, dtype="string")
    return pd.DataFrame(d)


def recipe_stats(frame: pd.DataFrame, spec: SweepSpec) -> pd.DataFrame:
    """One row per recipe: its settings, the statistics of the outcomes over its draws
    (``<outcome>_mean/_std/_min/_max``), ``in_window_fraction``, ``failed_runs`` and the
    objective values (``obj_<name>``, finite; see the module docstring for the penalties).
    """
    lo, hi = spec.torque_window_Nm
    f = frame.sort_values(["recipe", "sample"], kind="stable")
    g = f.groupby("recipe", sort=True)
    first = g.first()
    out = pd.DataFrame(index=first.index)
    for c in (*RECIPE_COLUMNS, "slowing_torque_model_Nm"):
        out[c] = first[c]
    if "trial" in f:
        out["trial"] = first["trial"]
    ok = f["stalled"].to_numpy() & f["error"].isna().to_numpy()
    fv = f.assign(_ok=ok)
    for c in STAT_OUTCOMES:
        # peaks: every run that returned; event outcomes: the runs that stopped
        x = fv[c].where(fv["error"].isna() if c.startswith("peak_") else fv["_ok"])
        gx = x.groupby(f["recipe"])
        out[f"{c}_mean"] = gx.mean()
        out[f"{c}_std"] = gx.std(ddof=0)
        out[f"{c}_min"] = gx.min()
        out[f"{c}_max"] = gx.max()
    out["in_window_fraction"] = g["in_window"].mean()
    out["failed_runs"] = pd.Series(~ok, index=f.index).groupby(f["recipe"]).sum().astype(np.int64)
    tq = fv["closure_torque_Nm"].to_numpy()
    with np.errstate(invalid="ignore"):
        err = np.where(ok, np.maximum(np.maximum(lo - tq, tq - hi), 0.0), lo)
    cyc = np.where(ok, fv["cycle_time_s"].to_numpy(), 360.0 / fv["cam_speed_deg_s"].to_numpy())
    out["obj_torque_error_Nm"] = pd.Series(err, index=f.index).groupby(f["recipe"]).mean()
    out["obj_cycle_time_s"] = pd.Series(cyc, index=f.index).groupby(f["recipe"]).mean()
    n_ok = fv.groupby("recipe")["_ok"].sum()
    spread = out["angle_past_engagement_deg_std"].where(n_ok >= 2, 360.0)
    out["obj_angle_spread_deg"] = spread if spec.samples > 1 else 0.0
    for c in ("peak_rot_torque_Nm", "peak_vert_torque_Nm"):
        out[f"obj_{c}"] = out[f"{c}_max"].fillna(_PEAK_FALLBACK)
    out["violation"] = 1.0 - out["in_window_fraction"]
    return out.reset_index()


# --------------------------------------------------------------------------------------
# report and plots
# --------------------------------------------------------------------------------------


def pareto_mask(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Points not dominated when minimising both x and y (ties: the first is kept)."""
    order = np.lexsort((y, x))
    mask = np.zeros(len(x), dtype=bool)
    best = math.inf
    for i in order:
        if y[i] < best:
            mask[i] = True
            best = y[i]
    return mask
