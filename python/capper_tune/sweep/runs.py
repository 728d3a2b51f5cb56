"""Recipes, draws and the run matrix: what each run overrides in the twin's core dict,
the early end, and one batch through the core's ``simulate_overrides``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from capper_tune.errors import InputError
from capper_tune.sweep.spec import _RAD2DEG, RECIPE_COLUMNS, SweepSpec
from capper_tune.sweep.twin import Twin

__all__ = ["OUTCOMES", "RunMatrix", "complete_early", "core_overrides", "draw_overrides", "draws", "early_end_s", "run_chunk", "run_matrix", "vertical_class"]



#: what a batch gives back: outcomes, error messages, steps simulated (see run_chunk)
_Chunk = tuple[np.ndarray, list[str | None], np.ndarray]

_DEG = math.pi / 180.0
_RPM = 2.0 * math.pi / 60.0
#: (column, core summary key, factor): the same conversions as capper_tune.twin.sim
_OUT = (
    ("closure_torque_Nm", "closure_torque_Nm", 1.0),
    ("final_wrap_angle_deg", "final_wrap_angle_rad", _RAD2DEG),
    ("closure_time_ms", "closure_time_s", 1e3),
    ("cycle_time_s", "cycle_time_s", 1.0),
    ("peak_rot_torque_Nm", "peak_rot_torque_Nm", 1.0),
    ("peak_vert_torque_Nm", "peak_vert_torque_Nm", 1.0),
    ("t_stop_s", "t_stop_s", 1.0),
    ("stalled", "stalled", 1.0),
)
OUTCOMES = tuple(c for c, _, _ in _OUT)


def _summary_cols() -> tuple[np.ndarray, np.ndarray, int]:
    from capper_tune import _core

    names = list(_core.SUMMARY_NAMES)
    return (np.array([names.index(k) for _, k, _ in _OUT]), np.array([f for _, _, f in _OUT]),
            names.index("steps"))


_SUMMARY_COLS, _SUMMARY_FACTORS, _SUMMARY_STEPS = _summary_cols()
#: outcomes whose statistics over the draws go into the study and the report
STAT_OUTCOMES = ("closure_torque_Nm", "cycle_time_s", "closure_time_ms", "final_wrap_angle_deg",
                 "angle_past_engagement_deg", "peak_rot_torque_Nm", "peak_vert_torque_Nm")
_PEAK_FALLBACK = 1e3  # a recipe none of whose runs returned


# --------------------------------------------------------------------------------------
# recipes, draws, core runs
# --------------------------------------------------------------------------------------


def recipe_table(spec: SweepSpec, twin: Twin, points: np.ndarray | None = None) -> pd.DataFrame:
    """One row per recipe, the recipe as set on the machine (``RECIPE_COLUMNS``).

    ``points``: (n, n_swept) values of the swept parameters; by default the spec's grid or
    Sobol design.
    """
    sw = spec.swept
    if points is None:
        points = design(spec)
    n = points.shape[0]
    ref = twin.reference_recipe()
    cols = {k: np.full(n, float(v)) for k, v in ref.items()}
    for p in spec.params:
        if not p.swept:
            cols[p.name] = np.full(n, p.low)
    for j, p in enumerate(sw):
        cols[p.name] = points[:, j].astype(np.float64)
    if "head_speed_rpm" in cols:
        cols["gearing_factor"] = cols.pop("head_speed_rpm") * 6.0 / cols["cam_speed_deg_s"]
    cols["head_speed_rpm"] = cols["cam_speed_deg_s"] * cols["gearing_factor"] / 6.0
    return pd.DataFrame({k: cols[k] for k in RECIPE_COLUMNS})


def design(spec: SweepSpec) -> np.ndarray:
    """(n, n_swept) values of the swept parameters for ``grid`` and ``sobol``."""
    sw = spec.swept
    if spec.sampler == "grid":
        levels = [p.scale(np.linspace(0.0, 1.0, k)) for p, k in zip(sw, spec.grid_points(), strict=True)]
        mesh = np.meshgrid(*levels, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)
    if spec.sampler == "sobol":
        from scipy.stats import qmc

        with warnings.catch_warnings():  # n need not be a power of two here
            warnings.simplefilter("ignore")
            u = qmc.Sobol(d=len(sw), scramble=True, seed=spec.seed).random(spec.recipes)
        return np.stack([p.scale(u[:, j]) for j, p in enumerate(sw)], axis=1)
    raise ValueError(f"{spec.sampler} asks optuna for its recipes")


def draws(spec: SweepSpec, twin: Twin) -> pd.DataFrame:
    """The Monte Carlo draws every recipe runs on: ``alpha`` (:meth:`Twin.draw_alpha`: a
    campaign twin's fitted population, else normal around the fitted alpha with sd = scale
    x tester relative spread x fitted alpha; kept > 0) and ``engagement_angle_deg``
    (uniform over ``engagement_deg`` or one thread turn)."""
    rng = np.random.default_rng([spec.seed, 20])
    m = spec.samples
    alpha = twin.draw_alpha(rng, m, spec.alpha_std_scale)
    lo, hi = spec.engagement_deg or (0.0, 360.0 / twin.config.machine.container.thread_starts)
    eng = lo + (hi - lo) * rng.random(m)
    return pd.DataFrame({"alpha": alpha, "engagement_angle_deg": eng})


def model_slowing(spec: SweepSpec, twin: Twin, setting: np.ndarray) -> np.ndarray:
    """The twin's slowing threshold for a machine setting [Nm]."""
    return setting * twin.slowing_scale if spec.slowing_torque == "scaled" else np.asarray(setting, dtype=np.float64)


