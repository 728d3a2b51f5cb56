"""``capper-tune sweep`` and ``capper-tune dashboard``: spec validation, the run dicts, a
small seeded sweep (parquet, study, report), resume after an interruption, the Dask path
against a real LocalCluster, and the dashboard's server arguments and a live server."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import capper_tune as ct
import numpy as np
import optuna
import pandas as pd
import pytest
from capper_tune import sweep as sw
from capper_tune.cli import build_parser, main
from capper_tune.errors import InputError
from capper_tune.identify.fit import run_fit
from capper_tune.sweep import runs as sweep_runs
from capper_tune.trial_rows import store_trials as _store_trials

SMALL_SPEC = """
name = "small"
[twin]
test = 6
diagnose_report = ""
[sampling]
sampler = "{sampler}"
recipes = {recipes}
samples = {samples}
seed = 3
batch_runs = {batch_runs}
[params]
head_speed_rpm = {{ low = 250.0, high = 450.0 }}
closure_speed_rpm = {{ low = 40.0, high = 100.0 }}
slowing_torque_Nm = {{ low = 0.4, high = 0.9 }}
current_limit_rot_A = {{ low = 1.8, high = 2.3 }}
rotation_start_cam_deg = 45.0
[objectives]
torque_window_Nm = [1.7, 2.0]
minimize = ["torque_error_Nm", "cycle_time_s", "angle_spread_deg"]
"""

RUN_COLUMNS = ["recipe", "sample", "cam_speed_deg_s", "gearing_factor", "head_speed_rpm", "closure_speed_rpm",
               "slowing_torque_Nm", "current_limit_rot_A", "rotation_start_cam_deg", "alpha", "engagement_angle_deg",
               "closure_torque_Nm", "final_wrap_angle_deg", "closure_time_ms", "cycle_time_s", "peak_rot_torque_Nm",
               "peak_vert_torque_Nm", "stalled", "in_window", "error"]


def small_spec(tmp: Path, sampler: str = "sobol", recipes: int = 12, samples: int = 3, batch_runs: int = 9) -> Path:
    text = SMALL_SPEC.format(sampler=sampler, recipes=recipes, samples=samples, batch_runs=batch_runs)
    p = tmp / f"spec_{sampler}_{recipes}x{samples}.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def lab():
    return ct.load_lab()


@pytest.fixture(scope="module")
def storage(tmp_path_factory, lab) -> str:
    """A storage holding a short fit-test-6 study (the sweeps reuse it without new trials)."""
    url = f"sqlite:///{tmp_path_factory.mktemp('studies') / 'capper.db'}"
    run_fit(lab, 6, trials=6, storage=url, progress=False)
    return url


@pytest.fixture(scope="module")
def twin(lab, storage) -> sw.Twin:
    return sw.fitted_twin(lab, 6, storage=storage, diagnose_report="", progress=False, log=lambda s: None)


def _count_runs(monkeypatch) -> list[int]:
    """Count the runs that reach the core through capper_tune.sweep.runs.run_chunk."""
    counted: list[int] = []
    real = sw.run_chunk

    def counting(base, overrides, fidelity, threads):
        counted.append(len(overrides))
        return real(base, overrides, fidelity, threads)

    monkeypatch.setattr(sweep_runs, "run_chunk", counting)
    return counted


# --- the spec -------------------------------------------------------------------------


def test_default_spec_is_valid_and_small_enough():
    s = sw.load_spec()
    assert s.name == "default" and s.sampler == "sobol"
    assert {p.name for p in s.swept} == {"head_speed_rpm", "closure_speed_rpm", "slowing_torque_Nm",
                                         "current_limit_rot_A", "rotation_start_cam_deg"}
    assert s.n_recipes * s.samples <= 5000  # the no-argument sweep must stay well inside a minute
    assert s.objectives[:2] == ("torque_error_Nm", "cycle_time_s")


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (("[sampling]", "[sampling]\nsamplr = 3"), "sampling.samplr"),
        (("[params]", "[params]\nhead_sped = 3.0"), None),  # two errors possible; checked below
        (('sampler = "sobol"', 'sampler = "cmaes"'), "sampling.sampler"),
        (("samples = 3", "samples = 0"), "sampling.samples"),
        (("recipes = 12", "recipes = 2.5"), "sampling.recipes"),
        (("low = 0.4, high = 0.9", "low = 0.9, high = 0.4"), "params.slowing_torque_Nm.high"),
        (("low = 1.8, high = 2.3", "low = -1.0, high = 2.3"), "params.current_limit_rot_A.low"),
        (("[params]", "[params]\ngearing_factor = 10.0"), "params.head_speed_rpm"),
        (("torque_window_Nm = [1.7, 2.0]", "torque_window_Nm = [2.0, 1.7]"), "objectives.torque_window_Nm"),
        (('"angle_spread_deg"]', '"angle_spread"]'), "objectives.minimize"),
        (("rotation_start_cam_deg = 45.0", "rotation_start_cam_deg = { low = 0.0, high = 30.0, log = true }"),
         "params.rotation_start_cam_deg.log"),
        (("rotation_start_cam_deg = 45.0", "rotation_start_cam_deg = { low = 10.0, high = 30.0, points = 3 }"),
         "params.rotation_start_cam_deg.points"),
        (('name = "small"', 'name = "../evil"'), "name"),
        (('[twin]', '[twin]\nslowing_torque = "offset"'), "twin.slowing_torque"),
        (('[twin]', '[tiwn]'), "tiwn"),
    ],
)
def test_spec_errors_name_the_key(tmp_path, edit, key):
    text = SMALL_SPEC.format(sampler="sobol", recipes=12, samples=3, batch_runs=9).replace(*edit, 1)
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(InputError) as ei:
        sw.load_spec(p)
    e = ei.value
    assert e.path is not None and Path(e.path) == p
    if key is None:
        assert e.key == "params.head_sped" and "head_speed_rpm" in str(e)  # did you mean ...
    else:
        assert e.key == key, str(e)
    assert "\n" not in str(e)


def test_spec_error_exit_code_2(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text(SMALL_SPEC.format(sampler="sobol", recipes=12, samples=0, batch_runs=9))
    assert main(["sweep", "--spec", str(p)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "sampling.samples" in err
    p.write_text("name = [")
    assert main(["sweep", "--spec", str(p)]) == 2
    assert "TOML syntax error" in capsys.readouterr().err
    assert main(["sweep", "--spec", str(tmp_path / "missing.toml")]) == 2


def test_grid_points_fill_the_budget():
    p = [sw.ParamRange("head_speed_rpm", 200.0, 400.0), sw.ParamRange("closure_speed_rpm", 30.0, 90.0)]
    s = sw.SweepSpec(params=tuple(p), sampler="grid", recipes=12)
    assert sorted(s.grid_points()) == [3, 4] and s.n_recipes == 12
    s = sw.SweepSpec(params=(sw.ParamRange("head_speed_rpm", 200.0, 400.0, points=5), p[1]), sampler="grid", recipes=20)
    assert s.grid_points() == [5, 4]
    with pytest.raises(InputError) as ei:
        sw.SweepSpec(params=tuple(p), sampler="grid", recipes=3)
    assert ei.value.key == "sampling.recipes"


# --- run dicts --------------------------------------------------------------------------


def test_core_overrides_equal_config_replace(twin):
    """The cheap run dict (one to_core() dict + overrides) is exactly Config.replace().to_core()."""
    base = twin.config.to_core("averaged")
    cases = [
        {"cam_speed_deg_s": 180.0, "gearing_factor": 13.7, "closure_speed_rpm": 75.5, "slowing_torque_Nm": 0.71,
         "current_limit_rot_A": 2.05, "rotation_start_cam_deg": 37.3},
        {"cam_speed_deg_s": 240.0, "gearing_factor": 12.5, "closure_speed_rpm": 90.0, "slowing_torque_Nm": 0.6,
         "current_limit_rot_A": 2.1, "rotation_start_cam_deg": 45.0},
    ]
    for rec in cases:
        for alpha, eng in ((1.13, 17.0), (0.97, 301.5)):
            cfg = twin.config.replace(**rec, alpha=alpha, engagement_angle_deg=eng)
            want = cfg.to_core("averaged")["params"]
            got = {**base["params"], **sw.core_overrides(rec, rec["slowing_torque_Nm"]), **sw.draw_overrides(alpha, eng, twin.config.cap)}
            assert got == want
            assert got["theta_eng"] > 0.0 and got["alpha"] == alpha


def test_run_matrix_equals_the_run_dicts(twin):
    """The vectorised run matrix holds exactly the numbers of core_overrides + draw_overrides,
    recipe-major, and the early end on every draw but each recipe's first."""
    spec = sw.load_spec().with_overrides(recipes=5, samples=4)
    rec = sw.recipe_table(spec, twin)
    slow = sw.model_slowing(spec, twin, rec["slowing_torque_Nm"].to_numpy())
    dr = sw.draws(spec, twin)
    t_end = twin.config.model.t_end_s
    per_draw = [sw.draw_overrides(a, e, twin.config.cap) for a, e in zip(dr["alpha"], dr["engagement_angle_deg"], strict=True)]
    want = [{**sw.core_overrides(r, s, t_end), **d} for r, s in zip(rec.to_dict("records"), slow, strict=True) for d in per_draw]
    assert sw.run_matrix(rec, slow, dr, twin.config.cap, t_end).dicts() == want
    vi = twin.config.to_core("averaged")["params"]["vert_I_lim"]
    early = sw.run_matrix(rec, slow, dr, twin.config.cap, t_end, 0.04, vi)
    assert [{k: v for k, v in d.items() if k != "end_after_stop_s"} for d in early.dicts()] == want
    # one run to the end of the cycle per vertical class: here the spec's one cam speed
    assert early.values[:, early.names.index("end_after_stop_s")].tolist() == [0.0] + [0.04] * 19
    assert len(early) == 20 and early[4:8].dicts() == early.dicts()[4:8]
    assert sw.RunMatrix.from_dicts(want).dicts() == want
    two = sw.run_matrix(rec.assign(cam_speed_deg_s=[180.0, 180.0, 200.0, 180.0, 200.0]), slow, dr, twin.config.cap, t_end, 0.04, vi)
    assert np.flatnonzero(two.values[:, two.names.index("end_after_stop_s")] == 0.0).tolist() == [0, 8]


