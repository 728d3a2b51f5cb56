"""What a person looks at after ``fit --tests`` or ``diagnose --tests``.

- ``predictions.png``: per test, the measured final wrap angle and closure time against the
  cross-validated prediction and its 90 % interval;
- ``alphas.png``: each sample's alpha_i against the population;
- ``torque_angle.png``: per test, the rotational torque against the wrap angle in the
  5-degree bins of the torque-angle metric (:func:`capper_tune.identify.metrics.torque_angle_curve`):
  the measured curve, the twin held out (the test's fold, at that fold's alpha_mean: the
  prediction whose RMS the report gives as ``after``) and the twin fitted (the final model at
  the sample's own alpha_i: ``fitted``). The curves are the metric's own, so each panel's
  RMS is the report's figure (``tests/test_campaign_diagnose.py`` checks it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

    from capper_tune.io.campaign import Lab

__all__ = ["TorqueAngle", "campaign_plots", "torque_angle_curves"]


@dataclass(frozen=True)
class TorqueAngle:
    """One test's torque-angle curves [Nm], indexed by 5-degree wrap-angle bin."""

    test: int
    series: str
    measured: pd.Series
    heldout: pd.Series | None
    fitted: pd.Series | None

    def rms(self, which: str) -> float:
        """RMS difference [Nm] of ``which`` ("heldout" or "fitted") against the measured
        curve over the bins both cover: the torque-angle metric."""
        twin = getattr(self, which)
        if twin is None:
            return float("nan")
        common = twin.index.intersection(self.measured.index)
        if not len(common):
            return float("nan")
        return float(np.sqrt(np.mean((twin[common] - self.measured[common]) ** 2)))


def _shared_of(row: Mapping[str, Any]) -> dict[str, float]:
    """A per-fold row's shared parameters: the base ones and the ``effect.param`` ones."""
    from capper_tune.identify.campaign import SHARED_PARAMS

    return {k: float(v) for k, v in row.items() if k in SHARED_PARAMS or ("." in k and isinstance(v, (int, float)))}


def torque_angle_curves(rep: Mapping[str, Any], lab: Lab, fidelity: str = "averaged") -> list[TorqueAngle]:
    """Each test's measured, held-out and fitted torque-angle curves, from the report
    ``rep`` of a campaign fit or diagnose on ``lab``: the runs the report's ``after`` and
    ``fitted`` metrics come from (the fold's settings read off its training tests, where
    the report keeps them, else the full fit's), in one batch of the core."""
    from capper_tune.identify.campaign import split_params
    from capper_tune.identify.cases import prepare_cases
    from capper_tune.identify.metrics import sim_comparison, torque_angle_curve
    from capper_tune.twin.sim import simulate_batch

    rows = rep["tests"]
    cases = {c.test: c for c in prepare_cases(lab, [int(r["test"]) for r in rows])}
    fm = rep["final_model"]
    full_settings = dict(rep.get("measured_settings") or {})
    folds = {int(f["fold"]): f for f in rep.get("cv", {}).get("per_fold", [])}
    cfgs, slots = [], []
    for r in rows:
        c = cases[int(r["test"])]
        f = folds.get(int(r["fold"]))
        if f is not None:
            base, eff = split_params(_shared_of(f))
            cfg = c.config.replace(**dict(f.get("settings") or full_settings))
            cfgs.append(cfg.replace(**base, effects=eff, alpha=float(f["alpha_mean"])))
            slots.append((c.test, "heldout"))
        own = fm.get("samples", {}).get(str(c.test))
        if own is not None:
            cfg = c.config.replace(**full_settings)
            cfgs.append(cfg.replace(**fm["base"], effects=fm.get("effects") or {}, alpha=float(own["alpha"])))
            slots.append((c.test, "fitted"))
    res = simulate_batch(cfgs, fidelity, return_exceptions=True) if cfgs else []
    twins: dict[tuple[int, str], Any] = {}
    for slot, r in zip(slots, res, strict=True):
        twins[slot] = None if isinstance(r, Exception) else torque_angle_curve(*sim_comparison(r))
    out = []
    for r in rows:
        c = cases[int(r["test"])]
        out.append(TorqueAngle(c.test, c.series, torque_angle_curve(*c.measured), twins.get((c.test, "heldout")), twins.get((c.test, "fitted"))))
    return out