def core_overrides(recipe: Mapping[str, float], slowing_model_Nm: float, t_end_s: float | None = None) -> dict[str, float]:
    """The core parameters (SI) a recipe sets, computed exactly as :meth:`Config.to_core`
    does from the same recipe fields. ``t_end_s``: the model's fixed end time, if any (else
    one cam revolution)."""
    cam = float(recipe["cam_speed_deg_s"])
    head = cam * float(recipe["gearing_factor"]) / 6.0
    return {
        "cam_speed": cam * _DEG,
        "omega_head": head * _RPM,
        "omega_closure": float(recipe["closure_speed_rpm"]) * _RPM,
        "T_slow": float(slowing_model_Nm),
        "t_rot_start": float(recipe["rotation_start_cam_deg"]) / cam,
        "rot_I_lim": float(recipe["current_limit_rot_A"]),
        "t_end": t_end_s if t_end_s is not None else 360.0 / cam,
    }


def draw_overrides(alpha: float, engagement_deg: float, cap: Any) -> dict[str, float]:
    """The core parameters of one draw, as :meth:`Config.to_core` computes them from
    ``replace(alpha=..., engagement_angle_deg=...)`` (the engagement detector's calibration
    offset of the config applies to the drawn angle too)."""
    off = float(getattr(cap, "engagement_offset_deg", 0.0))
    return {"alpha": float(alpha), "theta_eng": max(float(engagement_deg) + off, 0.0) * _DEG}


def early_end_s(base: Mapping[str, Any]) -> float:
    """The ``end_after_stop_s`` of the sweep's early-ended runs: the core's least value,
    0.03 s + 2 out_dt (the closure-torque plateau, 20-30 ms after the stop, and the stall
    test's last 20 ms are then the rows of a full run)."""
    return 0.03 + 2.0 * float(base["params"].get("out_dt", 1.0e-3))