def test_draws_follow_the_tester_spread(twin):
    s = sw.SweepSpec(params=(sw.ParamRange("head_speed_rpm", 200.0, 400.0),), samples=4000, seed=1)
    d = sw.draws(s, twin)
    assert abs(d["alpha"].mean() / twin.alpha - 1.0) < 0.005
    assert d["alpha"].std() / twin.alpha == pytest.approx(twin.alpha_std_rel, rel=0.06)
    assert d["engagement_angle_deg"].min() >= 0.0 and d["engagement_angle_deg"].max() < 360.0
    assert d["engagement_angle_deg"].std() == pytest.approx(360.0 / math.sqrt(12.0), rel=0.05)
    assert sw.draws(s, twin).equals(d)  # seeded


# --- a small sweep ----------------------------------------------------------------------


def test_small_sweep_parquet_study_report(tmp_path, lab, storage, twin, monkeypatch):
    spec = sw.load_spec(small_spec(tmp_path))
    counted = _count_runs(monkeypatch)
    res = sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name="t-small", out=tmp_path / "o" / "runs.parquet", progress=False)
    assert sum(counted) == 36 and len(counted) == 4  # 4 batches of 3 recipes x 3 draws
    f = pd.read_parquet(tmp_path / "o" / "runs.parquet")
    assert len(f) == 36
    for c in RUN_COLUMNS:
        assert c in f.columns, c
    assert f.groupby("recipe").size().tolist() == [3] * 12
    assert (f["rotation_start_cam_deg"] == 45.0).all()
    assert np.allclose(f["head_speed_rpm"], f["cam_speed_deg_s"] * f["gearing_factor"] / 6.0)
    assert f["head_speed_rpm"].between(250.0, 450.0).all() and f["head_speed_rpm"].nunique() == 12
    # common random numbers: every recipe sees the same draws
    assert f.pivot(index="recipe", columns="sample", values="alpha").nunique().tolist() == [1, 1, 1]
    assert f["stalled"].any() and f["error"].isna().all()
    # the twin's slowing threshold is the setting scaled by fitted / set
    assert np.allclose(f["slowing_torque_model_Nm"], f["slowing_torque_Nm"] * twin.slowing_scale)
    pd.testing.assert_frame_equal(f, res.frame)

    st = optuna.load_study(study_name="t-small", storage=storage)
    trials = st.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert len(trials) == 12 and len(st.directions) == 3
    by_recipe = {t.user_attrs["sweep"]["recipe"]: t for t in trials}
    assert sorted(by_recipe) == list(range(12))
    for r, g in f.groupby("recipe"):
        t = by_recipe[r]
        assert t.params["head_speed_rpm"] == pytest.approx(g["head_speed_rpm"].iloc[0])
        ok = g[g["stalled"]]
        # seeded: every recipe of this spec has a draw that stops (so the statistics below
        # are always compared; the failure penalties are checked in test_sweep_stats.py)
        assert len(ok) >= 1, r
        assert t.user_attrs["closure_torque_Nm"]["mean"] == pytest.approx(ok["closure_torque_Nm"].mean())
        assert t.user_attrs["cycle_time_s"]["max"] == pytest.approx(ok["cycle_time_s"].max())
        assert t.user_attrs["in_window_fraction"] == pytest.approx(g["in_window"].mean())
        assert t.user_attrs["failed_runs"] == int((~g["stalled"]).sum())
        lo, hi = spec.torque_window_Nm
        err = np.where(g["stalled"], np.maximum(np.maximum(lo - g["closure_torque_Nm"], g["closure_torque_Nm"] - hi), 0.0), lo)
        assert t.values[0] == pytest.approx(err.mean())
        assert t.system_attrs["constraints"] == [pytest.approx(1.0 - g["in_window"].mean())]

    rep = sw.sweep_report(res)
    assert rep["counts"]["runs"] == 36 and rep["counts"]["runs_simulated"] == 36
    front = rep["pareto_front"]["recipes"]
    assert front, "a Pareto front is never empty"
    xs = [e["objectives"]["cycle_time_s"] for e in front]
    ys = [e["objectives"]["torque_error_Nm"] for e in front]
    assert xs == sorted(xs) and ys == sorted(ys, reverse=True)
    rec = res.recipes
    for e in front:  # nothing dominates a front member
        dom = (rec["obj_cycle_time_s"] <= e["objectives"]["cycle_time_s"]) & (rec["obj_torque_error_Nm"] <= e["objectives"]["torque_error_Nm"]) \
            & ((rec["obj_cycle_time_s"] < e["objectives"]["cycle_time_s"]) | (rec["obj_torque_error_Nm"] < e["objectives"]["torque_error_Nm"]))
        assert not dom.any()
    rb = rep["robust_best"]
    # seeded: this spec has robust recipes (every draw inside the window), so the list is checked
    robust = rec[(rec["in_window_fraction"] >= 1.0) & (rec["failed_runs"] == 0)]
    assert rb["count"] == len(robust) >= 1
    assert all(r["in_window_fraction"] == 1.0 and r["failed_runs"] == 0 for r in rb["recipes"])
    cyc = [r["objectives"]["cycle_time_s"] for r in rb["recipes"]]
    assert cyc == sorted(cyc)
    assert rb["recipes"][0]["objectives"]["cycle_time_s"] == pytest.approx(robust["obj_cycle_time_s"].min())
    # the fronts equal brute force: a member iff no recipe (robust recipe) dominates it
    for col, sub, flag in (("obj_torque_error_Nm", rec, "pareto"), ("obj_angle_spread_deg", robust, "robust_pareto")):
        x, y = sub["obj_cycle_time_s"].to_numpy(), sub[col].to_numpy()
        want = [not any(x[j] <= x[i] and y[j] <= y[i] and (x[j] < x[i] or y[j] < y[i] or j < i) for j in range(len(x)) if j != i)
                for i in range(len(x))]
        assert sub[flag].tolist() == want, flag
    assert not rec.loc[~rec.index.isin(robust.index), "robust_pareto"].any()
    paths = sw.sweep_plots(res, tmp_path / "plots")
    assert [p.name for p in paths] == ["pareto.png", "effects.png"] and all(p.stat().st_size > 10_000 for p in paths)


