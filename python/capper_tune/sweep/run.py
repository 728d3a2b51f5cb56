""":func:`run_sweep`: the batches, checkpoints (parquet parts) and the study."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from capper_tune import interrupt
from capper_tune.errors import InputError
from capper_tune.io.campaign import Lab
from capper_tune.paths import atomic_write, check_output, check_study_name, write_text
from capper_tune.progress import progress_bar
from capper_tune.studies import open_storage, open_study, tag_trial
from capper_tune.sweep import runs  # runs.run_chunk looked up per call: one place to wrap it
from capper_tune.sweep.runners import _DaskRunner, _LocalRunner
from capper_tune.sweep.runs import (
    RunMatrix,
    _check_recipes,
    _Chunk,
    complete_early,
    draws,
    early_end_s,
    model_slowing,
    recipe_table,
    run_matrix,
)
from capper_tune.sweep.spec import SweepSpec
from capper_tune.sweep.stats import _batch_frame, pareto_mask, recipe_stats
from capper_tune.sweep.trials import (
    _add_trials,
    _constraint_attr,
    _study_recipes,
    _trial_attrs,
    _values,
)
from capper_tune.sweep.twin import Twin, fitted_twin

__all__ = ["SweepResult", "run_sweep"]



# --------------------------------------------------------------------------------------
# the sweep
# --------------------------------------------------------------------------------------


@dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    frame : one row per run (recipe, sample, recipe settings, draw, outcomes)
    recipes : one row per recipe (:func:`recipe_stats`) with ``trial`` numbers
    study : the optuna study (one trial per recipe)
    key : the checkpoint key (spec + twin hash)
    runs_simulated, runs_reused : runs computed now / taken from checkpoint parts
    timings : seconds: resolving the twin, simulating (waiting for batches), writing
        parquet, writing the study (``study_s``, in a background thread for grid and sobol,
        overlapping the runs; ``study_wait_s`` is what the end waited for it), in total
    """

    spec: SweepSpec
    twin: Twin
    key: str
    frame: pd.DataFrame
    recipes: pd.DataFrame
    study: optuna.Study
    out: Path
    parts_dir: Path
    runs_simulated: int
    runs_reused: int
    where: str
    timings: dict[str, float]


def sweep_key(spec: SweepSpec, twin: Twin) -> str:
    """Hash of everything that defines the sweep's runs: the effective spec (but its name)
    and the twin's core run dict."""
    base = twin.config.to_core(spec.fidelity)
    h = hashlib.sha256()
    d = spec.as_dict()
    d.pop("name")
    d["twin"].pop("diagnose_report")  # the parameters it gave are in the base dict below
    h.update(json.dumps(d, sort_keys=True).encode())
    h.update(json.dumps(base["params"], sort_keys=True).encode())
    for k in ("cam_angle", "cam_height", "poly", "dd_coeffs"):
        h.update(np.ascontiguousarray(base[k], dtype=np.float64).tobytes())
    h.update(json.dumps([twin.set_slowing_torque_Nm, twin.alpha_std_rel, *twin.draw_key()]).encode())
    return h.hexdigest()[:16]


def _write_part(path: Path, frame: pd.DataFrame) -> None:
    with atomic_write(path) as tmp:
        pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), tmp)


def _read_part(path: Path) -> pd.DataFrame:
    return pq.read_table(path).to_pandas()


def _optuna_sampler(spec: SweepSpec) -> optuna.samplers.BaseSampler:
    cons = _constraints
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # experimental-feature warnings
        if spec.sampler == "tpe":
            return optuna.samplers.TPESampler(seed=spec.seed, multivariate=True, constant_liar=True, constraints_func=cons)
        if spec.sampler == "nsga2":
            return optuna.samplers.NSGAIISampler(seed=spec.seed, population_size=max(4, min(spec.recipes_per_batch, 64)), constraints_func=cons)
        return optuna.samplers.RandomSampler(seed=spec.seed)


def _constraints(t: optuna.trial.FrozenTrial) -> list[float]:
    return [float(t.user_attrs.get("window_violation", 1.0))]


def _one_blas_thread(f: Callable[..., Any]) -> Callable[..., Any]:
    """``f`` with BLAS held to one thread (threadpoolctl, when installed).

    On a 2-core machine OpenBLAS's idle worker threads spin after each BLAS call and take
    a core from the twin lookup and the core's threads: measured on ``sweep --runs 500
    --samples 8``, the twin lookup took 2.5 s with one BLAS thread and 6.5 s without
    (40-50 % of a batch's samples in ``blas_thread_server``). The sweep's runs, parquet
    and report are the same bit for bit either way (the twin's checkpoint key too).
    """

    @functools.wraps(f)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # a transitive dependency (scikit-learn's); without it, as before
            return f(*args, **kwargs)
        with threadpool_limits(limits=1, user_api="blas"):
            return f(*args, **kwargs)

    return wrapped