def run_matrix(recipes: pd.DataFrame, slowing_model_Nm: np.ndarray, dr: pd.DataFrame, cap: Any,
               t_end_s: float | None = None, end_after_stop_s: float = 0.0, vert_i_lim: float = 0.0) -> RunMatrix:
    """The runs of ``recipes`` x the draws ``dr``, recipe-major: per run the values of
    :func:`core_overrides` and :func:`draw_overrides`, computed with the same operations
    on whole columns (so bit for bit the same numbers).

    ``end_after_stop_s`` > 0: every run ends that long after the head settles but the
    first run of each :func:`vertical_class` (``vert_i_lim``: the base's vertical current
    limit), which runs the whole cycle (see :func:`complete_early`).
    """
    m = len(dr)
    cam = recipes["cam_speed_deg_s"].to_numpy(dtype=np.float64)
    head = cam * recipes["gearing_factor"].to_numpy(dtype=np.float64) / 6.0
    per_recipe = {
        "cam_speed": cam * _DEG,
        "omega_head": head * _RPM,
        "omega_closure": recipes["closure_speed_rpm"].to_numpy(dtype=np.float64) * _RPM,
        "T_slow": np.asarray(slowing_model_Nm, dtype=np.float64),
        "t_rot_start": recipes["rotation_start_cam_deg"].to_numpy(dtype=np.float64) / cam,
        "rot_I_lim": recipes["current_limit_rot_A"].to_numpy(dtype=np.float64),
        "t_end": np.full(len(cam), float(t_end_s)) if t_end_s is not None else 360.0 / cam,
    }
    off = float(getattr(cap, "engagement_offset_deg", 0.0))
    per_draw = {
        "alpha": dr["alpha"].to_numpy(dtype=np.float64),
        "theta_eng": np.maximum(dr["engagement_angle_deg"].to_numpy(dtype=np.float64) + off, 0.0) * _DEG,
    }
    cols = {k: np.repeat(v, m) for k, v in per_recipe.items()}
    cols.update({k: np.tile(v, len(cam)) for k, v in per_draw.items()})
    n = len(cam) * m
    if end_after_stop_s > 0.0 and n > 1:
        end = np.full(n, end_after_stop_s)
        _, first = np.unique(vertical_class(cols["cam_speed"], cols["t_end"], cols["rot_I_lim"], vert_i_lim),
                             axis=0, return_index=True)
        end[first] = 0.0
        cols["end_after_stop_s"] = end
    return RunMatrix(tuple(cols), np.stack(list(cols.values()), axis=1))


def vertical_class(cam_speed: np.ndarray, t_end: np.ndarray, rot_i_lim: np.ndarray, vert_i_lim: float) -> np.ndarray:
    """Per run, what its vertical axis depends on among the parameters a sweep sets: the
    cam speed, the end time and the runaway limit of the currents (50 x the larger current
    limit), as the bits of those numbers (n, 3). Runs of one class have the same vertical
    trajectory, bit for bit, whatever their spindle does, when the axes are independent."""
    i_lim = np.maximum(np.asarray(rot_i_lim, dtype=np.float64), vert_i_lim)
    return np.stack([np.asarray(x, dtype=np.float64).view(np.int64) for x in (cam_speed, t_end, i_lim)], axis=1)


def complete_early(ov: RunMatrix, chunk: _Chunk, vert_i_lim: float,
                   rerun: Callable[[RunMatrix], _Chunk]) -> tuple[np.ndarray, list[str | None]]:
    """The outcomes of full runs from a batch of :func:`run_matrix` whose runs may have
    ended early.

    What an early end changes in a run's outcomes is only the peak vertical torque (the
    lift after capping is not simulated; the spindle's outcomes are those of the full
    run, see the core's ``end_after_stop_s``). The core ends a run early only when the
    axes are independent, and then the vertical axis is that of every run of its
    :func:`vertical_class` (it does not see alpha, the engagement angle or the spindle's
    recipe): an early-ended run's full run has the vertical trajectory, and the vertical
    peak, of its class's run to the end of the cycle. Where that run failed, its class's
    early-ended runs run again to the end of the cycle (rare).
    """
    vals, errs, steps = chunk
    if "end_after_stop_s" not in ov.names:
        return vals, errs
    vals = vals.copy()
    errs = list(errs)
    j = OUTCOMES.index("peak_vert_torque_Nm")
    n = len(steps)
    col = {k: ov.values[:, ov.names.index(k)] for k in ("cam_speed", "t_end", "rot_I_lim", "end_after_stop_s")}
    cls = vertical_class(col["cam_speed"], col["t_end"], col["rot_I_lim"], vert_i_lim)
    # each run's class representative: the class's first run to the end of the cycle
    rep: dict[bytes, int] = {}
    for i in np.flatnonzero(col["end_after_stop_s"] == 0.0):
        rep.setdefault(cls[i].tobytes(), int(i))
    full = np.array([rep.get(cls[i].tobytes(), -1) for i in range(n)], dtype=np.int64)
    ok = np.array([e is None for e in errs])
    have = full >= 0
    fi = np.where(have, full, 0)
    with np.errstate(invalid="ignore"):
        early = ok & ~np.isnan(steps) & (col["end_after_stop_s"] > 0.0) & ~(have & (steps >= steps[fi]))
    take = early & have & ok[fi]
    vals[take, j] = vals[fi[take], j]
    redo = np.flatnonzero(early & ~take)
    if len(redo):
        sub = ov[redo]
        sub.values[:, sub.names.index("end_after_stop_s")] = 0.0
        rv, re, _ = rerun(sub)
        vals[redo] = rv
        for i, e in zip(redo, re, strict=True):
            errs[i] = e
    return vals, errs


