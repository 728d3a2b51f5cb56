"""The sweep's trial writes: the private-table fast path against optuna's public
``add_trials``, side by side in one run, on a 500-trial sweep's trials.

The trials are the sweep's own: one per recipe of ``capper-tune sweep --runs 500
--samples 1`` on the nominal twin of test 6 (5 swept parameters, 3 objectives, the
draw statistics as user attributes, the torque-window constraint), written into fresh
SQLite storages, A (fast path) and B (``add_trials``) in turn, ``--repeat`` times.
Prints the medians and the ratio B/A. The issue's rule: drop the fast path if the ratio
is under 2.

    python benches/bench_trial_writes.py [--trials 500] [--repeat 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import capper_tune as ct
import optuna
from capper_tune.studies import make_storage
from capper_tune.sweep import load_spec, run_sweep
from capper_tune.sweep.twin import make_twin
from capper_tune.trial_rows import store_trials as _store_trials


def sweep_trials(n: int, tmp: Path) -> tuple[list[optuna.trial.FrozenTrial], list[optuna.study.StudyDirection]]:
    """The finished trials of an n-recipe, one-draw sweep on the nominal twin, and the
    study's directions (the sweep's own study, in a journal file so that its writes take
    optuna's public path)."""
    lab = ct.load_lab()
    spec = dataclasses.replace(load_spec(), recipes=n, samples=1)
    twin = make_twin(lab, spec.test, {})
    url = str(tmp / "sweep.journal")
    run_sweep(spec, lab, twin=twin, storage=url, study_name="bench", out=tmp / "runs.parquet", progress=False)
    study = optuna.load_study(study_name="bench", storage=make_storage(url))
    return [t for t in study.get_trials(deepcopy=True) if t.state.is_finished()], study.directions


def one(trials: list[optuna.trial.FrozenTrial], directions: list, tmp: Path, k: int, fast: bool) -> float:
    url = f"sqlite:///{tmp / f'{k}-{fast}.db'}"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        study = optuna.create_study(study_name="w", storage=make_storage(url),
                                    directions=directions)
    fresh = [optuna.trial.create_trial(params=t.params, distributions=t.distributions, values=t.values,
                                       user_attrs=t.user_attrs, system_attrs=t.system_attrs) for t in trials]
    t0 = time.perf_counter()
    if fast:
        _store_trials(study, fresh)
    else:
        study.add_trials(fresh)
    dt = time.perf_counter() - t0
    assert len(study.get_trials(deepcopy=False)) == len(trials)
    return dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=500)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        trials, directions = sweep_trials(a.trials, tmp)
        fa, fb, ratios = [], [], []
        for k in range(a.repeat):
            ta = one(trials, directions, tmp, k, fast=True)
            tb = one(trials, directions, tmp, k, fast=False)
            fa.append(ta)
            fb.append(tb)
            ratios.append(tb / ta)
    print(f"optuna {optuna.__version__}, {len(trials)} sweep trials, SQLite, {a.repeat} pairs")
    print(f"  fast path (multi-row inserts): median {statistics.median(fa):.3f} s "
          f"({1e3 * statistics.median(fa) / len(trials):.2f} ms/trial)")
    print(f"  optuna add_trials            : median {statistics.median(fb):.3f} s "
          f"({1e3 * statistics.median(fb) / len(trials):.2f} ms/trial)")
    print(f"  ratio add_trials / fast path : median {statistics.median(ratios):.1f}x "
          f"(min {min(ratios):.1f}, max {max(ratios):.1f})")


if __name__ == "__main__":
    main()
