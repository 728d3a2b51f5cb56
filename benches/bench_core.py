"""Benchmarks of the simulation core. Prints figures; asserts nothing (not a test).

Run from the repository root, with the extension built in release mode::

    python benches/bench_core.py [--reps 5] [--batch 64] [--window-ms 5] [--json FILE]

Measured side by side in one run, each as the median of ``--reps`` repetitions:

1. switching fidelity, the test-6 cycle (2 s, dt = 1 us): wall per cycle, ns per
   dual-axis step (target <= 40 ns, i.e. <= 80 ms per cycle);
2. averaged fidelity, the test-6 cycle (dt = 50 us): wall per cycle (target <= 1 ms),
   and the same run ended 40 ms after the head settles (``end_after_stop_s``, what the
   sweep runs; not the cycle figure's target);
3. the plain-Python reference (``capper_tune.twin.reference``) against the core on the same
   short switching window (target: core >= 200x faster);
4. ``simulate_batch`` of ``--batch`` averaged test-6 variants at threads = 1 and 2
   (target speed-up >= 1.8x);
5. lockstep lanes, side by side on one thread: ``--batch`` averaged test-6 variants
   with ``lanes=None`` against ``lanes=1`` (target >= 3x), and ``--sw-batch`` switching
   ones (target >= 2.5x, ``--sw-reps`` repetitions: a switching cycle is 2 M steps);
   and ``--batch`` averaged test-6 variants with the effects a campaign diagnose fits on
   the lab (:data:`LAB_EFFECTS`: the axial load and its friction, the general path, which
   is what every diagnose trial runs; no target of its own), and the same with the
   thread's speed weakening (:data:`WEAK_EFFECTS`, opt-in in diagnose; no target).
   The variants differ in alpha and, by one part in 1e9 a run, in the no-load torque
   (:func:`_distinct`), so that no two share their steps up to contact: these figures
   are the lanes alone, as before session 20;
6. contact groups (session 20): ``--batch`` averaged runs with the lab's effects as a
   campaign profile makes them, 8 configs (distinct before contact) at 8 alphas each, so
   each config's steps up to contact run once and its alphas go on from the fork in
   lockstep; against the same runs made distinct (:func:`_distinct`), both ``lanes=None``
   on one thread, alternated (no target of its own).
   Each as wall-clock and as process CPU time (on a shared machine the CPU time is the
   steadier of the two).

BLAS is held to one thread (``OPENBLAS_NUM_THREADS=1``, set before numpy loads): its
idle worker threads spin and, on a 2-core machine, take a core from the simulation
(measured under ``perf``: 40-50 % of the process's samples in ``blas_thread_server``).

"core" figures are the summary's ``wall_time_s`` (timed inside Rust, the time loop
only); "python" figures are wall-clock around the Python call (config flattening,
argument conversion, result arrays included).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import sys
import time
from typing import Any

# Before numpy loads (through capper_tune): see the module docstring.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import capper_tune as ct  # noqa: E402
from capper_tune import _core  # noqa: E402
from capper_tune.twin.reference import simulate_reference  # noqa: E402

_SW_BATCH = 16
_SW_REPS = 1
#: the effects of the lanes' general-path figure: near what `diagnose --tests 1-20` fits on
#: the bundled lab (session 11: k 37 kN/m, F0 60 N, mu_r 1.5 mm)
LAB_EFFECTS = {"axial_load": {"stiffness_N_per_m": 3.7e4, "preload_N": 60.0}, "top_load_friction": {"mu_r_m": 1.5e-3}}
#: the same with the thread's speed weakening (opt-in; in lanes since session 13)
WEAK_EFFECTS = {**LAB_EFFECTS, "thread_speed_weakening": {"weakening": 0.1, "speed_rad_s": 10.0}}


def _median_timed(fn, reps: int) -> tuple[float, Any]:
    """Median wall time [s] of fn() over reps calls, and the last result."""
    times = []
    out = None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _timed_lanes(runs: list, fid: str, lanes: int | None, reps: int) -> tuple[float, float, Any]:
    """Median wall and CPU time [s] of one-thread ``simulate_batch`` over reps calls."""
    walls, cpus = [], []
    out = None
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        out = _core.simulate_batch(runs, fid, 1, False, lanes)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), out


def _distinct(run: dict, i: int) -> dict:
    """``run`` with its no-load torque changed by i parts in 1e9: it acts from the rotation
    start, so runs made distinct this way share no steps up to contact (the core forks
    runs that do, ``contact_groups``), at the same cost per run."""
    p = run["params"]
    return {**run, "params": {**p, "rot_T_noload": p["rot_T_noload"] * (1.0 + 1e-9 * i)}}


def bench_lanes(cfg: Any, n_batch: int, n_sw: int, reps: int, sw_reps: int) -> dict[str, float]:
    """Figures 5 and 6: the lanes ratio, lanes=None against lanes=1, one thread; and the
    contact groups' ratio."""
    fig: dict[str, float] = {}
    cases = (("averaged", "averaged", n_batch, reps, cfg), ("switching", "switching", n_sw, sw_reps, cfg),
             ("effects", "averaged", n_batch, reps, cfg.replace(effects=LAB_EFFECTS)),
             ("weakening", "averaged", n_batch, reps, cfg.replace(effects=WEAK_EFFECTS)))
    for tag, fid, n, r, c in cases:
        runs = [_distinct(c.replace(alpha=0.8 + 0.4 * i / n).to_core(fid), i) for i in range(n)]
        w1, c1, o1 = _timed_lanes(runs, fid, 1, r)
        wn, cn, on = _timed_lanes(runs, fid, None, r)
        same = all(
            {k: v for k, v in a["summary"].items() if k != "wall_time_s"}
            == {k: v for k, v in b["summary"].items() if k != "wall_time_s"}
            for a, b in zip(o1, on, strict=True)
        )
        fig[f"lanes_{tag}_n"] = float(n)
        fig[f"lanes_{tag}_scalar_ms"] = 1e3 * w1
        fig[f"lanes_{tag}_lanes_ms"] = 1e3 * wn
        fig[f"lanes_{tag}_ratio_wall"] = w1 / wn
        fig[f"lanes_{tag}_scalar_cpu_ms"] = 1e3 * c1
        fig[f"lanes_{tag}_lanes_cpu_ms"] = 1e3 * cn
        fig[f"lanes_{tag}_ratio_cpu"] = c1 / cn
        fig[f"lanes_{tag}_summaries_identical"] = float(same)
    # 6. contact groups: 8 configs at n/8 alphas each (consecutive), against the same runs
    # made distinct before contact; alternated, lanes=None, one thread
    c = cfg.replace(effects=LAB_EFFECTS)
    alphas = [c.replace(alpha=0.8 + 0.4 * (i % 8) / 8).to_core("averaged") for i in range(n_batch)]
    grouped = [_distinct(r, i // 8) for i, r in enumerate(alphas)]
    distinct = [_distinct(r, i) for i, r in enumerate(alphas)]
    tg, td = [], []
    for _ in range(reps):
        for runs, acc in ((grouped, tg), (distinct, td)):
            t0 = time.perf_counter()
            _core.simulate_batch(runs, "averaged", 1, False, None)
            acc.append(time.perf_counter() - t0)
    fig["groups_n"] = float(n_batch)
    fig["groups_grouped_ms"] = 1e3 * statistics.median(tg)
    fig["groups_distinct_ms"] = 1e3 * statistics.median(td)
    fig["groups_ratio_wall"] = statistics.median(td) / statistics.median(tg)
    return fig


def bench(reps: int, n_batch: int, window_ms: float) -> dict[str, float]:
    lab = ct.load_lab()
    cfg = ct.config_for_test(lab, 6)
    fig: dict[str, float] = {}

    # Warm up (imports, page faults, the lab cache).
    ct.simulate(cfg, "averaged")
    ct.simulate(cfg.replace(t_end_s=0.01), "switching")

    # 1. switching cycle
    core_walls = []

    def sw() -> Any:
        r = ct.simulate(cfg, "switching")
        core_walls.append(r.summary["wall_time_s"])
        return r

    py_wall, r = _median_timed(sw, reps)
    steps = r.summary["steps"]
    fig["switching_cycle_python_ms"] = 1e3 * py_wall
    fig["switching_cycle_core_ms"] = 1e3 * statistics.median(core_walls)
    fig["switching_ns_per_step"] = 1e9 * statistics.median(core_walls) / steps
    fig["switching_steps"] = float(steps)

    # 2. averaged cycle
    core_walls = []

    def av() -> Any:
        r = ct.simulate(cfg, "averaged")
        core_walls.append(r.summary["wall_time_s"])
        return r

    py_wall, r = _median_timed(av, max(reps, 20))
    fig["averaged_cycle_python_ms"] = 1e3 * py_wall
    fig["averaged_cycle_core_ms"] = 1e3 * statistics.median(core_walls)
    fig["averaged_steps"] = float(r.summary["steps"])
    run = cfg.to_core("averaged")
    run = {**run, "params": {**run["params"], "end_after_stop_s": 0.04}}
    early_walls = []

    def av_early() -> Any:
        s = _core.simulate(run, "averaged", False)["summary"]
        early_walls.append(s["wall_time_s"])
        return s

    _, s = _median_timed(av_early, max(reps, 20))
    fig["averaged_early_core_ms"] = 1e3 * statistics.median(early_walls)
    fig["averaged_early_steps"] = float(s["steps"])

    # 3. reference vs core on the same short switching window (out_dt = 10 us)
    t_w = window_ms * 1e-3
    wcfg = cfg.replace(t_end_s=t_w, out_dt_s=1e-5, rotation_start_cam_deg=0.36)
    run = wcfg.to_core("switching")
    ref_wall, _ = _median_timed(lambda: simulate_reference(run, t_w), max(1, min(reps, 3)))
    core_walls = []

    def core_window() -> Any:
        r = _core.simulate(run, "switching", True)
        core_walls.append(r["summary"]["wall_time_s"])
        return r

    core_py, _ = _median_timed(core_window, max(reps, 20))
    fig["window_ms"] = window_ms
    fig["reference_window_s"] = ref_wall
    fig["core_window_python_ms"] = 1e3 * core_py
    fig["core_window_core_ms"] = 1e3 * statistics.median(core_walls)
    fig["reference_over_core_python"] = ref_wall / core_py
    fig["reference_over_core_core"] = ref_wall / statistics.median(core_walls)

    # 4. batch scaling (runs distinct before contact, as in figure 5)
    runs4 = [_distinct(cfg.replace(alpha=0.8 + 0.4 * i / n_batch).to_core("averaged"), i) for i in range(n_batch)]
    for threads in (1, 2):
        core_sums: list[float] = []

        def batch(threads: int = threads, sums: list[float] = core_sums) -> Any:
            rs = _core.simulate_batch(runs4, "averaged", threads, True, None)
            sums.append(sum(x["summary"]["wall_time_s"] for x in rs))
            return rs

        w, _ = _median_timed(batch, reps)
        fig[f"batch{n_batch}_threads{threads}_ms"] = 1e3 * w
        fig[f"batch{n_batch}_threads{threads}_core_sum_ms"] = 1e3 * statistics.median(core_sums)
    fig["batch_speedup_2_over_1"] = fig[f"batch{n_batch}_threads1_ms"] / fig[f"batch{n_batch}_threads2_ms"]
    fig.update(bench_lanes(cfg, n_batch, _SW_BATCH, reps, _SW_REPS))
    fig["reps"] = float(reps)
    fig["cpu_count"] = float(os.cpu_count() or 0)
    return fig


def _table(fig: dict[str, float], n_batch: int) -> str:
    ok = lambda c: "ok" if c else "MISS"  # noqa: E731
    rows = [
        ("switching, test-6 cycle (core)", f"{fig['switching_cycle_core_ms']:.1f} ms", "<= 80 ms",
         ok(fig["switching_cycle_core_ms"] <= 80)),
        ("switching, test-6 cycle (python)", f"{fig['switching_cycle_python_ms']:.1f} ms", "", ""),
        ("switching, per dual-axis step", f"{fig['switching_ns_per_step']:.1f} ns", "<= 40 ns",
         ok(fig["switching_ns_per_step"] <= 40)),
        ("averaged, test-6 cycle (core)", f"{fig['averaged_cycle_core_ms']:.3f} ms", "<= 1 ms",
         ok(fig["averaged_cycle_core_ms"] <= 1)),
        ("averaged, test-6 cycle (python)", f"{fig['averaged_cycle_python_ms']:.3f} ms", "", ""),
        (f"averaged, ended 40 ms after settling ({fig['averaged_early_steps']:.0f} of {fig['averaged_steps']:.0f} steps)",
         f"{fig['averaged_early_core_ms']:.3f} ms", "", ""),
        (f"reference, {fig['window_ms']:g} ms switching window", f"{fig['reference_window_s']:.3f} s", "", ""),
        ("core, same window (core / python)",
         f"{fig['core_window_core_ms']:.3f} / {fig['core_window_python_ms']:.3f} ms", "", ""),
        ("reference / core (core timing)", f"{fig['reference_over_core_core']:.0f}x", ">= 200x",
         ok(fig["reference_over_core_core"] >= 200)),
        ("reference / core (python timing)", f"{fig['reference_over_core_python']:.0f}x", ">= 200x",
         ok(fig["reference_over_core_python"] >= 200)),
        (f"batch {n_batch} averaged, threads=1", f"{fig[f'batch{n_batch}_threads1_ms']:.1f} ms", "", ""),
        (f"batch {n_batch} averaged, threads=2", f"{fig[f'batch{n_batch}_threads2_ms']:.1f} ms", "", ""),
        ("batch speed-up 2 / 1 threads", f"{fig['batch_speedup_2_over_1']:.2f}x", ">= 1.8x",
         ok(fig["batch_speedup_2_over_1"] >= 1.8)),
    ]  # fmt: skip
    for tag, target in (("averaged", 3.0), ("switching", 2.5), ("effects", 0.0), ("weakening", 0.0)):
        n = int(fig[f"lanes_{tag}_n"])
        same = "identical" if fig[f"lanes_{tag}_summaries_identical"] else "DIFFER"
        rows += [
            (f"lanes, {n} {tag} runs, 1 thread, lanes=1 (wall / cpu)",
             f"{fig[f'lanes_{tag}_scalar_ms']:.1f} / {fig[f'lanes_{tag}_scalar_cpu_ms']:.1f} ms", "", ""),
            (f"lanes, {n} {tag} runs, 1 thread, lanes=None (wall / cpu)",
             f"{fig[f'lanes_{tag}_lanes_ms']:.1f} / {fig[f'lanes_{tag}_lanes_cpu_ms']:.1f} ms", "", same),
            (f"lanes ratio, {tag} (wall)", f"{fig[f'lanes_{tag}_ratio_wall']:.2f}x", f">= {target:g}x" if target else "",
             ok(fig[f"lanes_{tag}_ratio_wall"] >= target) if target else ""),
            (f"lanes ratio, {tag} (cpu)", f"{fig[f'lanes_{tag}_ratio_cpu']:.2f}x", f">= {target:g}x" if target else "",
             ok(fig[f"lanes_{tag}_ratio_cpu"] >= target) if target else ""),
        ]  # fmt: skip
    rows += [
        (f"contact groups, {int(fig['groups_n'])} runs as 8 configs x 8 alphas, lanes=None", f"{fig['groups_grouped_ms']:.1f} ms", "", ""),
        ("  the same runs distinct before contact", f"{fig['groups_distinct_ms']:.1f} ms", "", ""),
        ("contact groups ratio, distinct / grouped (wall)", f"{fig['groups_ratio_wall']:.2f}x", "", ""),
    ]  # fmt: skip
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = [f"{'figure':<{w0}}  {'median':>{w1}}  {'target':<8}  ", "-" * (w0 + w1 + 20)]
    lines += [f"{a:<{w0}}  {b:>{w1}}  {c:<8}  {d}" for a, b, c, d in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=5, help="repetitions per figure (median)")
    ap.add_argument("--batch", type=int, default=64, help="configs in the batch figure")
    ap.add_argument("--window-ms", type=float, default=5.0, help="reference-vs-core window [ms]")
    ap.add_argument("--sw-batch", type=int, default=16, help="switching runs in the lanes figure")
    ap.add_argument("--sw-reps", type=int, default=1, help="repetitions of the switching lanes figure")
    ap.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")
    args = ap.parse_args(argv)
    global _SW_BATCH, _SW_REPS
    _SW_BATCH, _SW_REPS = args.sw_batch, args.sw_reps
    cmd = " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv])
    fig = bench(args.reps, args.batch, args.window_ms)
    print(f"command: {cmd}")
    print(f"python {platform.python_version()}, {platform.machine()}, {os.cpu_count()} cpus, reps {args.reps}, "
          f"lanes {_core.LANES} ({_core.LANE_ISA}), load average {os.getloadavg()[0]:.1f}")
    print(_table(fig, args.batch))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"command": cmd, "figures": fig}, f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