def plot_torque_angle(curves: Sequence[TorqueAngle], path: Path, title: str) -> Path:
    """The grid of :func:`torque_angle_curves`, one panel a test."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from capper_tune.identify.metrics import BIN_DEG
    from capper_tune.plots import save_figure

    n = len(curves)
    ncols = min(5, max(n, 1))
    nrows = max(1, math.ceil(n / ncols))
    fig, axs = plt.subplots(nrows, ncols, figsize=(3.3 * ncols, 2.5 * nrows + 0.9), sharex=True, sharey=True, squeeze=False)
    for ax, cv in zip(axs.flat, curves, strict=False):
        centre = BIN_DEG * (cv.measured.index.to_numpy() + 0.5)
        ax.plot(centre, cv.measured.to_numpy(), color="black", lw=1.2, label="measured")
        if cv.heldout is not None:
            ax.plot(BIN_DEG * (cv.heldout.index.to_numpy() + 0.5), cv.heldout.to_numpy(), color="tab:blue", lw=1.2,
                    label="twin, held out (fold's alpha_mean)")
        if cv.fitted is not None:
            ax.plot(BIN_DEG * (cv.fitted.index.to_numpy() + 0.5), cv.fitted.to_numpy(), "--", color="tab:orange", lw=1.0,
                    label="twin, fitted (own alpha_i)")
        ax.set_title(f"test {cv.test} ({cv.series}): RMS {cv.rms('heldout'):.3f} Nm", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axs.flat[n:]:
        ax.set_visible(False)
    for ax in axs[-1, :]:
        ax.set_xlabel("wrap angle since contact [deg]")
    for ax in axs[:, 0]:
        ax.set_ylabel("torque [Nm]")
    axs.flat[0].legend(loc="upper left", fontsize=7)
    fig.suptitle(title)
    return save_figure(fig, path)


def campaign_plots(rep: Mapping[str, Any], outdir: Path, lab: Lab | None = None, fidelity: str = "averaged") -> list[Path]:
    """What a person looks at (module docstring); the torque-angle grid where ``lab`` is
    given (it re-runs the report's held-out and fitted twins, one batch)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from capper_tune.plots import save_figure

    outdir.mkdir(parents=True, exist_ok=True)
    rows = rep["tests"]
    x = np.arange(len(rows))
    labels = [str(r["test"]) for r in rows]
    fig, axs = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    for ax, key, unit in ((axs[0], "final_wrap_angle_deg", "final wrap angle [deg]"), (axs[1], "closure_time_ms", "closure time [ms]")):
        lo = np.array([np.nan if r["interval90"][key][0] is None else r["interval90"][key][0] for r in rows], float)
        hi = np.array([np.nan if r["interval90"][key][1] is None else r["interval90"][key][1] for r in rows], float)
        meas = np.array([r["measured"][key] for r in rows], float)
        err = {"final_wrap_angle_deg": "final_angle_error_deg", "closure_time_ms": "closure_time_error_ms"}[key]
        pred = meas + np.array([r["after"].get(err, np.nan) for r in rows], float)
        ax.vlines(x, lo, hi, color="tab:blue", lw=6, alpha=0.35, label="twin, 90 % interval (cross-validated)")
        ax.plot(x, pred, "o", color="tab:blue", ms=5, label="twin at the population's mean alpha")
        ax.plot(x, meas, "kx", ms=8, label="measured")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axs[0].legend(loc="best")
    axs[1].set_xticks(x, labels)
    axs[1].set_xlabel("test")
    fig.suptitle(f"campaign fit on tests {rep['tests_spec']}: predictions of held-out tests")
    paths = [save_figure(fig, outdir / "predictions.png")]
    pop = rep["final_model"]["population"]
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.axhspan(pop["alpha_mean"] - pop["alpha_sd"], pop["alpha_mean"] + pop["alpha_sd"], color="tab:orange", alpha=0.2,
               label="population mean +- sd")
    ax.axhline(pop["alpha_mean"], color="tab:orange")
    ax.plot(x, [r["alpha"] for r in rows], "o", label="sample's alpha_i")
    ax.set_xticks(x, labels)
    ax.set_xlabel("test")
    ax.set_ylabel("alpha [-]")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    paths.append(save_figure(fig, outdir / "alphas.png"))
    if lab is not None and rows:
        curves = torque_angle_curves(rep, lab, fidelity)
        paths.append(plot_torque_angle(curves, outdir / "torque_angle.png",
                                       f"tests {rep['tests_spec']}: torque against wrap angle (5-degree bins), measured and twin"))
    return paths