def test_sweep_opens_its_storage_once_and_reads_the_fit_trials_once(tmp_path, lab, storage, twin, monkeypatch):
    """Without a twin given, the twin lookup, run_fit and the sweep's own study share one
    storage (one RDBStorage and one trial cache): the storage is opened once, the fit
    study's trials come from the database once, and the twin is the one looked up alone."""
    from capper_tune.sweep.run import sweep_key
    from optuna.storages._rdb.storage import RDBStorage

    fit = optuna.load_study(study_name="fit-test-6", storage=storage)
    fit_id, n_fit = fit._study_id, len(fit.get_trials(deepcopy=False))
    opened: list[int] = []
    read: list[tuple[int, int]] = []
    real_init, real_get = RDBStorage.__init__, RDBStorage._get_trials

    def init(self, *a, **k):
        opened.append(1)
        real_init(self, *a, **k)

    def get(self, study_id, *a, **k):
        out = real_get(self, study_id, *a, **k)
        read.append((study_id, len(out)))
        return out

    monkeypatch.setattr(RDBStorage, "__init__", init)
    monkeypatch.setattr(RDBStorage, "_get_trials", get)
    spec = sw.load_spec(small_spec(tmp_path, recipes=3, samples=2))
    res = sw.run_sweep(spec, lab, storage=storage, study_name="t-once", out=tmp_path / "o" / "runs.parquet", progress=False,
                       log=lambda s: None)
    assert len(opened) == 1
    assert n_fit > 0 and sum(n for sid, n in read if sid == fit_id) == n_fit
    assert res.key == sweep_key(spec, twin)
    assert len(res.study.get_trials(deepcopy=False)) == 3


