"""The sweep's plots: the Pareto front and the effect of each setting."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from capper_tune.sweep.report import _robust
from capper_tune.sweep.run import SweepResult

__all__ = ["sweep_plots"]



def sweep_plots(res: SweepResult, outdir: Path) -> list[Path]:
    """``pareto.png``: cycle time against torque error (colour = angle spread; recipes with a
    failed draw marked x) with the Pareto front, and, among the robust recipes, cycle time
    against angle spread with its front and the robust best. ``effects.png``: outcomes
    against each swept parameter (scatter, or box plots for few levels), one y scale per
    outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from capper_tune.plots import save_figure

    outdir.mkdir(parents=True, exist_ok=True)
    rec, spec = res.recipes, res.spec
    paths = []
    fig, axs = plt.subplots(1, 2, figsize=(14, 5.5))
    ax = axs[0]
    okr = rec[rec["failed_runs"] == 0]
    bad = rec[rec["failed_runs"] > 0]
    sc = ax.scatter(okr["obj_cycle_time_s"], okr["obj_torque_error_Nm"], c=okr["angle_past_engagement_deg_std"],
                    cmap="viridis", s=14, alpha=0.8)
    fig.colorbar(sc, ax=ax, label="angle spread past engagement [deg]")
    if not bad.empty:
        ax.scatter(bad["obj_cycle_time_s"], bad["obj_torque_error_Nm"], marker="x", c="0.5", s=18,
                   label=f"a draw failed to stop ({len(bad)})")
    fr = rec[rec["pareto"]].sort_values("obj_cycle_time_s")
    ax.step(fr["obj_cycle_time_s"], fr["obj_torque_error_Nm"], "r-", where="post", lw=1.2, label=f"Pareto front ({len(fr)})")
    ax.plot(fr["obj_cycle_time_s"], fr["obj_torque_error_Nm"], "ro", ms=5, mfc="none")
    ax.set_xlabel("mean capping-phase cycle time [s]")
    ax.set_ylabel(f"mean closure-torque error outside [{spec.torque_window_Nm[0]:g}, {spec.torque_window_Nm[1]:g}] Nm")
    ax.set_title(f"all {len(rec)} recipes x {spec.samples} draws")
    ax = axs[1]
    robust = _robust(rec)
    if robust.empty:
        ax.text(0.5, 0.5, "no recipe kept every draw\ninside the torque window", ha="center", va="center", transform=ax.transAxes)
    else:
        ax.scatter(robust["obj_cycle_time_s"], robust["obj_angle_spread_deg"], s=14, alpha=0.7, label=f"robust recipes ({len(robust)})")
        rf = robust[robust["robust_pareto"]].sort_values("obj_cycle_time_s")
        ax.step(rf["obj_cycle_time_s"], rf["obj_angle_spread_deg"], "r-", where="post", lw=1.2, label=f"front ({len(rf)})")
        b = robust.sort_values(["obj_cycle_time_s", "obj_angle_spread_deg"]).iloc[0]
        ax.plot(b["obj_cycle_time_s"], b["obj_angle_spread_deg"], "k*", ms=14, label=f"robust best (recipe {int(b['recipe'])})")
    ax.set_xlabel("mean capping-phase cycle time [s]")
    ax.set_ylabel("angle spread past engagement [deg]")
    ax.set_title("robust recipes: every draw inside the torque window")
    for ax in axs:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(f"sweep {spec.name}")
    paths.append(save_figure(fig, outdir / "pareto.png", dpi=110))

    sw = [p.name for p in spec.swept]
    rows = [("closure_torque_Nm_mean", "closure torque [Nm]"), ("cycle_time_s_mean", "cycle time [s]"),
            ("angle_past_engagement_deg_std", "angle spread [deg]"), ("in_window_fraction", "in window [-]"),
            ("peak_rot_torque_Nm_max", "peak rot. torque [Nm]")]
    # One y scale per outcome (row): the parameters' effects on it compare at a glance, and
    # the inner columns need no tick labels of their own. One x scale per parameter
    # (column), labelled once under the bottom row.
    fig, axs = plt.subplots(len(rows), len(sw), figsize=(3.2 * len(sw), 2.3 * len(rows)), squeeze=False, sharey="row", sharex="col")
    for j, pname in enumerate(sw):
        x = rec[pname].to_numpy()
        levels = np.unique(x)
        for i, (col, label) in enumerate(rows):
            ax = axs[i, j]
            y = rec[col].to_numpy()
            if len(levels) <= 12:
                data = [y[(x == lv) & np.isfinite(y)] for lv in levels]
                ax.boxplot(data, positions=range(len(levels)), widths=0.6)
                ax.set_xticks(range(len(levels)), [f"{lv:.3g}" for lv in levels], fontsize=7)
            else:
                ax.scatter(x, y, s=5, alpha=0.5)
            if col == "closure_torque_Nm_mean":
                ax.axhspan(*spec.torque_window_Nm, color="g", alpha=0.15)
            if j == 0:
                ax.set_ylabel(label, fontsize=8)
            if i == len(rows) - 1:
                ax.set_xlabel(f"{pname}", fontsize=8)
            ax.grid(alpha=0.3)
    fig.suptitle(f"sweep {spec.name}: effect of each parameter (one point per recipe, statistics over {spec.samples} "
                 "draws; event outcomes over the draws that stopped)")
    paths.append(save_figure(fig, outdir / "effects.png", dpi=100))
    return paths