@dataclass(frozen=True, eq=False)
class RunMatrix:
    """Per-run overrides of core parameters: ``values[i, j]`` is parameter ``names[j]``
    (SI, core names) of run i; the other parameters are those of the base run dict."""

    names: tuple[str, ...]
    values: np.ndarray

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.values, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != len(self.names):
            raise ValueError(f"values of shape {v.shape} for {len(self.names)} names")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "values", v)

    def __len__(self) -> int:
        return self.values.shape[0]

    def __getitem__(self, rows: slice | np.ndarray) -> RunMatrix:
        return RunMatrix(self.names, self.values[rows])

    @classmethod
    def from_dicts(cls, overrides: Sequence[Mapping[str, float]]) -> RunMatrix:
        """From one dict per run, all with the same keys."""
        names = tuple(overrides[0]) if len(overrides) else ()
        if any(set(o) != set(names) for o in overrides):
            raise ValueError("every override dict needs the same keys")
        return cls(names, np.array([[float(o[k]) for k in names] for o in overrides], dtype=np.float64).reshape(len(overrides), len(names)))

    def dicts(self) -> list[dict[str, float]]:
        """One dict per run."""
        return [dict(zip(self.names, map(float, row), strict=True)) for row in self.values]


def run_chunk(base: Mapping[str, Any], overrides: RunMatrix | Sequence[Mapping[str, float]], fidelity: str,
              threads: int | None) -> tuple[np.ndarray, list[str | None], np.ndarray]:
    """Run ``base`` with each override of core parameters, without traces.

    The one function local batches and Dask tasks both execute: one call of the core's
    ``simulate_overrides`` (no run dict per run; the GIL is released while it runs).
    ``overrides`` is a :class:`RunMatrix` (or one dict per run, with the same keys).
    Returns an (n, len(OUTCOMES)) float64 array in the units of ``OUTCOMES`` (NaN for a
    run that raised), the error message of each run (None if it ran), and the steps each
    run simulated (NaN where it raised; fewer than a full run's when it ended early, see
    ``end_after_stop_s``).
    """
    from capper_tune import _core

    ov = overrides if isinstance(overrides, RunMatrix) else RunMatrix.from_dicts(overrides)
    summ, exc = _core.simulate_overrides(dict(base), list(ov.names), ov.values, fidelity, threads)
    vals = summ[:, _SUMMARY_COLS] * _SUMMARY_FACTORS
    errs = [None if e is None else f"{type(e).__name__}: {e}" for e in exc]
    return vals, errs, summ[:, _SUMMARY_STEPS]


def _check_recipes(spec: SweepSpec, recipes: pd.DataFrame) -> None:
    bad = recipes["closure_speed_rpm"] > recipes["head_speed_rpm"]
    if bad.any():
        i = int(np.argmax(bad.to_numpy()))
        raise InputError(f"closure speed {recipes['closure_speed_rpm'].iloc[i]:.4g} rpm above the head speed "
                         f"{recipes['head_speed_rpm'].iloc[i]:.4g} rpm in recipe {i}: keep the closure-speed range "
                         "below the head-speed range", path=spec.source or None, key="params.closure_speed_rpm")