def test_note_front_is_optunas_best_trials():
    """The note's showcase front (optuna's own front functions on the trials uncopied) is
    study.best_trials, constraints included: infeasible trials that would dominate are
    left out of both."""
    from capper_tune.sweep.notes import _best_trials
    from optuna.study._multi_objective import _get_pareto_front_trials_by_trials

    study = optuna.create_study(directions=["minimize", "minimize"])
    rng = np.random.default_rng(1)
    study.add_trials([optuna.trial.create_trial(values=[float(x) for x in rng.random(2)],
                                                system_attrs={"constraints": (float(rng.random() - 0.5),)}) for _ in range(60)])
    want = [t.number for t in study.best_trials]
    unconstrained = [t.number for t in _get_pareto_front_trials_by_trials(study.trials, study.directions)]
    assert want and want != unconstrained  # the premise: the constraint changes the front
    assert [t.number for t in _best_trials(study)] == want


def test_early_end_sweep_equals_full_runs(tmp_path, lab, storage, twin, monkeypatch):
    """Ending the runs soon after the stop (and taking the vertical peak of a run to the
    end of the cycle) gives the parquet of a sweep that runs every draw to the end, bit
    for bit."""
    spec = sw.load_spec(small_spec(tmp_path, recipes=8, samples=4, batch_runs=16))
    steps: list[np.ndarray] = []
    real = sw.run_chunk

    def recording(base, overrides, fidelity, threads):
        out = real(base, overrides, fidelity, threads)
        steps.append(out[2])
        return out

    monkeypatch.setattr(sweep_runs, "run_chunk", recording)
    early = sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name="t-early", out=tmp_path / "e" / "runs.parquet", progress=False)
    st = np.concatenate(steps)
    assert (st < st.max()).mean() > 0.8, "most runs end early"
    assert (st[::16] == st.max()).all(), "the first of each batch runs the whole cycle"
    steps.clear()
    full = sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name="t-noearly", out=tmp_path / "f" / "runs.parquet",
                        progress=False, early_end=False)
    assert (np.concatenate(steps) == np.concatenate(steps)[0]).all(), "every run to the end"
    pd.testing.assert_frame_equal(early.frame, full.frame, check_exact=True)
    pd.testing.assert_frame_equal(early.recipes.drop(columns="trial"), full.recipes.drop(columns="trial"), check_exact=True)


