"""``capper-tune sweep``: parse, run, write the parquet, report and plots, print where
each went.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from capper_tune.errors import InputError
from capper_tune.io.campaign import load_lab
from capper_tune.paths import check_output, storage_url, write_text
from capper_tune.publish import artifact_dir
from capper_tune.sweep.plots import sweep_plots
from capper_tune.sweep.report import _clean, sweep_report
from capper_tune.sweep.run import run_sweep
from capper_tune.sweep.spec import load_spec
from capper_tune.sweep.twin import campaign_twin

__all__ = ["sweep_command"]



# --------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------


def sweep_command(a: argparse.Namespace) -> int:
    """``capper-tune sweep``: run or resume the sweep, write parquet, study, report, plots."""
    spec = load_spec(a.spec)
    for flag, v in (("--runs", a.runs), ("--samples", a.samples)):
        if v is not None and v < 1:
            raise InputError(f"must be >= 1, got {v}", key=flag)
    # --seed defaults to 0 in the parser, so 0 leaves the spec's seed
    spec = spec.with_overrides(recipes=a.runs, samples=a.samples, seed=a.seed or None)
    lab = load_lab(a.data)
    inputs = [Path(spec.source)] if spec.source else []
    twin_report = getattr(a, "twin", None)
    twin = None
    twin_s = 0.0
    if twin_report is not None:
        # the command line wins over the spec's own twin settings (twin.diagnose_report)
        ignored = f"; the spec's twin.diagnose_report = {spec.diagnose_report!r} is not used" if spec.diagnose_report is not None else ""
        print(f"twin: --twin {twin_report} (campaign report) on the spec's twin.test = {spec.test}{ignored}")
        t0 = time.perf_counter()
        twin = campaign_twin(lab, spec.test, twin_report)
        twin_s = time.perf_counter() - t0
        inputs.append(Path(twin_report))
    elif spec.diagnose_report:
        rp = Path(spec.diagnose_report)
        inputs.append(rp if rp.is_absolute() or not spec.source else Path(spec.source).parent / rp)
    outdir = Path(f"out/sweep-{spec.name}")
    report_p = check_output(a.report or outdir / "report.json", [lab.root, *inputs], "--report")
    plots_dir = Path(a.plots) if a.plots else outdir / "plots"
    check_output(plots_dir / "pareto.png", [lab.root, *inputs], "--plots")
    artifacts = artifact_dir(a.storage, getattr(a, "artifacts", None))
    check_output(artifacts / "x", [lab.root, *inputs], "--artifacts")
    res = run_sweep(spec, lab, storage=a.storage, study_name=a.study, out=a.out or outdir / "runs.parquet",
                    jobs=a.jobs, scheduler=a.scheduler, inputs=inputs, twin=twin)
    res.timings["twin_s"] += twin_s  # the campaign twin is resolved here, before run_sweep's clock
    res.timings["total_s"] += twin_s
    tw = res.twin
    print(f"twin: test {tw.test}, {tw.source}")
    print(f"      alpha = {tw.alpha:.4f}, slowing threshold = {tw.slowing_scale:.4f} x setting"
          + (" (scaled)" if spec.slowing_torque == "scaled" else " (unused: 'model')"))
    print(f"      alpha draws: {tw.alpha_draws(spec.alpha_std_scale)['distribution']}")
    n = len(res.frame)
    tt = res.timings
    print(f"{len(res.recipes)} recipes x {spec.samples} draws = {n} runs [{spec.sampler}, {spec.fidelity}, {res.where}]: "
          f"{res.runs_simulated} simulated, {res.runs_reused} from checkpoints, {tt['total_s']:.1f} s "
          f"(twin {tt['twin_s']:.1f}, simulate {tt['simulate_s']:.1f}, parquet {tt['parquet_s']:.1f}, "
          f"study {tt['study_s']:.1f}, of which waited for {tt['study_wait_s']:.1f})")
    rep = sweep_report(res)
    rb = rep["robust_best"]
    if rb["count"]:
        b = rb["recipes"][0]
        s = b["settings"]
        print(f"robust best of {rb['count']} recipes with every draw in [{spec.torque_window_Nm[0]:g}, {spec.torque_window_Nm[1]:g}] Nm: "
              f"recipe {b['recipe']}: head {s['head_speed_rpm']:.0f} rpm, closure {s['closure_speed_rpm']:.0f} rpm, "
              f"slowing {s['slowing_torque_Nm']:.3f} Nm, current {s['current_limit_rot_A']:.3f} A, start {s['rotation_start_cam_deg']:.1f} deg "
              f"-> cycle {b['cycle_time_s']['mean']:.3f} s, torque {b['closure_torque_Nm']['mean']:.3f} +- {b['closure_torque_Nm']['std']:.3f} Nm, "
              f"angle spread {b['objectives']['angle_spread_deg']:.2f} deg")
    else:
        print(f"robust best: {rb['message']}")
    print(f"Pareto front (cycle time vs torque error): {len(rep['pareto_front']['recipes'])} recipes")
    print(f"wrote runs: {res.out} (checkpoint parts: {res.parts_dir})")
    print(f"study '{res.study.study_name}' in {storage_url(a.storage)}: {rep['study']['trials']} trials "
          f"(optuna-dashboard {storage_url(a.storage)}, or capper-tune dashboard)")
    write_text(report_p, json.dumps(_clean(rep), indent=2))
    print(f"wrote report: {report_p}")
    plots = sweep_plots(res, plots_dir)
    for p in plots:
        print(f"wrote plot: {p}")
    from capper_tune.sweep.notes import publish_sweep

    publish_sweep(res.study, _clean(rep), plots, artifacts=artifacts, report_path=report_p)
    return 0
