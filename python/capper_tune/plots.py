"""Pictures: simulation overview, overlays of measured and simulated tests, the spiral
graph against the thread, error tables. matplotlib (Agg) only; the core never plots."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

__all__ = ["plot_error_table", "plot_overlay", "plot_simulation", "save_figure", "spiral_axes"]


def save_figure(fig: Any, path: str | Path, dpi: int = 110) -> Path:
    """Lay out, write and close a figure; returns its path."""
    from capper_tune.paths import atomic_write

    try:
        fig.tight_layout()
        with atomic_write(path) as tmp:  # whole or not at all
            fig.savefig(tmp, dpi=dpi)
    finally:
        plt.close(fig)
    return Path(path)


def spiral_axes(ax: Any, wrap_deg: np.ndarray, height_mm: np.ndarray, pitch_mm: float, label: str, color: str | None = None, thread: bool = True) -> None:
    """The spiral graph: head height against wrap angle, with the thread line through the
    final point (one pitch per turn), as in seed section 4.5."""
    m = np.isfinite(wrap_deg) & np.isfinite(height_mm)
    w, h = wrap_deg[m], height_mm[m]
    ax.plot(w, h, label=label, color=color)
    if thread and len(w):
        wf, hf = w[-1], h[-1]
        tw = np.linspace(0.0, max(wf, 1.0), 50)
        ax.plot(tw, hf + pitch_mm * (wf - tw) / 360.0, "--", color="0.5", lw=1, label=f"thread, pitch {pitch_mm:g} mm")
    ax.set_xlabel("wrap angle since contact [deg]")
    ax.set_ylabel("head height [mm]")
    ax.grid(alpha=0.3)


def plot_simulation(frame: pd.DataFrame, summary: dict[str, Any], pitch_mm: float, path: str | Path, title: str = "") -> Path:
    """Head height, angle, speed and both torques over time, plus the spiral graph."""
    fig, axs = plt.subplots(3, 2, figsize=(12, 10))
    t = frame["time_s"]
    axs[0, 0].plot(t, frame["head_height_mm"], label="height")
    axs[0, 0].plot(t, frame["head_height_ref_mm"], "--", label="cam reference")
    axs[0, 0].set_ylabel("height [mm]")
    axs[0, 1].plot(t, frame["head_angle_deg"])
    axs[0, 1].set_ylabel("head angle [deg]")
    axs[1, 0].plot(t, frame["head_speed_rpm"], label="speed")
    axs[1, 0].plot(t, frame["rot_speed_ref_rpm"], "--", label="reference")
    axs[1, 0].set_ylabel("head speed [rpm]")
    axs[1, 1].plot(t, frame["rot_torque_Nm"], label="rotational motor")
    axs[1, 1].plot(t, frame["load_torque_Nm"], label="resistant")
    axs[1, 1].set_ylabel("torque [Nm]")
    axs[2, 0].plot(t, frame["vert_torque_Nm"])
    axs[2, 0].set_ylabel("vertical torque [Nm]")
    for ax in axs.flat[:5]:
        ax.set_xlabel("time since cam 0 [s]")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    t_end = summary.get("t_stop_s", float("nan"))
    if not np.isfinite(t_end):
        t_end = float(frame["time_s"].iloc[frame["head_height_ref_mm"].to_numpy().argmin()])
    after = (frame["time_s"] >= summary.get("t_contact_s", 0.0)) & (frame["time_s"] <= t_end)
    spiral_axes(axs[2, 1], frame["wrap_angle_deg"][after].to_numpy(), frame["head_height_mm"][after].to_numpy(), pitch_mm, "head path")
    axs[2, 1].legend(fontsize=8)
    fig.suptitle(title or "capper-tune simulation")
    return save_figure(fig, path)


def plot_overlay(
    measured: pd.DataFrame,
    sims: Sequence[tuple[str, pd.DataFrame]],
    pitch_mm: float,
    path: str | Path,
    title: str,
) -> Path:
    """Measured against simulated: angle, speed, torque over time, torque against wrap
    angle, the spiral graph, and the vertical position. Frames share the columns
    ``t_s, wrap_deg, speed_rpm, torque_Nm, height_mm``."""
    fig, axs = plt.subplots(3, 2, figsize=(13, 11))
    series = [("measured", measured, "k")] + [(n, f, None) for n, f in sims]
    for name, f, color in series:
        kw = {"color": color, "lw": 1.0 if color else 1.4, "label": name}
        axs[0, 0].plot(f["t_s"], f["wrap_deg"], **kw)
        axs[0, 1].plot(f["t_s"], f["speed_rpm"], **kw)
        axs[1, 0].plot(f["t_s"], f["torque_Nm"], **kw)
        axs[1, 1].plot(f["wrap_deg"], f["torque_Nm"], **kw)
        axs[2, 0].plot(f["t_s"], f["height_mm"], **kw)
        spiral_axes(axs[2, 1], f["wrap_deg"].to_numpy(), f["height_mm"].to_numpy(), pitch_mm, name, color, thread=name == "measured")
    labels = [("wrap angle [deg]", "time since contact [s]"), ("head speed [rpm]", "time since contact [s]"),
              ("rotational torque [Nm]", "time since contact [s]"), ("rotational torque [Nm]", "wrap angle [deg]"),
              ("head height [mm]", "time since contact [s]")]
    for ax, (yl, xl) in zip(axs.flat[:5], labels, strict=True):
        ax.set_ylabel(yl)
        ax.set_xlabel(xl)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axs[2, 1].legend(fontsize=8)
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_error_table(rows: list[dict[str, Any]], metrics: Sequence[str], path: str | Path, title: str) -> Path:
    """Per-test before/after errors as a colour table (|error| scaled per metric)."""
    tests = [f"{r['test']} ({r['series']})" for r in rows]
    cols = [f"{m}\n{w}" for m in metrics for w in ("before", "after")]
    vals = np.array([[r[w][m] for m in metrics for w in ("before", "after")] for r in rows], dtype=float)
    scale = np.nanmax(np.abs(vals), axis=0)
    scale[~np.isfinite(scale) | (scale == 0)] = 1.0
    fig, ax = plt.subplots(figsize=(2.0 + 1.3 * len(cols), 1.2 + 0.32 * len(rows)))
    ax.imshow(np.abs(vals) / scale, cmap="Reds", aspect="auto", vmin=0, vmax=1)
    for i in range(vals.shape[0]):
        for j in range(vals.shape[1]):
            ax.text(j, i, f"{vals[i, j]:.3g}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(cols)), cols, fontsize=7)
    ax.set_yticks(range(len(tests)), tests, fontsize=8)
    ax.xaxis.tick_top()
    ax.set_title(title, pad=40)
    return save_figure(fig, path)
