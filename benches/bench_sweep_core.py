"""The core of ``capper-tune sweep --runs 500 --samples 8``, lanes against the scalar path.
Prints figures; asserts nothing (not a test).

Run from the repository root, with the extension built in release mode::

    python benches/bench_sweep_core.py [--reps 3] [--runs 500] [--samples 8] [--storage URL] [--json FILE]

The sweep's own run matrices (the default spec's Sobol recipes x draws on the test-6
twin, runs ended early but one per batch, batches of 1024 runs) go through the core's
``simulate_overrides`` with ``lanes=1`` and ``lanes=None`` in turn, ``--reps`` times
each, at 1 and 2 threads: the median wall and process CPU time, runs/s, and the ratio
of the medians (target: >= 5,000 runs/s simulated). The twin carries the lab's measured
speed-sensor disturbance, as every sweep's does. The summaries of both are compared bit
for bit (but ``wall_time_s``).

The twin: the stored ``fit-test-6`` study of ``--storage`` (default: a 10-trial fit in a
temporary storage, as ``bench_sweep.py``).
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
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # see bench_core.py

import capper_tune as ct  # noqa: E402
import numpy as np  # noqa: E402
from capper_tune import _core  # noqa: E402
from capper_tune import sweep as sw  # noqa: E402
from capper_tune.identify.fit import run_fit  # noqa: E402


def _matrices(storage: str | None, runs: int, samples: int) -> tuple[dict, list]:
    lab = ct.load_lab()
    with tempfile.TemporaryDirectory(prefix="bench_sweep_core_") as tmp:
        url = storage
        if url is None:
            url = f"sqlite:///{Path(tmp) / 'fit.db'}"
            run_fit(lab, 6, trials=10, storage=url, progress=False)
        twin = sw.fitted_twin(lab, 6, storage=url, diagnose_report="", progress=False, log=lambda s: None)
    spec = sw.load_spec().with_overrides(recipes=runs, samples=samples)
    base = twin.config.to_core("averaged")
    rec = sw.recipe_table(spec, twin)
    slow = sw.model_slowing(spec, twin, rec["slowing_torque_Nm"].to_numpy())
    dr = sw.draws(spec, twin)
    ov = sw.run_matrix(rec, slow, dr, twin.config.cap, twin.config.model.t_end_s, sw.early_end_s(base),
                       base["params"]["vert_I_lim"])
    per = spec.recipes_per_batch * spec.samples
    return base, [ov[i:i + per] for i in range(0, len(ov), per)]


def bench(reps: int, runs: int, samples: int, storage: str | None) -> dict[str, float]:
    base, batches = _matrices(storage, runs, samples)
    n = sum(len(b) for b in batches)
    fig: dict[str, float] = {"runs": float(n), "batches": float(len(batches)),
                             "speed_dist_amp": float(base["params"]["speed_dist_amp"])}
    _core.simulate_overrides(base, list(batches[0].names), batches[0].values[:64], "averaged", None, None)  # warm-up
    for threads in (1, 2):
        walls: dict[str, list[float]] = {"scalar": [], "lanes": []}
        cpus: dict[str, list[float]] = {"scalar": [], "lanes": []}
        outs: dict[str, list[np.ndarray]] = {}
        for _ in range(reps):
            for tag, lanes in (("scalar", 1), ("lanes", None)):
                t0, c0 = time.perf_counter(), time.process_time()
                outs[tag] = [_core.simulate_overrides(base, list(b.names), b.values, "averaged", threads, lanes)[0]
                             for b in batches]
                walls[tag].append(time.perf_counter() - t0)
                cpus[tag].append(time.process_time() - c0)
        wall_col = list(_core.SUMMARY_NAMES).index("wall_time_s")
        same = all(np.array_equal(np.delete(a, wall_col, 1), np.delete(b, wall_col, 1), equal_nan=True)
                   for a, b in zip(outs["scalar"], outs["lanes"], strict=True))
        for tag in ("scalar", "lanes"):
            w, c = statistics.median(walls[tag]), statistics.median(cpus[tag])
            fig[f"t{threads}_{tag}_wall_s"] = w
            fig[f"t{threads}_{tag}_cpu_s"] = c
            fig[f"t{threads}_{tag}_runs_per_s"] = n / w
        fig[f"t{threads}_ratio_wall"] = fig[f"t{threads}_scalar_wall_s"] / fig[f"t{threads}_lanes_wall_s"]
        fig[f"t{threads}_ratio_cpu"] = fig[f"t{threads}_scalar_cpu_s"] / fig[f"t{threads}_lanes_cpu_s"]
        fig[f"t{threads}_summaries_identical"] = float(same)
    return fig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=3, help="repetitions per figure (median)")
    ap.add_argument("--runs", type=int, default=500, help="recipes, as the sweep's --runs")
    ap.add_argument("--samples", type=int, default=8, help="draws per recipe, as the sweep's --samples")
    ap.add_argument("--storage", help="the storage holding a fit-test-6 study (default: a short fit in a temporary one)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")
    a = ap.parse_args(argv)
    cmd = shlex.join([os.path.basename(sys.executable), *sys.argv])
    print(f"command: {cmd}")
    print(f"python {platform.python_version()}, {platform.machine()}, {os.cpu_count()} cpus, lanes {_core.LANES} "
          f"({_core.LANE_ISA}), load average {os.getloadavg()[0]:.1f}")
    fig = bench(a.reps, a.runs, a.samples, a.storage)
    print(f"{int(fig['runs'])} runs in {int(fig['batches'])} batches, speed-sensor disturbance {fig['speed_dist_amp']:.3f} rad/s")
    for t in (1, 2):
        print(f"threads={t}: lanes=1 {fig[f't{t}_scalar_wall_s']:.3f} s wall / {fig[f't{t}_scalar_cpu_s']:.3f} s cpu "
              f"({fig[f't{t}_scalar_runs_per_s']:,.0f} runs/s); lanes=None {fig[f't{t}_lanes_wall_s']:.3f} s / "
              f"{fig[f't{t}_lanes_cpu_s']:.3f} s ({fig[f't{t}_lanes_runs_per_s']:,.0f} runs/s, target >= 5,000 at 2); "
              f"ratio {fig[f't{t}_ratio_wall']:.2f}x wall, {fig[f't{t}_ratio_cpu']:.2f}x cpu; "
              f"{'identical' if fig[f't{t}_summaries_identical'] else 'DIFFERENT'}")
    if a.json:
        Path(a.json).write_text(json.dumps({"command": cmd, "figures": fig}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