def test_complete_early_takes_the_vertical_peak_of_the_class_or_reruns():
    """An early-ended run takes the vertical peak of its vertical class's full run; where
    that run failed or the batch has none, it runs again to the end of the cycle."""
    names = ("cam_speed", "t_end", "rot_I_lim", "alpha", "end_after_stop_s")
    rows = [
        [3.0, 2.0, 2.0, 1.0, 0.0], [3.0, 2.0, 2.1, 1.1, 0.04], [3.0, 2.0, 2.0, 1.2, 0.04],  # A: full run failed
        [3.5, 2.0, 2.0, 1.3, 0.0], [3.5, 2.0, 2.3, 1.4, 0.04], [3.5, 2.0, 2.0, 1.5, 0.04],  # B
        [3.5, 2.0, 9.0, 1.6, 0.04],  # C: a current limit above the vertical one's, no full run here
    ]
    ov = sw.RunMatrix(names, np.array(rows))
    j = sw.OUTCOMES.index("peak_vert_torque_Nm")
    vals = np.arange(7 * len(sw.OUTCOMES), dtype=np.float64).reshape(7, -1)
    vals[0] = np.nan
    errs: list[str | None] = ["DivergedError: boom", None, "InvalidParameterError: x", None, None, None, None]
    steps = np.array([np.nan, 900.0, np.nan, 1000.0, 600.0, 1000.0, 700.0])
    calls = []

    def rerun(sub):
        calls.append(sub)
        return np.full((len(sub), len(sw.OUTCOMES)), -1.0), ["again"] * len(sub), np.full(len(sub), 1000.0)

    v, e = sw.complete_early(ov, (vals, errs, steps), 8.0, rerun)
    assert len(calls) == 1
    assert [d["alpha"] for d in calls[0].dicts()] == [1.1, 1.6] and (calls[0].values[:, -1] == 0.0).all()
    assert (v[1] == -1.0).all() and (v[6] == -1.0).all() and e[1] == e[6] == "again"
    assert e[2] == "InvalidParameterError: x" and np.isnan(v[0]).all()  # failed before its end: as the full run
    assert v[4, j] == vals[3, j] and v[5, j] == vals[5, j]  # only the run that ended early takes the peak
    assert np.array_equal(np.delete(v[3:6], j, axis=1), np.delete(vals[3:6], j, axis=1))
    assert ov.values[1, -1] == 0.04  # the caller's matrix is left as it was