@_one_blas_thread
def run_sweep(
    spec: SweepSpec,
    lab: Lab,
    *,
    twin: Twin | None = None,
    storage: str | None = None,
    study_name: str | None = None,
    out: str | Path | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    inputs: Sequence[Path] = (),
    on_batch: Callable[[int], None] | None = None,
    log: Callable[[str], None] = print,
    early_end: bool = True,
) -> SweepResult:
    """Run (or resume) a sweep; see the module docstring.

    Parameters
    ----------
    twin : the twin to sweep (default: :func:`fitted_twin` from the same storage)
    out : the parquet of all runs (default ``out/sweep-<name>/runs.parquet``); the
        checkpoint parts go to ``<out>.parts/<key>/``
    jobs : core threads (default: all cores; with ``scheduler``, per Dask task, default 1)
    scheduler : a Dask scheduler address, e.g. ``tcp://127.0.0.1:8786``
    inputs : files and folders that must not be written to (besides ``lab.root``)
    on_batch : called with the batch number after each batch is checkpointed (grid and
        sobol: its trials may still be being written; they are complete when run_sweep
        returns or raises)
    early_end : end the runs :func:`early_end_s` after the head has settled, but one run
        per :func:`vertical_class` and batch, which gives them its vertical peak (see
        :func:`complete_early`); the outcomes are bit for bit those of full runs. False
        runs every draw to the end of the cycle.
    """
    t0 = time.perf_counter()
    timings = {"twin_s": 0.0, "simulate_s": 0.0, "parquet_s": 0.0, "study_s": 0.0, "study_wait_s": 0.0}
    if jobs is not None and jobs < 1:
        raise InputError(f"must be >= 1, got {jobs}", key="--jobs")
    name = check_study_name(study_name or f"sweep-{spec.name}")
    guard = [lab.root, *inputs]
    out_p = check_output(out or f"out/sweep-{spec.name}/runs.parquet", guard, "--out")
    if out_p.suffix != ".parquet":
        raise InputError("expected a .parquet file", path=out_p, key="--out")
    st = None
    if twin is None:
        st = open_storage(storage)  # the fit study and the sweep's: one connection, one trial cache
        twin = fitted_twin(lab, spec.test, storage=st, diagnose_report=spec.diagnose_report,
                           spec_dir=Path(spec.source).parent if spec.source else None, progress=progress, log=log)
    timings["twin_s"] = time.perf_counter() - t0
    key = sweep_key(spec, twin)
    parts = out_p.with_name(out_p.name + ".parts") / key
    check_output(parts / "part-00000.parquet", guard, "--out")
    parts.mkdir(parents=True, exist_ok=True)
    write_text(parts / "spec.json", json.dumps({"spec": spec.as_dict(), "twin": twin.describe()}, indent=2, default=str))

    directions = ["minimize"] * len(spec.objectives)
    ask = spec.sampler in ("tpe", "nsga2", "random")
    sampler = _optuna_sampler(spec) if ask else optuna.samplers.RandomSampler(seed=spec.seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # heartbeat warnings: trials here are not run by optimize()
        study = open_study(st if st is not None else storage, name, sampler, directions)
    old = study.user_attrs.get("sweep_key")
    if old is not None and old != key and study.get_trials(deepcopy=False):
        raise InputError(f"study '{name}' holds a sweep of another spec or twin (key {old}, this one {key}); "
                         f"give another study name, e.g. --study {name}-{key[:8]}", key="--study")
    if list(study.directions) != [optuna.study.StudyDirection.MINIMIZE] * len(directions):
        raise InputError(f"study '{name}' has other objectives; give another --study", key="--study")
    study.set_user_attr("sweep_key", key)
    study.set_user_attr("kind", "sweep")
    study.set_user_attr("objectives", list(spec.objectives))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # experimental API
        study.set_metric_names(list(spec.objectives))

    base = twin.config.to_core(spec.fidelity)
    t_end = twin.config.model.t_end_s
    dr = draws(spec, twin)
    m = spec.samples
    have = _study_recipes(study, key)
    runner: _LocalRunner | _DaskRunner = _DaskRunner(scheduler, base, spec.fidelity, jobs) if scheduler else _LocalRunner(base, spec.fidelity, jobs)
    simulated = reused = 0

    end_after = early_end_s(base) if early_end else 0.0

    vert_i_lim = float(base["params"]["vert_I_lim"])

    def overrides(rec: pd.DataFrame, slow: np.ndarray) -> RunMatrix:
        return run_matrix(rec, slow, dr, twin.config.cap, t_end, end_after, vert_i_lim)

    def complete(ov: RunMatrix, chunk: _Chunk) -> tuple[np.ndarray, list[str | None]]:
        return complete_early(ov, chunk, vert_i_lim, lambda o: runs.run_chunk(base, o, spec.fidelity, jobs))

    try:
        if not ask:
            recipes = recipe_table(spec, twin)
            _check_recipes(spec, recipes)
            slow = model_slowing(spec, twin, recipes["slowing_torque_Nm"].to_numpy())
            n = len(recipes)
            rpb = spec.recipes_per_batch
            nb = (n + rpb - 1) // rpb
            done = [b for b in range(nb) if (parts / f"part-{b:05d}.parquet").exists()]
            for b in done:  # parts whose trials an interruption kept out of the study
                reused += min(rpb, n - b * rpb) * m
                if any(r not in have for r in range(b * rpb, min((b + 1) * rpb, n))):
                    ts = time.perf_counter()
                    _add_trials(study, spec, key, _read_part(parts / f"part-{b:05d}.parquet"), have)
                    timings["study_s"] += time.perf_counter() - ts
            todo = [b for b in range(nb) if b not in set(done)]
            bar = progress_bar(total=n * m, initial=reused, desc=f"sweep {spec.name}", unit="run", enabled=progress)

            mats: dict[int, RunMatrix] = {}

            def items() -> Iterator[tuple[int, RunMatrix]]:
                for b in todo:
                    sl = slice(b * rpb, min((b + 1) * rpb, n))
                    mats[b] = overrides(recipes.iloc[sl], slow[sl])
                    yield b, mats[b]

            # The study's trials are written by one background thread while the next batch
            # runs, where a core is free for it: on a Dask cluster, or with --jobs below
            # the cores (the core releases the GIL, and optuna's RDB writes are CPU-bound
            # work). Where the core's threads take every core, the writes go in line after
            # each batch: a thread beside them only takes its CPU from the simulation (the
            # whole command took as long either way, 3 x 3 runs on 2 cores, and the printed
            # simulate time was 25 % longer with the thread). A part is on disk before its
            # trials are queued, so an interruption loses no result: the repair above adds
            # the trials of any part the study lacks.
            beside = scheduler is not None or (jobs is not None and jobs < (os.cpu_count() or 1))
            writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sweep-study")
            writes: list[Future[float]] = []

            def record(part: pd.DataFrame) -> float:
                t1 = time.perf_counter()
                _add_trials(study, spec, key, part, have)
                return time.perf_counter() - t1

            try:
                ts = time.perf_counter()
                for b, chunk in runner.map(items(), window=2):
                    rows = np.arange(b * rpb, min((b + 1) * rpb, n))
                    vals, errs = complete(mats.pop(b), chunk)
                    timings["simulate_s"] += time.perf_counter() - ts
                    ts = time.perf_counter()
                    part = _batch_frame(recipes, rows, dr, slow, vals, errs, spec.torque_window_Nm)
                    _write_part(parts / f"part-{b:05d}.parquet", part)
                    timings["parquet_s"] += time.perf_counter() - ts
                    for w in [w for w in writes if w.done()]:
                        timings["study_s"] += w.result()  # raises a failed write here
                        writes.remove(w)
                    if beside:
                        writes.append(writer.submit(record, part))
                    else:
                        timings["study_s"] += record(part)
                    simulated += len(rows) * m
                    bar.update(len(rows) * m)
                    interrupt.check()  # a Ctrl-C swallowed on its way
                    if on_batch:
                        on_batch(b)
                    ts = time.perf_counter()
            finally:
                bar.close()
                ts = time.perf_counter()
                writer.shutdown(wait=True)
                timings["study_wait_s"] = time.perf_counter() - ts
            for w in writes:
                timings["study_s"] += w.result()
        else:
            simulated, reused = _ask_tell(spec, twin, study, key, parts, runner, dr, overrides, complete, have, timings,
                                          progress, on_batch)
    finally:
        runner.close()

    ts = time.perf_counter()
    files = sorted(parts.glob("part-*.parquet"))
    frame = pd.concat([_read_part(p) for p in files], ignore_index=True) if files else pd.DataFrame()
    frame = frame.sort_values(["recipe", "sample"], kind="stable", ignore_index=True)
    _write_part(out_p, frame)
    timings["parquet_s"] += time.perf_counter() - ts
    rec = recipe_stats(frame, spec)
    if any(v < 0 for v in have.values()):  # trials whose numbers the writes did not give
        have = _study_recipes(study, key)
    rec["trial"] = rec["recipe"].map(have).astype("Int64")
    rec["pareto"] = pareto_mask(rec["obj_cycle_time_s"].to_numpy(), rec["obj_torque_error_Nm"].to_numpy())
    rob = (rec["in_window_fraction"] >= 1.0) & (rec["failed_runs"] == 0)
    rec["robust_pareto"] = False
    if rob.any():
        sub = rec[rob]
        rec.loc[rob, "robust_pareto"] = pareto_mask(sub["obj_cycle_time_s"].to_numpy(), sub["obj_angle_spread_deg"].to_numpy())
    timings["total_s"] = time.perf_counter() - t0
    return SweepResult(spec, twin, key, frame, rec, study, out_p, parts, simulated, reused, runner.where, timings)


def _ask_tell(spec: SweepSpec, twin: Twin, study: optuna.Study, key: str, parts: Path, runner: Any, dr: pd.DataFrame,
              overrides: Callable[[pd.DataFrame, np.ndarray], RunMatrix],
              complete: Callable[[RunMatrix, _Chunk], tuple[np.ndarray, list[str | None]]], have: dict[int, int],
              timings: dict[str, float], progress: bool, on_batch: Callable[[int], None] | None) -> tuple[int, int]:
    """optuna samplers: ask a batch of trials, run them, checkpoint, tell. On resume, part
    rows whose trial was never told are dropped (their trials were failed and re-enqueued
    by :func:`capper_tune.studies.recover_stale_trials`, so they are run again)."""
    m = spec.samples
    reused = 0
    done_trials = set(have.values())
    files = sorted(parts.glob("part-*.parquet"))
    for p in files:
        f = _read_part(p)
        keep = f["trial"].isin(list(done_trials))
        if not keep.all():
            if keep.any():
                _write_part(p, f[keep].reset_index(drop=True))
            else:
                p.unlink()
        reused += int(keep.sum())
    nb = max((int(p.stem.split("-")[1]) for p in parts.glob("part-*.parquet")), default=-1) + 1
    count = len(have)
    dists: dict[str, optuna.distributions.BaseDistribution] = {p.name: p.distribution() for p in spec.swept}
    simulated = 0
    bar = progress_bar(total=spec.recipes * m, initial=count * m, desc=f"sweep {spec.name}", unit="run", enabled=progress)

    def items() -> Iterator[tuple[int, RunMatrix]]:
        b = nb
        # runner.map(window=1) asks for the next batch only once the last one is told,
        # so ``count`` is up to date here
        while count < spec.recipes:
            k = min(spec.recipes_per_batch, spec.recipes - count)
            ts = time.perf_counter()
            trials = []
            with warnings.catch_warnings():  # "heartbeat ... used with Study.optimize": ask/tell here
                warnings.filterwarnings("ignore", message=".*[Hh]eartbeat")
                for _ in range(k):
                    t = study.ask(dists)
                    tag_trial(t)
                    trials.append(t)
            timings["study_s"] += time.perf_counter() - ts
            pts = np.array([[t.params[p.name] for p in spec.swept] for t in trials], dtype=np.float64)
            rec = recipe_table(spec, twin, pts)
            rec.index = pd.RangeIndex(count, count + k)
            _check_recipes(spec, rec)
            slow = model_slowing(spec, twin, rec["slowing_torque_Nm"].to_numpy())
            ov = overrides(rec, slow)
            pending[b] = (trials, rec, slow, ov)
            yield b, ov
            b += 1

    pending: dict[int, tuple[list[optuna.trial.Trial], pd.DataFrame, np.ndarray, RunMatrix]] = {}
    try:
        ts = time.perf_counter()
        for b, chunk in runner.map(items(), window=1):
            trials, rec, slow, ov = pending.pop(b)
            vals, errs = complete(ov, chunk)
            timings["simulate_s"] += time.perf_counter() - ts
            ts = time.perf_counter()
            part = _batch_frame(rec, rec.index.to_numpy(), dr, slow, vals, errs, spec.torque_window_Nm, trials=[t.number for t in trials])
            _write_part(parts / f"part-{b:05d}.parquet", part)
            timings["parquet_s"] += time.perf_counter() - ts
            ts = time.perf_counter()
            st = recipe_stats(part, spec)
            for t, row in zip(trials, st.to_dict("records"), strict=True):
                for k, v in _trial_attrs(row, key).items():
                    t.set_user_attr(k, v)
                t.set_user_attr("window_violation", float(row["violation"]))
                if spec.sampler == "random":  # the others store it through constraints_func
                    for k, v in _constraint_attr(row).items():
                        study._storage.set_trial_system_attr(t._trial_id, k, v)
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message=".*[Hh]eartbeat")
                    study.tell(t, _values(row, spec))
                have[int(row["recipe"])] = t.number
                count += 1
            timings["study_s"] += time.perf_counter() - ts
            simulated += len(trials) * m
            bar.update(len(trials) * m)
            interrupt.check()  # a Ctrl-C swallowed on its way
            if on_batch:
                on_batch(b)
            ts = time.perf_counter()
    finally:
        bar.close()
    return simulated, reused
