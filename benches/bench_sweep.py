"""Benchmarks of ``capper-tune sweep``. Prints figures; asserts nothing (not a test).

Run from the repository root, with the extension built in release mode::

    python benches/bench_sweep.py [--reps 3] [--runs 4096] [--big 10000] [--samples 16] [--json FILE]

Measured side by side in one run, each as the median of ``--reps`` repetitions, on the
bundled lab's test-6 twin and the default spec's ranges (sobol, averaged):

1. the core alone: ``sweep.run_chunk`` over the sweep's ``--runs`` runs (its run
   matrices: runs ended early, ``end_after_stop_s``, but one per batch) on all local
   cores, batches of 1024 (the ceiling the sweep can reach); and the same runs all to the
   end of the cycle (what the sweep ran before the early end);
2. an end-to-end sweep of ``--runs`` runs (``run_sweep``: run matrices, core batches, parquet
   parts and the final parquet, one optuna trial per recipe in a fresh SQLite storage),
   runs/s (target >= 1,000 runs/s on 2 cores), with the time split into simulate / parquet
   / study (the study is written in a background thread while the next batch runs;
   "waited" is what the end of the sweep still had to wait for it);
3. the same with a ``*.journal`` storage (the multi-process storage, cheaper writes);
4. the wall time of a ``--big``-run sweep, SQLite (target <= 30 s);
5. the ``--runs`` sweep through Dask on loopback, ``LocalCluster(n_workers=1|2,
   threads_per_worker=1)`` worker processes, and the speed-up of 2 workers over 1.

The twin is resolved once beforehand (a short fit in a temporary storage); every
repetition writes into fresh folders and a fresh storage so nothing is resumed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import capper_tune as ct
from capper_tune import sweep as sw
from capper_tune.identify.fit import run_fit


def _spec(runs: int, samples: int) -> sw.SweepSpec:
    return sw.load_spec().with_overrides(recipes=max(runs // samples, 1), samples=samples, name="bench")


def _sweep(spec: sw.SweepSpec, lab: Any, twin: sw.Twin, root: Path, storage: str, scheduler: str | None = None) -> sw.SweepResult:
    return sw.run_sweep(spec, lab, twin=twin, storage=storage, out=root / "runs.parquet", scheduler=scheduler,
                        progress=False, log=lambda s: None)


def _median(xs: list[float]) -> float:
    return statistics.median(xs)


def bench(reps: int, runs: int, big: int, samples: int) -> dict[str, float]:
    lab = ct.load_lab()
    fig: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        tmpd = Path(tmp)
        fit_url = f"sqlite:///{tmpd / 'fit.db'}"
        run_fit(lab, 6, trials=10, storage=fit_url, progress=False)
        twin = sw.fitted_twin(lab, 6, storage=fit_url, diagnose_report="", progress=False, log=lambda s: None)
        spec = _spec(runs, samples)
        n_runs = spec.n_recipes * spec.samples
        fig["runs"] = float(n_runs)
        fig["recipes"] = float(spec.n_recipes)
        fig["samples"] = float(spec.samples)

        # 1. the core alone, on the sweep's run matrices
        base = twin.config.to_core("averaged")
        rec = sw.recipe_table(spec, twin)
        slow = sw.model_slowing(spec, twin, rec["slowing_torque_Nm"].to_numpy())
        dr = sw.draws(spec, twin)
        t_end = twin.config.model.t_end_s
        for kind, end in (("core", sw.early_end_s(base)), ("core_full", 0.0)):
            ov = sw.run_matrix(rec, slow, dr, twin.config.cap, t_end, end, base["params"]["vert_I_lim"])
            sw.run_chunk(base, ov[:256], "averaged", None)  # warm-up
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                for i in range(0, len(ov), 1024):
                    sw.run_chunk(base, ov[i:i + 1024], "averaged", None)
                times.append(time.perf_counter() - t0)
            fig[f"{kind}_runs_per_s"] = n_runs / _median(times)

        def timed(kind: str, spec: sw.SweepSpec, storage_of: Any, scheduler: str | None = None) -> None:
            tot, sim, pq, st, wt = [], [], [], [], []
            for k in range(reps):
                root = tmpd / f"{kind}-{k}"
                res = _sweep(spec, lab, twin, root, storage_of(root), scheduler)
                assert res.runs_simulated == spec.n_recipes * spec.samples  # nothing resumed
                t = res.timings
                tot.append(t["total_s"])
                sim.append(t["simulate_s"])
                pq.append(t["parquet_s"])
                st.append(t["study_s"])
                wt.append(t["study_wait_s"])
            n = spec.n_recipes * spec.samples
            fig[f"{kind}_wall_s"] = _median(tot)
            fig[f"{kind}_runs_per_s"] = n / _median(tot)
            fig[f"{kind}_simulate_s"] = _median(sim)
            fig[f"{kind}_parquet_s"] = _median(pq)
            fig[f"{kind}_study_s"] = _median(st)
            fig[f"{kind}_study_wait_s"] = _median(wt)

        sqlite = lambda root: f"sqlite:///{root / 'studies.db'}"  # noqa: E731
        journal = lambda root: str(root / "studies.journal")  # noqa: E731
        timed("sweep_sqlite", spec, sqlite)
        timed("sweep_journal", spec, journal)
        big_spec = _spec(big, samples)
        fig["big_runs"] = float(big_spec.n_recipes * big_spec.samples)
        timed("big_sqlite", big_spec, sqlite)

        from dask.distributed import LocalCluster

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for nw in (1, 2):
                with LocalCluster(n_workers=nw, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=40) as cluster:
                    addr = cluster.scheduler_address
                    _sweep(_spec(64, 4), lab, twin, tmpd / f"warm-{nw}", journal(tmpd / f"warm-{nw}"), addr)  # workers import
                    timed(f"dask{nw}", spec, journal, addr)
        fig["dask_speedup_2_over_1"] = fig["dask1_wall_s"] / fig["dask2_wall_s"]
        fig["dask_sim_speedup_2_over_1"] = fig["dask1_simulate_s"] / fig["dask2_simulate_s"]
    fig["reps"] = float(reps)
    fig["cpu_count"] = float(os.cpu_count() or 0)
    return fig


def _table(fig: dict[str, float]) -> str:
    ok = lambda c: "ok" if c else "MISS"  # noqa: E731
    n, nb = int(fig["runs"]), int(fig["big_runs"])

    def split(k: str) -> str:
        return (f"sim {fig[f'{k}_simulate_s']:.1f} / pq {fig[f'{k}_parquet_s']:.2f} / study {fig[f'{k}_study_s']:.1f}"
                f" (waited {fig[f'{k}_study_wait_s']:.1f}) s")

    rows = [
        (f"core alone, {n} runs (the sweep's, early end)", f"{fig['core_runs_per_s']:.0f} runs/s", ">= 1000",
         ok(fig["core_runs_per_s"] >= 1000), ""),
        (f"core alone, {n} runs to the end of the cycle", f"{fig['core_full_runs_per_s']:.0f} runs/s", "", "", ""),
        (f"sweep {n} runs, sqlite study", f"{fig['sweep_sqlite_runs_per_s']:.0f} runs/s", ">= 1000",
         ok(fig["sweep_sqlite_runs_per_s"] >= 1000), split("sweep_sqlite")),
        (f"sweep {n} runs, journal study", f"{fig['sweep_journal_runs_per_s']:.0f} runs/s", ">= 1000",
         ok(fig["sweep_journal_runs_per_s"] >= 1000), split("sweep_journal")),
        (f"sweep {nb} runs, sqlite study (wall)", f"{fig['big_sqlite_wall_s']:.1f} s", "<= 30 s",
         ok(fig["big_sqlite_wall_s"] <= 30), split("big_sqlite")),
        (f"dask 1 worker, {n} runs (journal)", f"{fig['dask1_runs_per_s']:.0f} runs/s", "", "", split("dask1")),
        (f"dask 2 workers, {n} runs (journal)", f"{fig['dask2_runs_per_s']:.0f} runs/s", "", "", split("dask2")),
        ("dask speed-up 2 / 1 workers (wall)", f"{fig['dask_speedup_2_over_1']:.2f}x", "", "", ""),
        ("dask speed-up 2 / 1 workers (sim)", f"{fig['dask_sim_speedup_2_over_1']:.2f}x", "", "", ""),
    ]  # fmt: skip
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = [f"{'figure':<{w0}}  {'median':>{w1}}  {'target':<8}  {'':4}  split", "-" * (w0 + w1 + 60)]
    lines += [f"{a:<{w0}}  {b:>{w1}}  {c:<8}  {d:4}  {e}" for a, b, c, d, e in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=3, help="repetitions per figure (median)")
    ap.add_argument("--runs", type=int, default=4096, help="runs of the throughput sweeps")
    ap.add_argument("--big", type=int, default=10000, help="runs of the wall-time sweep")
    ap.add_argument("--samples", type=int, default=16, help="draws per recipe")
    ap.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")
    args = ap.parse_args(argv)
    cmd = " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv])
    print(f"command: {cmd}", flush=True)
    fig = bench(args.reps, args.runs, args.big, args.samples)
    print(f"python {platform.python_version()}, {platform.machine()}, {os.cpu_count()} cpus, reps {args.reps}, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(_table(fig))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"command": cmd, "figures": fig}, f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