@pytest.mark.parametrize("jobs", [None, 1])
def test_each_batch_reaches_the_study_whether_in_line_or_beside(tmp_path, lab, storage, twin, jobs):
    """On every core (jobs None) a batch's trials are written in line, so the study holds
    them when the next batch starts; with a core free (jobs 1 on two) a thread writes
    them beside the next batch. Either way the study ends the same."""
    import threading

    spec = sw.load_spec(small_spec(tmp_path))
    seen: list[int] = []
    writers: set[str] = set()

    def count(b: int) -> None:
        writers.update(t.name for t in threading.enumerate() if t.name.startswith("sweep-study"))
        seen.append(len(optuna.load_study(study_name=f"t-line-{jobs}", storage=storage).get_trials(deepcopy=False)))

    res = sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name=f"t-line-{jobs}", out=tmp_path / "r.parquet",
                       jobs=jobs, progress=False, on_batch=count)
    assert len(seen) == 4
    inline = jobs is None or jobs >= (os.cpu_count() or 1)
    assert bool(writers) == (not inline)  # a writer thread only where a core is free for it
    if inline:
        assert seen == [3, 6, 9, 12]
    assert len(res.study.get_trials()) == 12


def test_resume_skips_finished_batches_and_equals_uninterrupted(tmp_path, lab, storage, twin, monkeypatch):
    spec = sw.load_spec(small_spec(tmp_path))
    full = sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name="t-full", out=tmp_path / "full" / "runs.parquet", progress=False)

    def stop_after_first(b: int) -> None:
        raise KeyboardInterrupt

    out = tmp_path / "resumed" / "runs.parquet"
    with pytest.raises(KeyboardInterrupt):
        sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name="t-resume", out=out, progress=False, on_batch=stop_after_first)
    assert not out.exists()
    parts = sorted((out.parent / "runs.parquet.parts").glob("*/part-*.parquet"))
    assert [p.name for p in parts] == ["part-00000.parquet"]
    st = optuna.load_study(study_name="t-resume", storage=storage)
    assert len(st.get_trials()) == 3

    counted = _count_runs(monkeypatch)
    res = sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name="t-resume", out=out, progress=False)
    assert sum(counted) == 36 - 9 and res.runs_simulated == 27 and res.runs_reused == 9
    pd.testing.assert_frame_equal(pd.read_parquet(out), pd.read_parquet(tmp_path / "full" / "runs.parquet"))

    def trials(name: str) -> dict[int, tuple]:
        ts = optuna.load_study(study_name=name, storage=storage).get_trials()
        assert all(t.state == optuna.trial.TrialState.COMPLETE for t in ts)
        return {t.user_attrs["sweep"]["recipe"]: (t.params, t.values, {k: v for k, v in t.user_attrs.items() if k != "sweep"}) for t in ts}

    a, b = trials("t-resume"), trials("t-full")
    assert len(a) == 12 and a == b
    pd.testing.assert_frame_equal(res.recipes.drop(columns="trial"), full.recipes.drop(columns="trial"))

    counted.clear()
    again = sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name="t-resume", out=out, progress=False)
    assert sum(counted) == 0 and again.runs_reused == 36
    assert len(optuna.load_study(study_name="t-resume", storage=storage).get_trials()) == 12


