"""The sweep's statistics on hand-built run frames with answers worked out by hand:
``recipe_stats`` (the objectives and their failure penalties, the in-window fraction, the
outcome statistics over the draws that stopped), ``pareto_mask`` against brute force on
random point sets with ties and duplicates, and the report's robust best recipes, robust
front and "closest" fallback.

Every expected number below is written out from the construction (the sums are in the
comments); the tolerances are float64 round-off (rel 1e-12) since nothing is simulated.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from capper_tune.sweep.report import _robust, sweep_report
from capper_tune.sweep.runs import OUTCOMES
from capper_tune.sweep.spec import RECIPE_COLUMNS, ParamRange, SweepSpec
from capper_tune.sweep.stats import _batch_frame, pareto_mask, recipe_stats

EPS = 1e-12
LO, HI = 1.7, 2.0
ENG = np.array([10.0, 20.0, 30.0])  # the three draws' engagement angles [deg]
NAN = math.nan


def _spec(samples: int = 3) -> SweepSpec:
    return SweepSpec(params=(ParamRange("head_speed_rpm", 250.0, 450.0),), samples=samples, torque_window_Nm=(LO, HI))


#: per recipe: cam speed [deg/s] and per draw (closure torque, cycle time, angle past
#: engagement, peak rot torque, stalled, error)
RECIPES = {
    # all stop inside the window
    0: (180.0, [(1.80, 0.50, 100.0, 2.1, 1, None), (1.90, 0.52, 102.0, 2.2, 1, None), (1.75, 0.54, 104.0, 2.0, 1, None)]),
    # one draw never stops (its 5 Nm closure torque must be ignored); two stop outside the window
    1: (180.0, [(2.10, 0.40, 105.0, 2.3, 1, None), (1.60, 0.45, 105.0, 2.4, 1, None), (5.00, 9.99, 300.0, 2.9, 0, None)]),
    # one stops inside, one errors (nothing returned), one never stops
    2: (240.0, [(1.95, 0.30, 101.0, 2.0, 1, None), (NAN, NAN, NAN, NAN, 0, "diverged at t=0.1 s"), (NAN, NAN, NAN, 2.5, 0, None)]),
    # every run errors
    3: (240.0, [(NAN, NAN, NAN, NAN, 0, "boom")] * 3),
    # all stop inside, on both edges of the window (inclusive)
    4: (200.0, [(1.70, 0.45, 100.0, 2.0, 1, None), (2.00, 0.47, 110.0, 2.0, 1, None), (1.85, 0.49, 120.0, 2.0, 1, None)]),
    # all stop inside, slower than 4 with the same spread: dominated on the robust front
    5: (180.0, [(1.80, 0.58, 90.0, 2.0, 1, None), (1.80, 0.60, 100.0, 2.0, 1, None), (1.80, 0.62, 110.0, 2.0, 1, None)]),
}


def _frame(recipes: dict = RECIPES) -> pd.DataFrame:
    ids = np.array(sorted(recipes))
    rec = pd.DataFrame({c: np.full(len(ids), 1.0) for c in RECIPE_COLUMNS}, index=ids)
    rec["cam_speed_deg_s"] = [recipes[r][0] for r in ids]
    vals, errs = [], []
    for r in ids:
        for j, (tq, cyc, past, pk, st, err) in enumerate(recipes[r][1]):
            row = dict.fromkeys(OUTCOMES, NAN)
            row.update(closure_torque_Nm=tq, cycle_time_s=cyc, final_wrap_angle_deg=past + ENG[j], peak_rot_torque_Nm=pk,
                       peak_vert_torque_Nm=pk + 10.0, closure_time_ms=cyc * 100.0, stalled=float(st))
            vals.append([row[c] for c in OUTCOMES])
            errs.append(err)
    m = len(recipes[ids[0]][1])
    dr = pd.DataFrame({"alpha": [1.1, 1.15, 1.2][:m], "engagement_angle_deg": ENG[:m]})
    return _batch_frame(rec, ids, dr, np.full(len(ids), 0.6), np.array(vals), errs, (LO, HI))


@pytest.fixture(scope="module")
def stats() -> pd.DataFrame:
    return recipe_stats(_frame(), _spec()).set_index("recipe")


def test_batch_frame_derived_columns():
    f = _frame()
    assert len(f) == 18 and f["recipe"].tolist() == [r for r in range(6) for _ in range(3)]
    assert f["sample"].tolist() == [0, 1, 2] * 6
    assert np.allclose(f["angle_past_engagement_deg"][:3], [100.0, 102.0, 104.0], rtol=EPS)
    # in window: stopped and inside [1.7, 2.0], edges included; never for a run that did not stop
    assert f["in_window"].tolist() == [True, True, True, False, False, False, True, False, False,
                                       False, False, False, True, True, True, True, True, True]
    assert f["error"].isna().tolist() == [True] * 7 + [False] + [True] + [False] * 3 + [True] * 6


def test_torque_error_objective_and_its_failure_penalty(stats):
    s = stats["obj_torque_error_Nm"]
    assert s[0] == 0.0 and s[4] == 0.0 and s[5] == 0.0  # inside the window, edges included
    # 2.1 -> 0.1 above, 1.6 -> 0.1 below, a failure counts as the window's low end 1.7
    assert s[1] == pytest.approx((0.1 + 0.1 + 1.7) / 3, rel=1e-9)
    assert s[2] == pytest.approx((0.0 + 1.7 + 1.7) / 3, rel=EPS)
    assert s[3] == pytest.approx(1.7, rel=EPS)


def test_cycle_time_objective_and_its_failure_penalty(stats):
    s = stats["obj_cycle_time_s"]
    assert s[0] == pytest.approx(0.52, rel=EPS)
    # a failure costs one cam revolution: 360 / 180 = 2 s, 360 / 240 = 1.5 s
    assert s[1] == pytest.approx((0.40 + 0.45 + 2.0) / 3, rel=EPS)
    assert s[2] == pytest.approx((0.30 + 1.5 + 1.5) / 3, rel=EPS)
    assert s[3] == pytest.approx(1.5, rel=EPS)


def test_angle_spread_is_the_population_sd_and_360_below_two_stops(stats):
    s = stats["obj_angle_spread_deg"]
    # ddof = 0 over the draws that stopped: 100, 102, 104 -> sqrt(8/3) (ddof = 1 would give 2)
    assert s[0] == pytest.approx(math.sqrt(8.0 / 3.0), rel=EPS)
    assert s[4] == pytest.approx(math.sqrt(200.0 / 3.0), rel=EPS)
    assert s[1] == 0.0  # two stopped draws, both 105 past engagement; the 300 of the failure is ignored
    assert s[2] == 360.0 and s[3] == 360.0  # one / no stopped draw
    # one draw per recipe: no spread to speak of, the objective is 0
    one = {r: (c, d[:1]) for r, (c, d) in RECIPES.items()}
    s1 = recipe_stats(_frame(one), _spec(samples=1)).set_index("recipe")["obj_angle_spread_deg"]
    assert (s1 == 0.0).all()


def test_in_window_fraction_failures_and_outcome_statistics(stats):
    assert stats["in_window_fraction"].tolist() == pytest.approx([1.0, 0.0, 1.0 / 3.0, 0.0, 1.0, 1.0], rel=EPS)
    assert stats["failed_runs"].tolist() == [0, 1, 2, 3, 0, 0]
    assert stats["violation"].tolist() == pytest.approx([0.0, 1.0, 2.0 / 3.0, 1.0, 0.0, 0.0], rel=EPS)
    # event outcomes over the draws that stopped only
    assert stats.loc[1, "closure_torque_Nm_mean"] == pytest.approx(1.85, rel=EPS)
    assert stats.loc[1, "closure_torque_Nm_max"] == 2.10 and stats.loc[1, "closure_torque_Nm_min"] == 1.60
    assert stats.loc[1, "closure_torque_Nm_std"] == pytest.approx(0.25, rel=1e-9)  # ddof 0 of (2.1, 1.6)
    assert stats.loc[0, "cycle_time_s_max"] == 0.54
    assert math.isnan(stats.loc[3, "closure_torque_Nm_mean"])
    # peaks over every run that returned (also the one that never stopped), not the errored ones
    assert stats.loc[1, "peak_rot_torque_Nm_max"] == 2.9
    assert stats.loc[2, "peak_rot_torque_Nm_max"] == 2.5
    assert stats.loc[2, "peak_vert_torque_Nm_max"] == 12.5
    # nothing returned: the finite fallback of 1e3
    assert stats.loc[3, "obj_peak_rot_torque_Nm"] == 1e3 and stats.loc[3, "obj_peak_vert_torque_Nm"] == 1e3
    assert stats.loc[0, "obj_peak_rot_torque_Nm"] == 2.2
    # every objective is finite, as optuna needs
    obj = stats[[c for c in stats.columns if c.startswith("obj_")]]
    assert np.isfinite(obj.to_numpy(dtype=float)).all()
    # the recipe's settings are carried over
    assert stats["cam_speed_deg_s"].tolist() == [180.0, 180.0, 240.0, 240.0, 200.0, 180.0]


def test_recipe_stats_do_not_depend_on_the_row_order():
    f = _frame()
    a = recipe_stats(f, _spec())
    b = recipe_stats(f.sample(frac=1.0, random_state=7), _spec())
    pd.testing.assert_frame_equal(a, b)


# --- the Pareto mask --------------------------------------------------------------------


def _brute_pareto(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """i is kept iff no point dominates it (<= in both, < in one) and no earlier point is
    identical to it (ties: the first is kept)."""
    n = len(x)
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        for j in range(n):
            if j == i:
                continue
            dom = x[j] <= x[i] and y[j] <= y[i] and (x[j] < x[i] or y[j] < y[i])
            dup = x[j] == x[i] and y[j] == y[i] and j < i
            if dom or dup:
                keep[i] = False
    return keep


@pytest.mark.parametrize("seed", range(40))
def test_pareto_mask_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    if seed % 2:  # small integers: many ties in x, in y and exact duplicates
        x, y = rng.integers(0, 6, n).astype(float), rng.integers(0, 6, n).astype(float)
    else:
        x, y = rng.random(n), rng.random(n)
    np.testing.assert_array_equal(pareto_mask(x, y), _brute_pareto(x, y))


def test_pareto_mask_ties_and_duplicates_by_hand():
    x = np.array([1.0, 1.0, 2.0, 0.5, 1.0, 3.0, 0.5])
    y = np.array([2.0, 1.0, 1.0, 3.0, 1.0, 0.5, 3.0])
    # (1,1) at 1 dominates (1,2) and (2,1); its duplicate at 4 is dropped; (0.5,3) at 3 kept,
    # its duplicate at 6 dropped; (3,0.5) kept
    assert pareto_mask(x, y).tolist() == [False, True, False, True, False, True, False]
    assert pareto_mask(np.array([]), np.array([])).tolist() == []


# --- the report -------------------------------------------------------------------------


def _result(rec: pd.DataFrame, frame: pd.DataFrame, spec: SweepSpec) -> SimpleNamespace:
    twin = SimpleNamespace(describe=lambda: {"test": 6}, alpha=1.15, alpha_std_rel=0.03,
                           alpha_draws=lambda scale=1.0: {"from": "tester spread", "sd": 1.15 * 0.03 * scale},
                           config=SimpleNamespace(machine=SimpleNamespace(container=SimpleNamespace(thread_starts=2))))
    return SimpleNamespace(recipes=rec, spec=spec, frame=frame, key="k", twin=twin, study=SimpleNamespace(study_name="s"),
                           runs_simulated=len(frame), runs_reused=0, where="local", timings={"total_s": 2.0})


def _with_fronts(rec: pd.DataFrame, pareto: list[int], robust_pareto: list[int]) -> pd.DataFrame:
    rec = rec.copy()
    rec["trial"] = pd.array(range(len(rec)), dtype="Int64")
    rec["pareto"] = rec["recipe"].isin(pareto)
    rec["robust_pareto"] = rec["recipe"].isin(robust_pareto)
    return rec


def test_report_robust_best_and_fronts():
    f, spec = _frame(), _spec()
    rec = recipe_stats(f, spec)
    assert _robust(rec)["recipe"].tolist() == [0, 4, 5]
    # the fronts by hand: over all recipes (cycle, torque error) 4 = (0.47, 0) dominates all;
    # among the robust ones (cycle, spread) 0 = (0.52, 1.63) and 4 = (0.47, 8.16) are not
    # dominated, 5 = (0.60, 8.16) is (a tie in spread with 4, slower)
    rob = rec[rec["recipe"].isin([0, 4, 5])]
    assert rec["recipe"][pareto_mask(rec["obj_cycle_time_s"].to_numpy(), rec["obj_torque_error_Nm"].to_numpy())].tolist() == [4]
    assert rob["recipe"][pareto_mask(rob["obj_cycle_time_s"].to_numpy(), rob["obj_angle_spread_deg"].to_numpy())].tolist() == [0, 4]
    rep = sweep_report(_result(_with_fronts(rec, [4], [0, 4]), f, spec))
    rb = rep["robust_best"]
    assert rb["count"] == 3
    # ordered by mean cycle time, then spread
    assert [r["recipe"] for r in rb["recipes"]] == [4, 0, 5]
    assert rb["recipes"][0]["objectives"]["cycle_time_s"] == pytest.approx(0.47, rel=EPS)
    assert rb["recipes"][0]["closure_torque_Nm"]["min"] == 1.7 and rb["recipes"][0]["closure_torque_Nm"]["max"] == 2.0
    assert [r["recipe"] for r in rep["robust_front"]["recipes"]] == [4, 0]
    assert [r["recipe"] for r in rep["pareto_front"]["recipes"]] == [4]
    assert rep["counts"] == {"recipes": 6, "samples": 3, "runs": 18, "failed_runs": 6, "errored_runs": 4,
                             "runs_simulated": 18, "runs_reused": 0}
    # the draws' engagement: one thread turn of a two-start thread when the spec gives none
    assert rep["draws"]["engagement_deg"] == [0.0, 180.0]
    assert rep["draws"]["alpha_sd"] == pytest.approx(0.03 * 1.15, rel=EPS)
    # JSON-ready: NaN statistics of the all-errored recipe 3 are not in the robust list, and
    # the objectives reported are the finite ones
    assert rep["runs_per_s"] == pytest.approx(9.0, rel=EPS)
    # the top-k cut keeps the order
    assert [r["recipe"] for r in sweep_report(_result(_with_fronts(rec, [4], [0, 4]), f, spec), top=2)["robust_best"]["recipes"]] == [4, 0]


def test_report_closest_fallback_when_no_recipe_is_robust():
    keep = {r: RECIPES[r] for r in (1, 2, 3)}
    f, spec = _frame(keep), _spec()
    rec = recipe_stats(f, spec)
    # a recipe whose draws were all in the window but one failed is not robust either
    extra = rec[rec["recipe"] == 2].assign(recipe=9, in_window_fraction=1.0, failed_runs=1)
    rec = pd.concat([rec, extra], ignore_index=True)
    assert _robust(rec).empty
    rep = sweep_report(_result(_with_fronts(rec, [1], []), f, spec))
    rb = rep["robust_best"]
    assert rb["count"] == 0 and "recipes" not in rb
    assert rb["message"] == "no recipe kept every draw inside the torque window"
    # closest: the largest in-window fraction first (9: 1.0, 2: 1/3), then ties (1 and 3 at 0)
    # by the shorter mean cycle time (0.95 s before 1.5 s)
    assert [r["recipe"] for r in rb["closest"]] == [9, 2, 1, 3]
    assert rep["robust_front"]["recipes"] == []
    assert [r["in_window_fraction"] for r in rb["closest"]] == pytest.approx([1.0, 1.0 / 3.0, 0.0, 0.0], rel=EPS)
    # the NaN statistics of recipe 3 (no run returned) are JSON nulls, not NaN
    r3 = rb["closest"][3]
    assert r3["closure_torque_Nm"]["mean"] is None and r3["objectives"]["torque_error_Nm"] == pytest.approx(1.7, rel=EPS)


def test_angle_spread_of_two_draws_is_half_their_difference():
    two = {r: (c, d[:2]) for r, (c, d) in RECIPES.items()}
    s = recipe_stats(_frame(two), _spec(samples=2)).set_index("recipe")["obj_angle_spread_deg"]
    assert s[0] == pytest.approx(1.0, rel=EPS)  # 100, 102: population sd 1 (ddof 1 would give sqrt 2)
    assert s[4] == pytest.approx(5.0, rel=EPS)  # 100, 110
    assert s[2] == 360.0  # one of two stopped


def test_report_top_cut_source_and_bookkeeping():
    many = {r: (180.0 + r, RECIPES[0][1]) for r in range(12)}  # 12 robust recipes, cycle times equal
    f, spec = _frame(many), _spec()
    rec = recipe_stats(f, spec)
    rep = sweep_report(_result(_with_fronts(rec, [0], [0]), f, spec))
    assert rep["robust_best"]["count"] == 12
    assert [r["recipe"] for r in rep["robust_best"]["recipes"]] == list(range(10))  # the default top 10, stable order
    assert rep["spec_file"] == "(bundled default)"  # a spec built in code has no file
    assert rep["draws"]["common_random_numbers"] is True  # every recipe saw the same draws
    assert rep["study"] == {"name": "s", "trials": 12, "directions": ["torque_error_Nm", "cycle_time_s", "angle_spread_deg"]}


def test_report_of_an_empty_sweep():
    f = _frame().iloc[:0]
    spec = _spec()
    rec = recipe_stats(_frame(), spec).iloc[:0]
    rep = sweep_report(_result(_with_fronts(rec, [], []), f, spec))
    assert rep["counts"]["runs"] == 0 and rep["counts"]["errored_runs"] == 0 and rep["counts"]["failed_runs"] == 0
    assert rep["robust_best"]["count"] == 0 and rep["robust_best"]["closest"] == []
    assert rep["pareto_front"]["recipes"] == []