@pytest.mark.parametrize("kind", ["sqlite", "journal"])
def test_store_trials_equals_add_trials(tmp_path, kind):
    """The sweep's one-transaction trial writes store what optuna's add_trials stores."""
    import datetime
    import warnings

    url = f"sqlite:///{tmp_path / 's.db'}" if kind == "sqlite" else str(tmp_path / "s.journal")
    dists = {"a": optuna.distributions.FloatDistribution(0.0, 2.0), "b": optuna.distributions.FloatDistribution(1.0, 10.0, log=True)}
    t0 = datetime.datetime.now().replace(microsecond=0)

    def trials(k: int) -> list:
        return [optuna.trial.create_trial(params={"a": 0.1 * i, "b": 1.0 + i}, distributions=dists,
                                          values=[0.5 * i, math.inf if i == 1 else -1.0 * i],
                                          user_attrs={"stats": {"mean": i, "none": None}, "n": i, "s": "x"},
                                          system_attrs={"constraints": (0.25 * i,)}) for i in range(k)]

    from capper_tune.studies import make_storage
    st = make_storage(url)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # heartbeat settings of the RDB storage
        fast = optuna.create_study(study_name="fast", storage=st, directions=["minimize"] * 2)
        slow = optuna.create_study(study_name="slow", storage=st, directions=["minimize"] * 2)
    slow.add_trials(trials(3))
    _store_trials(fast, trials(3))
    slow.add_trials(trials(2))
    _store_trials(fast, trials(2))
    fast = optuna.load_study(study_name="fast", storage=make_storage(url))
    a, b = fast.get_trials(), slow.get_trials()
    assert [t.number for t in a] == list(range(5))
    for x, y in zip(a, b, strict=True):
        assert (x.number, x.state, x.values, x.params, x.distributions, x.user_attrs, x.system_attrs) == \
            (y.number, y.state, y.values, y.params, y.distributions, y.user_attrs, y.system_attrs)
        assert abs(x.datetime_start - t0) < datetime.timedelta(minutes=5) and x.datetime_complete >= x.datetime_start
    if kind == "sqlite":  # a parameter of another distribution is refused, as add_trials refuses it
        bad = {"a": optuna.distributions.IntDistribution(0, 2), "b": dists["b"]}
        bad_trial = optuna.trial.create_trial(params={"a": 1, "b": 2.0}, distributions=bad, values=[0.0, 0.0])
        with pytest.raises(ValueError):
            slow.add_trials([bad_trial])
        with pytest.raises(ValueError):
            _store_trials(fast, [bad_trial])
        assert len(optuna.load_study(study_name="fast", storage=make_storage(url)).get_trials()) == 5


def test_study_of_another_spec_is_refused(tmp_path, lab, storage, twin):
    out = tmp_path / "a" / "runs.parquet"
    sw.run_sweep(sw.load_spec(small_spec(tmp_path, recipes=4, samples=2)), lab, twin=twin, storage=storage,
                 study_name="t-other", out=out, progress=False)
    with pytest.raises(InputError) as ei:
        sw.run_sweep(sw.load_spec(small_spec(tmp_path, recipes=5, samples=2)), lab, twin=twin, storage=storage,
                     study_name="t-other", out=out, progress=False)
    assert ei.value.key == "--study"


def test_tpe_sweep_ask_tell_and_resume(tmp_path, lab, storage, twin, monkeypatch):
    spec = sw.load_spec(small_spec(tmp_path, sampler="tpe", recipes=8, samples=2, batch_runs=6))
    out = tmp_path / "tpe" / "runs.parquet"

    def stop(b: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name="t-tpe", out=out, progress=False, on_batch=stop)
    counted = _count_runs(monkeypatch)
    res = sw.run_sweep(spec, lab, twin=twin, storage=storage, study_name="t-tpe", out=out, progress=False)
    assert sum(counted) == 16 - 6 and res.runs_reused == 6  # 3 recipes per batch were told before the stop
    st = optuna.load_study(study_name="t-tpe", storage=storage)
    done = st.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert len(done) == 8
    f = pd.read_parquet(out)
    assert len(f) == 16 and sorted(f["trial"].unique()) == sorted(t.number for t in done)
    for t in done:
        g = f[f["trial"] == t.number]
        assert g["head_speed_rpm"].iloc[0] == pytest.approx(t.params["head_speed_rpm"])
        assert t.user_attrs["sweep"]["recipe"] == int(g["recipe"].iloc[0])
        assert t.system_attrs["constraints"] == [pytest.approx(1.0 - g["in_window"].mean())]


def test_output_inside_the_lab_is_refused(lab, storage, tmp_path):
    code = main(["sweep", "--spec", str(small_spec(tmp_path)), "--storage", storage,
                 "--out", str(lab.root / "runs.parquet")])
    assert code == 2


# --- the twin ---------------------------------------------------------------------------


def test_twin_takes_effects_from_a_diagnose_report(tmp_path, lab, storage, monkeypatch):
    monkeypatch.chdir(tmp_path)
    quiet = {"progress": False, "log": lambda s: None}
    base_only = sw.fitted_twin(lab, 6, storage=storage, **quiet)
    assert "base fit only" in base_only.source and base_only.effects == {}
    fit = optuna.load_study(study_name="fit-test-6", storage=storage).best_params
    assert base_only.alpha == pytest.approx(fit["alpha"])
    assert base_only.config.recipe.slowing_torque_Nm == pytest.approx(fit["slowing_torque_Nm"])
    rep = tmp_path / "out" / "diagnose-test-6" / "report.json"
    rep.parent.mkdir(parents=True)
    rep.write_text(json.dumps({"reference_test": 6, "final_model": {
        "base": {"slowing_torque_Nm": 0.55, "alpha": 1.07}, "effects": {"viscous_friction": {"b_Nms_per_rad": 0.004}}}}))
    t = sw.fitted_twin(lab, 6, storage=storage, **quiet)  # found at the default place
    assert t.alpha == 1.07 and t.config.recipe.slowing_torque_Nm == 0.55
    assert t.config.effects == {"viscous_friction": {"b_Nms_per_rad": 0.004}}
    assert str(rep.relative_to(tmp_path)) in t.source
    assert t.config.to_core()["params"]["viscous_b"] == 0.004
    with pytest.raises(InputError) as ei:
        sw.fitted_twin(lab, 6, storage=storage, diagnose_report="nope.json", spec_dir=tmp_path, **quiet)
    assert ei.value.key == "twin.diagnose_report"


# --- Dask -------------------------------------------------------------------------------


def test_scheduler_gives_the_same_parquet(tmp_path, storage, capsys):
    from dask.distributed import LocalCluster

    spec = small_spec(tmp_path, recipes=10, samples=3, batch_runs=12)
    common = ["sweep", "--spec", str(spec), "--storage", storage]
    assert main([*common, "--study", "t-local", "--out", str(tmp_path / "local.parquet"),
                 "--report", str(tmp_path / "local.json"), "--plots", str(tmp_path / "pl")]) == 0
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1")
        assert main([*common, "--study", "t-dask", "--out", str(tmp_path / "dask.parquet"), "--scheduler", cluster.scheduler_address,
                     "--report", str(tmp_path / "dask.json"), "--plots", str(tmp_path / "pd")]) == 0
    out = capsys.readouterr().out
    assert "Dask tcp://127.0.0.1" in out and "wrote runs:" in out and "wrote report:" in out and "wrote plot:" in out
    a, b = pd.read_parquet(tmp_path / "local.parquet"), pd.read_parquet(tmp_path / "dask.parquet")
    assert len(a) == 30
    pd.testing.assert_frame_equal(a, b)
    ra, rb = json.loads((tmp_path / "local.json").read_text()), json.loads((tmp_path / "dask.json").read_text())
    assert ra["pareto_front"] == rb["pareto_front"] and ra["robust_best"] == rb["robust_best"]
    assert rb["executor"].startswith("Dask")


# --- the dashboard ----------------------------------------------------------------------


def test_dashboard_args_default_to_loopback(storage, tmp_path):
    from capper_tune.dashboard import dashboard_args, is_loopback

    a = build_parser().parse_args(["dashboard", "--storage", storage])
    d = dashboard_args(a)
    assert d["host"] == "127.0.0.1" and d["port"] == 8080 and d["url"] == "http://127.0.0.1:8080/"
    assert isinstance(d["storage"], optuna.storages.BaseStorage)
    assert "fit-test-6" in optuna.get_all_study_names(d["storage"])
    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("0.0.0.0")
    with pytest.raises(InputError) as ei:
        dashboard_args(build_parser().parse_args(["dashboard", "--storage", f"sqlite:///{tmp_path}/none/x.db"]))
    assert ei.value.key == "--storage" and not (tmp_path / "none").exists()
    from optuna.storages.journal import JournalFileBackend

    j = tmp_path / "s.journal"
    optuna.create_study(storage=optuna.storages.JournalStorage(JournalFileBackend(str(j))), study_name="jj")
    d = dashboard_args(build_parser().parse_args(["dashboard", "--storage", str(j), "--port", "9001"]))
    assert isinstance(d["storage"], optuna.storages.JournalStorage) and d["port"] == 9001
    assert optuna.get_all_study_names(d["storage"]) == ["jj"]
    with pytest.raises(InputError):
        dashboard_args(build_parser().parse_args(["dashboard", "--storage", str(j), "--port", "70000"]))


def test_dashboard_serves_the_studies(storage):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = "import sys; from capper_tune.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, "dashboard", "--storage", storage, "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        body = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies", timeout=2) as r:
                    body = json.loads(r.read())
                break
            except OSError:
                time.sleep(0.3)
        assert body is not None, "the dashboard never answered"
        assert "fit-test-6" in [s["study_name"] for s in body["study_summaries"]]
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    assert f"http://127.0.0.1:{port}/" in out
