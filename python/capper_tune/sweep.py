"""Sweeping capping recipes on the fitted twin: ``capper-tune sweep``.

A sweep spec (TOML, :class:`SweepSpec`) names ranges of recipe parameters, a sampler, a
number of recipes and of Monte Carlo draws per recipe, objectives and a seed.

- **The twin.** The reference test's config with the parameters of the stored ``fit``
  study (``fit-test-N``, run if absent) and the accepted effects of a ``diagnose`` report
  when there is one (:func:`fitted_twin`).
- **Recipes.** ``grid`` and ``sobol`` (scrambled, scipy.stats.qmc) lay the recipes out in
  advance; ``tpe``, ``nsga2`` and ``random`` ask optuna for them one batch at a time.
- **Draws.** Each recipe runs on the same ``samples`` draws of the sample spread (common
  random numbers, so recipes differ by their settings, not by their luck): alpha ~ normal
  around the fitted alpha with the tester's relative spread, the thread-engagement angle
  uniform over one thread turn.
- **Runs.** Batches of about ``batch_runs`` runs go through the core's
  ``simulate_overrides`` without traces, on all local cores or, with ``--scheduler``, as
  tasks of a Dask cluster: the twin's one ``to_core()`` dict and a matrix of the few recipe
  and draw parameters each run overrides (:func:`run_matrix`, the numbers of
  :func:`core_overrides` and :func:`draw_overrides`, which is what ``Config.replace(...)
  .to_core()`` gives), no run dict per run.
- **Early end.** The core ends runs :func:`early_end_s` after the head has settled for
  good (``end_after_stop_s``) instead of simulating the lift after capping; one run per
  batch and :func:`vertical_class` runs the whole cycle and gives the others the peak
  vertical torque, which does not depend on the spindle (:func:`complete_early`). The
  draws of a recipe run their common steps up to contact once (the core's
  ``simulate_overrides`` groups them). Every outcome is bit for bit that of full runs
  (``run_sweep(..., early_end=False)`` runs them all to the end).
- **Checkpoints.** Every finished batch is written as a parquet part in
  ``<out>.parts/<key>/``, ``key`` a hash of the effective spec and the twin. A re-run with
  the same key skips the finished parts; the final parquet is assembled from them.
- **Outputs.** The parquet (one row per run), an optuna study with one trial per recipe
  (multi-objective, all minimised, the outcome statistics over the draws as user attrs, the
  torque window as a constraint), a JSON report (robust best recipes, the Pareto front of
  cycle time against torque error, with the angle spread) and plots.

Objectives (per recipe, over its draws; a run that errors or never stops is a failure):

- ``torque_error_Nm``: mean distance of the closure torque outside the target window
  (0 inside; a failure counts as the distance from 0 Nm, i.e. the window's low end);
- ``cycle_time_s``: mean capping-phase time, rotation start to stop (a failure costs one cam
  revolution);
- ``angle_spread_deg``: standard deviation of the final angle past thread engagement (the
  draw's engagement angle subtracted: a uniform engagement over a turn would otherwise make
  every recipe's spread the same 104 deg); 360 if fewer than two draws stop;
- ``peak_rot_torque_Nm``, ``peak_vert_torque_Nm``: the largest peak over the draws.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import hashlib
import json
import math
import os
import time
import tomllib
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from capper_tune.config import FIDELITIES, Config, characteristic_for_lab, config_for_test
from capper_tune.errors import InputError
from capper_tune.lab import Lab, load_lab
from capper_tune.paths import check_output, check_study_name, storage_url
from capper_tune.studies import make_storage, open_study, tag_trial

__all__ = [
    "DEFAULT_SPEC",
    "OBJECTIVES",
    "OUTCOMES",
    "SAMPLERS",
    "SWEEP_PARAMS",
    "ParamRange",
    "RunMatrix",
    "SweepResult",
    "SweepSpec",
    "Twin",
    "complete_early",
    "core_overrides",
    "draw_overrides",
    "draws",
    "early_end_s",
    "fitted_twin",
    "load_spec",
    "pareto_mask",
    "recipe_stats",
    "run_chunk",
    "run_matrix",
    "run_sweep",
    "sweep_command",
    "sweep_report",
    "sweep_plots",
    "vertical_class",
]

DEFAULT_SPEC = Path(__file__).parent / "data" / "sweep_default.toml"
SAMPLERS = ("grid", "sobol", "tpe", "nsga2", "random")
#: recipe parameter -> (unit, must be > 0)
SWEEP_PARAMS: dict[str, tuple[str, bool]] = {
    "cam_speed_deg_s": ("deg/s", True),
    "gearing_factor": ("-", True),
    "head_speed_rpm": ("rpm", True),
    "closure_speed_rpm": ("rpm", False),
    "slowing_torque_Nm": ("Nm", True),
    "current_limit_rot_A": ("A", True),
    "rotation_start_cam_deg": ("deg", False),
}
#: the recipe columns of every run (head speed is cam x gearing / 6)
RECIPE_COLUMNS = ("cam_speed_deg_s", "gearing_factor", "head_speed_rpm", "closure_speed_rpm",
                  "slowing_torque_Nm", "current_limit_rot_A", "rotation_start_cam_deg")
OBJECTIVES = {
    "torque_error_Nm": "mean distance of the closure torque outside the target window",
    "cycle_time_s": "mean capping-phase time, rotation start to stop",
    "angle_spread_deg": "std of the final angle past thread engagement",
    "peak_rot_torque_Nm": "largest rotational motor torque over the draws",
    "peak_vert_torque_Nm": "largest vertical motor torque over the draws",
}
_RAD2DEG = 180.0 / math.pi
_DEG = math.pi / 180.0
_RPM = 2.0 * math.pi / 60.0
#: (column, core summary key, factor): the same conversions as capper_tune.sim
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
# the spec
# --------------------------------------------------------------------------------------


def _num(v: Any, key: str, path: Path | None, *, integer: bool = False) -> Any:
    if isinstance(v, bool) or not isinstance(v, int if integer else int | float):
        raise InputError(f"expected {'an integer' if integer else 'a number'}, got {v!r}", path=path, key=key)
    if not integer and not math.isfinite(v):
        raise InputError(f"must be finite, got {v!r}", path=path, key=key)
    return int(v) if integer else float(v)


@dataclass(frozen=True)
class ParamRange:
    """One recipe parameter of the sweep: a range ``[low, high]`` (``low == high``: fixed).

    ``log`` samples on a log scale; ``points`` is the number of grid levels (grid only).
    """

    name: str
    low: float
    high: float
    log: bool = False
    points: int | None = None

    def __post_init__(self) -> None:
        key = f"params.{self.name}"
        if self.name not in SWEEP_PARAMS:
            near = difflib.get_close_matches(self.name, SWEEP_PARAMS, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else f"; known: {', '.join(SWEEP_PARAMS)}"
            raise InputError(f"unknown recipe parameter{hint}", key=key)
        for k in ("low", "high"):
            _num(getattr(self, k), f"{key}.{k}", None)
        positive = SWEEP_PARAMS[self.name][1]
        if self.low < 0 or (positive and self.low <= 0):
            raise InputError(f"must be {'> 0' if positive else '>= 0'}, got {self.low!r}", key=f"{key}.low")
        if self.high < self.low:
            raise InputError(f"high ({self.high!r}) is below low ({self.low!r})", key=f"{key}.high")
        if not isinstance(self.log, bool):
            raise InputError(f"expected true or false, got {self.log!r}", key=f"{key}.log")
        if self.log and self.low <= 0:
            raise InputError("a log scale needs low > 0", key=f"{key}.log")
        if self.name == "rotation_start_cam_deg" and self.high >= 360.0:
            raise InputError("must be below 360 deg", key=f"{key}.high")
        if self.points is not None:
            _num(self.points, f"{key}.points", None, integer=True)
            if self.points < 1 or (self.points < 2 and self.swept):
                raise InputError(f"must be >= {2 if self.swept else 1}, got {self.points!r}", key=f"{key}.points")

    @property
    def swept(self) -> bool:
        return self.high > self.low

    def scale(self, u: np.ndarray) -> np.ndarray:
        """Map unit-cube coordinates u in [0, 1] to the range."""
        if self.log:
            lo, hi = math.log(self.low), math.log(self.high)
            x = np.exp(lo + u * (hi - lo))
        else:
            x = self.low + u * (self.high - self.low)
        return np.clip(x, self.low, self.high)

    def distribution(self) -> optuna.distributions.FloatDistribution:
        return optuna.distributions.FloatDistribution(self.low, self.high, log=self.log)


@dataclass(frozen=True)
class SweepSpec:
    """A recipe sweep; validates itself and names the offending key (see the default spec,
    ``capper_tune/data/sweep_default.toml``, for the TOML layout)."""

    name: str = "default"
    params: tuple[ParamRange, ...] = ()
    test: int = 6
    diagnose_report: str | None = None
    slowing_torque: str = "scaled"
    fidelity: str = "averaged"
    sampler: str = "sobol"
    recipes: int = 128
    samples: int = 16
    seed: int = 0
    batch_runs: int = 1024
    alpha_std_scale: float = 1.0
    engagement_deg: tuple[float, float] | None = None
    torque_window_Nm: tuple[float, float] = (1.7, 2.0)
    objectives: tuple[str, ...] = ("torque_error_Nm", "cycle_time_s", "angle_spread_deg")
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        try:
            check_study_name(self.name)
        except InputError:
            raise InputError("must be 1-100 of [A-Za-z0-9_.-], starting with a letter or digit", key="name") from None
        for k, key in (("test", "twin.test"), ("recipes", "sampling.recipes"), ("samples", "sampling.samples"),
                       ("seed", "sampling.seed"), ("batch_runs", "sampling.batch_runs")):
            v = _num(getattr(self, k), key, None, integer=True)
            if v < (0 if k == "seed" else 1):
                raise InputError(f"must be >= {0 if k == 'seed' else 1}, got {v!r}", key=key)
        if self.sampler not in SAMPLERS:
            raise InputError(f"must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}", key="sampling.sampler")
        if self.fidelity not in FIDELITIES:
            raise InputError(f"must be one of {', '.join(FIDELITIES)}, got {self.fidelity!r}", key="twin.fidelity")
        if self.slowing_torque not in ("scaled", "model"):
            raise InputError(f"must be 'scaled' or 'model', got {self.slowing_torque!r}", key="twin.slowing_torque")
        if self.diagnose_report is not None and not isinstance(self.diagnose_report, str):
            raise InputError("expected a path string", key="twin.diagnose_report")
        names = [p.name for p in self.params]
        for n in names:
            if names.count(n) > 1:
                raise InputError("given twice", key=f"params.{n}")
        if "head_speed_rpm" in names and "gearing_factor" in names:
            raise InputError("give head_speed_rpm or gearing_factor, not both (gearing follows the head speed)", key="params.head_speed_rpm")
        if not any(p.swept for p in self.params):
            raise InputError("no parameter has a range (low < high)", key="params")
        if self.sampler != "grid" and any(p.points is not None for p in self.params):
            p = next(p for p in self.params if p.points is not None)
            raise InputError("points is for the grid sampler only", key=f"params.{p.name}.points")
        _num(self.alpha_std_scale, "spread.alpha_std_scale", None)
        if self.alpha_std_scale < 0:
            raise InputError(f"must be >= 0, got {self.alpha_std_scale!r}", key="spread.alpha_std_scale")
        if self.engagement_deg is not None:
            lo, hi = _pair(self.engagement_deg, "spread.engagement_deg")
            if lo < 0 or hi < lo:
                raise InputError(f"expected 0 <= low <= high, got [{lo}, {hi}]", key="spread.engagement_deg")
            object.__setattr__(self, "engagement_deg", (lo, hi))
        lo, hi = _pair(self.torque_window_Nm, "objectives.torque_window_Nm")
        if not 0 < lo < hi:
            raise InputError(f"expected 0 < low < high, got [{lo}, {hi}]", key="objectives.torque_window_Nm")
        object.__setattr__(self, "torque_window_Nm", (lo, hi))
        obj = tuple(self.objectives)
        if not obj:
            raise InputError("needs at least one objective", key="objectives.minimize")
        for o in obj:
            if o not in OBJECTIVES:
                raise InputError(f"unknown objective {o!r}; known: {', '.join(OBJECTIVES)}", key="objectives.minimize")
            if obj.count(o) > 1:
                raise InputError(f"objective {o!r} given twice", key="objectives.minimize")
        object.__setattr__(self, "objectives", obj)
        object.__setattr__(self, "params", tuple(self.params))
        if self.sampler == "grid":
            self.grid_points()  # raises if the grid cannot be laid out

    # -- derived -------------------------------------------------------------------

    @property
    def swept(self) -> tuple[ParamRange, ...]:
        return tuple(p for p in self.params if p.swept)

    def grid_points(self) -> list[int]:
        """Levels per swept parameter: given ``points``, else as equal as possible with a
        product of at most ``recipes``."""
        sw = self.swept
        free = [i for i, p in enumerate(sw) if p.points is None]
        pts = [p.points or 0 for p in sw]
        fixed_prod = math.prod(p.points for p in sw if p.points is not None)
        if free:
            budget = self.recipes // max(fixed_prod, 1)
            k = int(math.floor(budget ** (1.0 / len(free)) + 1e-9))
            if k < 2:
                raise InputError(f"a grid over {len(free)} parameter(s) without 'points' needs at least "
                                 f"{2 ** len(free) * fixed_prod} recipes, got {self.recipes}", key="sampling.recipes")
            for i in free:
                pts[i] = k
            for i in free:  # spend what is left of the budget, one level at a time
                if math.prod(pts) // pts[i] * (pts[i] + 1) <= self.recipes:
                    pts[i] += 1
        return pts

    @property
    def n_recipes(self) -> int:
        return math.prod(self.grid_points()) if self.sampler == "grid" else self.recipes

    @property
    def recipes_per_batch(self) -> int:
        return max(1, self.batch_runs // self.samples)

    def with_overrides(self, **changes: Any) -> SweepSpec:
        """A copy with the given fields replaced (None values are ignored)."""
        ch = {k: v for k, v in changes.items() if v is not None}
        return dataclasses.replace(self, **ch) if ch else self

    def as_dict(self) -> dict[str, Any]:
        """Canonical, JSON-ready form (the report, and the checkpoint key)."""
        return {
            "name": self.name,
            "twin": {"test": self.test, "diagnose_report": self.diagnose_report, "slowing_torque": self.slowing_torque, "fidelity": self.fidelity},
            "sampling": {"sampler": self.sampler, "recipes": self.n_recipes, "samples": self.samples, "seed": self.seed, "batch_runs": self.batch_runs},
            "params": {p.name: {"low": p.low, "high": p.high, "log": p.log, **({"points": p.points} if p.points else {})} for p in self.params},
            "spread": {"alpha_std_scale": self.alpha_std_scale, "engagement_deg": list(self.engagement_deg) if self.engagement_deg else None},
            "objectives": {"torque_window_Nm": list(self.torque_window_Nm), "minimize": list(self.objectives)},
        }


def _pair(v: Any, key: str) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise InputError(f"expected [low, high], got {v!r}", key=key)
    return _num(v[0], key, None), _num(v[1], key, None)


_TABLES: dict[str, dict[str, str]] = {
    "twin": {"test": "test", "diagnose_report": "diagnose_report", "slowing_torque": "slowing_torque", "fidelity": "fidelity"},
    "sampling": {"sampler": "sampler", "recipes": "recipes", "samples": "samples", "seed": "seed", "batch_runs": "batch_runs"},
    "spread": {"alpha_std_scale": "alpha_std_scale", "engagement_deg": "engagement_deg"},
    "objectives": {"torque_window_Nm": "torque_window_Nm", "minimize": "objectives"},
}


def spec_from_mapping(doc: Mapping[str, Any], path: Path | None = None) -> SweepSpec:
    """Build a :class:`SweepSpec` from a parsed TOML document; errors name the key."""
    kw: dict[str, Any] = {}
    try:
        for k, v in doc.items():
            if k == "name":
                if not isinstance(v, str):
                    raise InputError(f"expected a string, got {v!r}", key="name")
                kw["name"] = v
            elif k == "params":
                if not isinstance(v, Mapping):
                    raise InputError("expected a table", key="params")
                kw["params"] = tuple(_param(n, p) for n, p in v.items())
            elif k in _TABLES:
                if not isinstance(v, Mapping):
                    raise InputError("expected a table", key=k)
                for kk, vv in v.items():
                    if kk not in _TABLES[k]:
                        near = difflib.get_close_matches(kk, _TABLES[k], n=1)
                        raise InputError("unknown key" + (f" (did you mean {near[0]!r}?)" if near else ""), key=f"{k}.{kk}")
                    if kk == "minimize" and not (isinstance(vv, list) and all(isinstance(x, str) for x in vv)):
                        raise InputError("expected a list of objective names", key="objectives.minimize")
                    kw[_TABLES[k][kk]] = tuple(vv) if kk in ("minimize",) else vv
            else:
                near = difflib.get_close_matches(k, ["name", "params", *_TABLES], n=1)
                raise InputError("unknown key" + (f" (did you mean {near[0]!r}?)" if near else ""), key=k)
        if "params" not in kw:
            raise InputError("the spec needs a [params] table of recipe ranges", key="params")
        return SweepSpec(**kw, source=str(path) if path else "")
    except InputError as e:
        raise e.with_context(path=path) from None


def _param(name: str, v: Any) -> ParamRange:
    key = f"params.{name}"
    if isinstance(v, int | float) and not isinstance(v, bool):
        return ParamRange(name, float(v), float(v))
    if not isinstance(v, Mapping):
        raise InputError("expected a number or a table {low, high}", key=key)
    for k in v:
        if k not in ("low", "high", "log", "points"):
            raise InputError("unknown key; expected low, high, log, points", key=f"{key}.{k}")
    for k in ("low", "high"):
        if k not in v:
            raise InputError("missing", key=f"{key}.{k}")
    return ParamRange(name, _num(v["low"], f"{key}.low", None), _num(v["high"], f"{key}.high", None),
                      log=v.get("log", False), points=v.get("points"))


def load_spec(path: str | Path | None = None) -> SweepSpec:
    """Read a sweep spec TOML (the bundled default when ``path`` is None)."""
    p = Path(path) if path is not None else DEFAULT_SPEC
    try:
        doc = tomllib.loads(p.read_bytes().decode("utf-8"))
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path=p, key="--spec") from None
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path=p) from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"TOML syntax error: {e}", path=p) from None
    return spec_from_mapping(doc, p)


# --------------------------------------------------------------------------------------
# the twin
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Twin:
    """The fitted twin a sweep runs on.

    Attributes
    ----------
    config : the reference test's config with the fitted parameters and accepted effects
    test : the reference test
    base : the fitted base parameters applied (``slowing_torque_Nm``, ``alpha``)
    effects : the accepted effects (empty for the base fit only)
    source : where the parameters came from, for the report
    alpha_std_rel : the tester's alpha spread relative to its mean [-]
    set_slowing_torque_Nm : the reference test's slowing torque as set on the machine [Nm]
    """

    config: Config
    test: int
    base: dict[str, float]
    effects: dict[str, Any]
    source: str
    alpha_std_rel: float
    set_slowing_torque_Nm: float

    @property
    def alpha(self) -> float:
        return self.config.cap.alpha

    @property
    def slowing_scale(self) -> float:
        """The twin's slowing threshold per Nm set on the machine (fitted / set)."""
        return self.config.recipe.slowing_torque_Nm / self.set_slowing_torque_Nm

    def reference_recipe(self) -> dict[str, float]:
        """The reference test's recipe as set on the machine."""
        r = self.config.recipe
        return {"cam_speed_deg_s": r.cam_speed_deg_s, "gearing_factor": r.gearing_factor,
                "closure_speed_rpm": r.closure_speed_rpm, "slowing_torque_Nm": self.set_slowing_torque_Nm,
                "current_limit_rot_A": r.current_limit_rot_A, "rotation_start_cam_deg": r.rotation_start_cam_deg}

    def describe(self) -> dict[str, Any]:
        return {"test": self.test, "source": self.source, "base": self.base, "effects": self.effects,
                "alpha": self.alpha, "alpha_std_rel": self.alpha_std_rel,
                "slowing_torque_set_Nm": self.set_slowing_torque_Nm,
                "slowing_torque_model_Nm": self.config.recipe.slowing_torque_Nm}


def make_twin(lab: Lab, test: int, base: Mapping[str, float], effects: Mapping[str, Any] | None = None,
              *, reference: Config | None = None, source: str = "given") -> Twin:
    """A twin from explicit parameters (``reference`` defaults to the nominal test config)."""
    ref = reference if reference is not None else config_for_test(lab, test)
    changes: dict[str, Any] = dict(base)
    if effects:
        changes["effects"] = dict(effects)
    cfg = ref.replace(**changes)
    ch = characteristic_for_lab(lab)  # its alphas are normalised to a mean of 1
    return Twin(cfg, test, {k: float(v) for k, v in base.items()}, dict(cfg.effects), source,
                float(ch.alpha_std), float(lab.plan.row(test).slowing_torque_Nm))


def _diagnose_model(path: Path, test: int) -> tuple[dict[str, float], dict[str, Any]]:
    try:
        rep = json.loads(path.read_text())
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path=path, key="twin.diagnose_report") from None
    except json.JSONDecodeError as e:
        raise InputError(f"not JSON: {e}", path=path, key="twin.diagnose_report") from None
    fm = rep.get("final_model") if isinstance(rep, dict) else None
    if not isinstance(fm, dict) or not isinstance(fm.get("base"), dict):
        raise InputError("no 'final_model' = {base, effects} in the report", path=path, key="final_model")
    if rep.get("reference_test", test) != test:
        raise InputError(f"the report is for test {rep.get('reference_test')}, the spec's twin is test {test}", path=path, key="reference_test")
    base = {k: float(v) for k, v in fm["base"].items()}
    return base, dict(fm.get("effects") or {})


def fitted_twin(lab: Lab, test: int, *, storage: str | None = None, diagnose_report: str | Path | None = None,
                spec_dir: Path | None = None, progress: bool = True, log: Callable[[str], None] = print) -> Twin:
    """The fitted twin: the stored ``fit-test-N`` study (run with the default budget if it is
    absent; a stored one is reused as it is, with no new trials) plus the accepted effects
    of a diagnose report.

    ``diagnose_report``: None looks for ``out/diagnose-test-N/report.json`` (relative to the
    working directory) and uses it if present; ``""`` means the base fit only; any other
    path (relative to ``spec_dir``) must exist.
    """
    from capper_tune.fit import DEFAULT_TRIALS, run_fit

    name = f"fit-test-{test}"
    st = make_storage(storage)
    n_done = 0
    if name in optuna.get_all_study_names(st):
        tr = optuna.load_study(study_name=name, storage=st).get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        n_done = len(tr)
    if n_done == 0:
        log(f"no stored fit study '{name}': running it ({DEFAULT_TRIALS} trials)")
    fr = run_fit(lab, test, trials=n_done or DEFAULT_TRIALS, storage=storage, progress=progress)
    base = dict(fr.fitted)
    effects: dict[str, Any] = {}
    source = f"study {name} ({n_done or DEFAULT_TRIALS} trials)"
    report: Path | None
    if diagnose_report is None:
        cand = Path(f"out/diagnose-test-{test}/report.json")
        report = cand if cand.is_file() else None
        if report is None:
            source += f"; base fit only (no diagnose report at {cand})"
    elif diagnose_report == "":
        report = None
        source += "; base fit only (diagnose report disabled in the spec)"
    else:
        report = Path(diagnose_report)
        if not report.is_absolute() and spec_dir is not None:
            report = spec_dir / report
        if not report.is_file():
            raise InputError("no such diagnose report", path=report, key="twin.diagnose_report")
    if report is not None:
        b, effects = _diagnose_model(report, test)
        base.update(b)
        names = ", ".join(effects) or "none accepted"
        source += f" + diagnose report {report} (effects: {names})"
    return make_twin(lab, test, base, effects, reference=fr.reference.config, source=source)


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
    """The Monte Carlo draws every recipe runs on: ``alpha`` (normal around the fitted
    alpha, sd = scale x tester relative spread x fitted alpha, kept > 0) and
    ``engagement_angle_deg`` (uniform over ``engagement_deg`` or one thread turn)."""
    rng = np.random.default_rng([spec.seed, 20])
    m = spec.samples
    sd = spec.alpha_std_scale * twin.alpha_std_rel * twin.alpha
    alpha = np.maximum(twin.alpha + sd * rng.standard_normal(m), 1e-3 * twin.alpha)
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


# --------------------------------------------------------------------------------------
# executing batches: local cores or a Dask cluster
# --------------------------------------------------------------------------------------


#: what a batch gives back: outcomes, error messages, steps simulated (see run_chunk)
_Chunk = tuple[np.ndarray, list[str | None], np.ndarray]


class _LocalRunner:
    def __init__(self, base: dict[str, Any], fidelity: str, threads: int | None):
        self.base, self.fidelity, self.threads = base, fidelity, threads
        self.where = f"local, {threads or os.cpu_count()} core thread(s)"

    def map(self, items: Iterable[tuple[int, RunMatrix]], window: int = 1) -> Iterator[tuple[int, _Chunk]]:
        for key, ov in items:
            yield key, run_chunk(self.base, ov, self.fidelity, self.threads)

    def close(self) -> None:
        pass


class _DaskRunner:
    """Batches split into one task per worker thread; tasks carry only the override
    matrices, the twin's base run dict is scattered to every worker once."""

    def __init__(self, address: str, base: dict[str, Any], fidelity: str, threads: int | None):
        from dask.distributed import Client

        try:
            self.client = Client(address, timeout="20s")
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError(f"cannot reach the Dask scheduler: {e}", key="--scheduler") from None
        try:
            self.client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            self.client.close()
            raise InputError("the Dask scheduler has no workers", key="--scheduler") from None
        self.nthreads = max(sum(self.client.nthreads().values()), 1)
        self.base = self.client.scatter([base], broadcast=True)[0]
        self.fidelity = fidelity
        # each worker thread runs one task at a time, so a task uses one core by default
        self.threads = threads or 1
        self.where = f"Dask {address}, {len(self.client.nthreads())} worker(s), {self.nthreads} thread(s)"
        self._inflight: deque[tuple[int, list[Any]]] = deque()

    def _submit(self, ov: RunMatrix) -> list[Any]:
        k = min(self.nthreads, len(ov))
        bounds = np.linspace(0, len(ov), k + 1).round().astype(int)
        return [self.client.submit(run_chunk, self.base, ov[a:b], self.fidelity, self.threads, pure=False)
                for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]

    def _gather(self, futs: list[Any]) -> _Chunk:
        parts = self.client.gather(futs)
        return np.concatenate([p[0] for p in parts]), [e for p in parts for e in p[1]], np.concatenate([p[2] for p in parts])

    def map(self, items: Iterable[tuple[int, RunMatrix]], window: int = 1) -> Iterator[tuple[int, _Chunk]]:
        inflight = self._inflight
        for key, ov in items:
            inflight.append((key, self._submit(ov)))
            if len(inflight) >= window:
                k, futs = inflight.popleft()
                yield k, self._gather(futs)
        while inflight:
            k, futs = inflight.popleft()
            yield k, self._gather(futs)

    def close(self) -> None:
        for _, futs in self._inflight:
            self.client.cancel(futs)
        self._inflight.clear()
        self.client.close()


# --------------------------------------------------------------------------------------
# statistics, study trials
# --------------------------------------------------------------------------------------


def _batch_frame(recipes: pd.DataFrame, rows: np.ndarray, dr: pd.DataFrame, slowing_model: np.ndarray,
                 vals: np.ndarray, errs: list[str | None], window: tuple[float, float],
                 trials: Sequence[int] | None = None) -> pd.DataFrame:
    """The parquet rows of a batch: recipes ``rows`` x every draw, recipe-major."""
    m = len(dr)
    rr = np.repeat(rows, m)
    d: dict[str, Any] = {"recipe": rr.astype(np.int64), "sample": np.tile(np.arange(m, dtype=np.int64), len(rows))}
    if trials is not None:
        d["trial"] = np.repeat(np.asarray(trials, dtype=np.int64), m)
    pos = recipes.index.get_indexer(rows)
    for c in RECIPE_COLUMNS:
        d[c] = np.repeat(recipes[c].to_numpy()[pos], m)
    d["slowing_torque_model_Nm"] = np.repeat(slowing_model[pos], m)
    d["alpha"] = np.tile(dr["alpha"].to_numpy(), len(rows))
    d["engagement_angle_deg"] = np.tile(dr["engagement_angle_deg"].to_numpy(), len(rows))
    for j, c in enumerate(OUTCOMES):
        d[c] = vals[:, j]
    stalled = vals[:, OUTCOMES.index("stalled")] > 0.5
    d["stalled"] = stalled
    d["angle_past_engagement_deg"] = d["final_wrap_angle_deg"] - d["engagement_angle_deg"]
    tq = d["closure_torque_Nm"]
    with np.errstate(invalid="ignore"):
        d["in_window"] = stalled & (tq >= window[0]) & (tq <= window[1])
    d["error"] = pd.array(errs, dtype="string")
    return pd.DataFrame(d)


def recipe_stats(frame: pd.DataFrame, spec: SweepSpec) -> pd.DataFrame:
    """One row per recipe: its settings, the statistics of the outcomes over its draws
    (``<outcome>_mean/_std/_min/_max``), ``in_window_fraction``, ``failed_runs`` and the
    objective values (``obj_<name>``, finite; see the module docstring for the penalties).
    """
    lo, hi = spec.torque_window_Nm
    f = frame.sort_values(["recipe", "sample"], kind="stable")
    g = f.groupby("recipe", sort=True)
    first = g.first()
    out = pd.DataFrame(index=first.index)
    for c in (*RECIPE_COLUMNS, "slowing_torque_model_Nm"):
        out[c] = first[c]
    if "trial" in f:
        out["trial"] = first["trial"]
    ok = f["stalled"].to_numpy() & f["error"].isna().to_numpy()
    fv = f.assign(_ok=ok)
    for c in STAT_OUTCOMES:
        # peaks: every run that returned; event outcomes: the runs that stopped
        x = fv[c].where(fv["error"].isna() if c.startswith("peak_") else fv["_ok"])
        gx = x.groupby(f["recipe"])
        out[f"{c}_mean"] = gx.mean()
        out[f"{c}_std"] = gx.std(ddof=0)
        out[f"{c}_min"] = gx.min()
        out[f"{c}_max"] = gx.max()
    out["in_window_fraction"] = g["in_window"].mean()
    out["failed_runs"] = pd.Series(~ok, index=f.index).groupby(f["recipe"]).sum().astype(np.int64)
    tq = fv["closure_torque_Nm"].to_numpy()
    with np.errstate(invalid="ignore"):
        err = np.where(ok, np.maximum(np.maximum(lo - tq, tq - hi), 0.0), lo)
    cyc = np.where(ok, fv["cycle_time_s"].to_numpy(), 360.0 / fv["cam_speed_deg_s"].to_numpy())
    out["obj_torque_error_Nm"] = pd.Series(err, index=f.index).groupby(f["recipe"]).mean()
    out["obj_cycle_time_s"] = pd.Series(cyc, index=f.index).groupby(f["recipe"]).mean()
    n_ok = fv.groupby("recipe")["_ok"].sum()
    spread = out["angle_past_engagement_deg_std"].where(n_ok >= 2, 360.0)
    out["obj_angle_spread_deg"] = spread if spec.samples > 1 else 0.0
    for c in ("peak_rot_torque_Nm", "peak_vert_torque_Nm"):
        out[f"obj_{c}"] = out[f"{c}_max"].fillna(_PEAK_FALLBACK)
    out["violation"] = 1.0 - out["in_window_fraction"]
    return out.reset_index()


def _num_attr(x: Any) -> Any:
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer | np.bool_):
        return x.item()
    return x


def _trial_attrs(row: Mapping[str, Any], key: str) -> dict[str, Any]:
    """User attrs of a recipe's trial: the outcome statistics over the draws, its full
    recipe, the robustness counts, and its place in the sweep."""
    attrs: dict[str, Any] = {
        c: {s: _num_attr(row[f"{c}_{s}"]) for s in ("mean", "std", "min", "max")} for c in STAT_OUTCOMES
    }
    attrs["in_window_fraction"] = _num_attr(row["in_window_fraction"])
    attrs["failed_runs"] = int(row["failed_runs"])
    attrs["recipe_settings"] = {c: _num_attr(row[c]) for c in (*RECIPE_COLUMNS, "slowing_torque_model_Nm")}
    attrs["sweep"] = {"key": key, "recipe": int(row["recipe"])}
    return attrs


def _constraint_attr(row: Mapping[str, Any]) -> dict[str, Any]:
    """The torque-window constraint (feasible <= 0: every draw stopped inside the window),
    stored where optuna's constrained samplers store it and optuna-dashboard reads it."""
    return {"constraints": (float(row["violation"]),)}


def _values(row: Mapping[str, Any], spec: SweepSpec) -> list[float]:
    return [float(row[f"obj_{o}"]) for o in spec.objectives]


def _study_recipes(study: optuna.Study, key: str) -> dict[int, int]:
    """recipe index -> trial number of this sweep's complete trials."""
    out = {}
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)):
        sw = t.user_attrs.get("sweep")
        if isinstance(sw, dict) and sw.get("key") == key:
            out[int(sw["recipe"])] = t.number
    return out


def _add_trials(study: optuna.Study, spec: SweepSpec, key: str, part: pd.DataFrame, have: dict[int, int]) -> int:
    """Trials for the recipes of a part that the study does not hold yet."""
    st = recipe_stats(part, spec)
    st = st[~st["recipe"].isin(list(have))]
    if st.empty:
        return 0
    dists: dict[str, optuna.distributions.BaseDistribution] = {p.name: p.distribution() for p in spec.swept}
    trials = []
    for row in st.to_dict("records"):
        params = {p.name: float(np.clip(row[p.name], p.low, p.high)) for p in spec.swept}
        trials.append(optuna.trial.create_trial(params=params, distributions=dists, values=_values(row, spec),
                                                user_attrs=_trial_attrs(row, key), system_attrs=_constraint_attr(row)))
    numbers = _store_trials(study, trials) or [-1] * len(trials)
    for r, num in zip(st["recipe"], numbers, strict=True):
        have[int(r)] = num  # -1: recorded; run_sweep reads the trial numbers back at the end
    return len(trials)


def _store_trials(study: optuna.Study, trials: Sequence[optuna.trial.FrozenTrial]) -> list[int] | None:
    """``study.add_trials(trials)`` for finished trials, in one transaction on an RDB
    storage.

    optuna's RDB storage writes a trial's every parameter, value and attribute in a
    query and an upsert of its own through the ORM, about 50 ms per sweep trial, which on
    SQLite cost more than the runs themselves. Here the rows go to optuna's own tables
    (its table models) in a few multi-row inserts in one transaction: the same rows, the
    trial numbers counted as optuna counts them (trials of the study with a smaller id),
    the parameter distributions checked against the study's. It is used on SQLite only,
    where the ORM cost is the bottleneck and one writer holds the database at a time;
    other storages (PostgreSQL and other RDBs, journal, in-memory) take optuna's public
    ``add_trials``, and so does SQLite should optuna's private table models not be there
    (another optuna version). Returns the trial numbers (None from ``add_trials``).
    """
    backend = getattr(study._storage, "_backend", study._storage)
    is_sqlite = isinstance(backend, optuna.storages.RDBStorage) and getattr(getattr(backend, "engine", None), "dialect", None) is not None \
        and backend.engine.dialect.name == "sqlite"
    try:
        import sqlalchemy as sa
        from optuna.storages._rdb import models
        from optuna.storages._rdb.storage import _create_scoped_session

        models.TrialModel.__table__  # noqa: B018 (the private models this path needs)
        models.TrialValueModel.value_to_stored_repr  # noqa: B018
    except (ImportError, AttributeError):
        is_sqlite = False
    if not is_sqlite or not trials:
        study.add_trials(trials)
        return None
    import datetime
    import json

    def utc(d: datetime.datetime | None) -> datetime.datetime:
        return (d or datetime.datetime.now()).astimezone(datetime.UTC).replace(tzinfo=None)

    for t in trials:
        if not t.state.is_finished() or t.intermediate_values:
            raise ValueError("only finished trials without intermediate values")
    sid = study._study_id
    T = models.TrialModel.__table__
    with _create_scoped_session(backend.scoped_session) as session:
        models.StudyModel.find_or_raise_by_id(sid, session, for_update=True)
        for name, dist in trials[0].distributions.items():
            prev = (session.query(models.TrialParamModel).join(models.TrialModel)
                    .filter(models.TrialModel.study_id == sid, models.TrialParamModel.param_name == name).first())
            if prev is not None:
                optuna.distributions.check_distribution_compatibility(
                    optuna.distributions.json_to_distribution(prev.distribution_json), dist)
        ids = session.execute(sa.insert(T).returning(T.c.trial_id, sort_by_parameter_order=True),
                              [{"study_id": sid, "number": None, "state": t.state, "datetime_start": utc(t.datetime_start),
                                "datetime_complete": utc(t.datetime_complete)} for t in trials]).scalars().all()
        n0 = session.execute(sa.select(sa.func.count(T.c.trial_id)).where(T.c.study_id == sid, T.c.trial_id < ids[0])).scalar_one()
        session.execute(sa.update(T).where(T.c.trial_id == sa.bindparam("tid")).values(number=sa.bindparam("num")),
                        [{"tid": tid, "num": n0 + k} for k, tid in enumerate(ids)])
        values, params, user, system = [], [], [], []
        for tid, t in zip(ids, trials, strict=True):
            for k, v in enumerate(t.values or []):
                stored, kind = models.TrialValueModel.value_to_stored_repr(v)
                values.append({"trial_id": tid, "objective": k, "value": stored, "value_type": kind})
            for name, v in t.params.items():
                dist = t.distributions[name]
                params.append({"trial_id": tid, "param_name": name, "param_value": dist.to_internal_repr(v),
                               "distribution_json": optuna.distributions.distribution_to_json(dist)})
            user += [{"trial_id": tid, "key": k, "value_json": json.dumps(v)} for k, v in t.user_attrs.items()]
            system += [{"trial_id": tid, "key": k, "value_json": json.dumps(v)} for k, v in t.system_attrs.items()]
        for model, rows in ((models.TrialValueModel, values), (models.TrialParamModel, params),
                            (models.TrialUserAttributeModel, user), (models.TrialSystemAttributeModel, system)):
            if rows:
                session.execute(sa.insert(model.__table__), rows)
    return [n0 + k for k in range(len(ids))]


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
    h.update(json.dumps([twin.set_slowing_torque_Nm, twin.alpha_std_rel]).encode())
    return h.hexdigest()[:16]


def _write_part(path: Path, frame: pd.DataFrame) -> None:
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), tmp)
    os.replace(tmp, path)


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
    if twin is None:
        twin = fitted_twin(lab, spec.test, storage=storage, diagnose_report=spec.diagnose_report,
                           spec_dir=Path(spec.source).parent if spec.source else None, progress=progress, log=log)
    timings["twin_s"] = time.perf_counter() - t0
    key = sweep_key(spec, twin)
    parts = out_p.with_name(out_p.name + ".parts") / key
    check_output(parts / "part-00000.parquet", guard, "--out")
    parts.mkdir(parents=True, exist_ok=True)
    (parts / "spec.json").write_text(json.dumps({"spec": spec.as_dict(), "twin": twin.describe()}, indent=2, default=str))

    directions = ["minimize"] * len(spec.objectives)
    ask = spec.sampler in ("tpe", "nsga2", "random")
    sampler = _optuna_sampler(spec) if ask else optuna.samplers.RandomSampler(seed=spec.seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # heartbeat warnings: trials here are not run by optimize()
        study = open_study(storage, name, sampler, directions)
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
        return complete_early(ov, chunk, vert_i_lim, lambda o: run_chunk(base, o, spec.fidelity, jobs))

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
            bar = tqdm(total=n * m, initial=reused, desc=f"sweep {spec.name}", unit="run", disable=not progress)

            mats: dict[int, RunMatrix] = {}

            def items() -> Iterator[tuple[int, RunMatrix]]:
                for b in todo:
                    sl = slice(b * rpb, min((b + 1) * rpb, n))
                    mats[b] = overrides(recipes.iloc[sl], slow[sl])
                    yield b, mats[b]

            # The study's trials are written by one background thread while the next batch
            # runs: the core releases the GIL, and optuna's RDB writes are CPU-bound ORM
            # work that would otherwise add to the wall time. A part is on disk before its
            # trials are queued, so an interruption loses no result: the repair above adds
            # the trials of any part the study lacks.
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
                    writes.append(writer.submit(record, part))
                    simulated += len(rows) * m
                    bar.update(len(rows) * m)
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
    tmp = out_p.with_name(out_p.name + ".tmp")
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), tmp)
    os.replace(tmp, out_p)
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
    bar = tqdm(total=spec.recipes * m, initial=count * m, desc=f"sweep {spec.name}", unit="run", disable=not progress)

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
            if on_batch:
                on_batch(b)
            ts = time.perf_counter()
    finally:
        bar.close()
    return simulated, reused


# --------------------------------------------------------------------------------------
# report and plots
# --------------------------------------------------------------------------------------


def pareto_mask(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Points not dominated when minimising both x and y (ties: the first is kept)."""
    order = np.lexsort((y, x))
    mask = np.zeros(len(x), dtype=bool)
    best = math.inf
    for i in order:
        if y[i] < best:
            mask[i] = True
            best = y[i]
    return mask


def _recipe_entry(row: Mapping[str, Any], spec: SweepSpec) -> dict[str, Any]:
    r = {
        "recipe": int(row["recipe"]),
        "trial": None if pd.isna(row.get("trial")) else int(row["trial"]),
        "settings": {c: _num_attr(row[c]) for c in (*RECIPE_COLUMNS, "slowing_torque_model_Nm")},
        "objectives": {o: _num_attr(row[f"obj_{o}"]) for o in OBJECTIVES},
        "closure_torque_Nm": {s: _num_attr(row[f"closure_torque_Nm_{s}"]) for s in ("mean", "std", "min", "max")},
        "cycle_time_s": {s: _num_attr(row[f"cycle_time_s_{s}"]) for s in ("mean", "std", "max")},
        "angle_past_engagement_deg": {s: _num_attr(row[f"angle_past_engagement_deg_{s}"]) for s in ("mean", "std")},
        "in_window_fraction": _num_attr(row["in_window_fraction"]),
        "failed_runs": int(row["failed_runs"]),
    }
    return r


def sweep_report(res: SweepResult, top: int = 10) -> dict[str, Any]:
    """The JSON report: robust best recipes (every draw stopped inside the torque window;
    then the shortest mean cycle time, then the smallest angle spread), the Pareto front of
    mean cycle time against torque-window error with the spread, and the bookkeeping."""
    rec, spec = res.recipes, res.spec
    robust = _robust(rec).sort_values(["obj_cycle_time_s", "obj_angle_spread_deg"], kind="stable")
    best: dict[str, Any]
    if robust.empty:
        near = rec.sort_values(["in_window_fraction", "obj_cycle_time_s"], ascending=[False, True], kind="stable").head(top)
        best = {"count": 0, "message": "no recipe kept every draw inside the torque window",
                "closest": [_recipe_entry(r, spec) for r in near.to_dict("records")]}
    else:
        best = {"count": len(robust), "recipes": [_recipe_entry(r, spec) for r in robust.head(top).to_dict("records")]}
    front = rec[rec["pareto"]].sort_values("obj_cycle_time_s", kind="stable")
    rfront = rec[rec["robust_pareto"]].sort_values("obj_cycle_time_s", kind="stable")
    n_runs = len(res.frame)
    return {
        "spec": spec.as_dict(),
        "spec_file": spec.source or "(bundled default)",
        "key": res.key,
        "twin": res.twin.describe(),
        "draws": {"alpha_sd": float(spec.alpha_std_scale * res.twin.alpha_std_rel * res.twin.alpha),
                  "engagement_deg": list(spec.engagement_deg or (0.0, 360.0 / res.twin.config.machine.container.thread_starts)),
                  "common_random_numbers": True},
        "objectives": {o: OBJECTIVES[o] for o in spec.objectives},
        "counts": {"recipes": len(rec), "samples": spec.samples, "runs": n_runs,
                   "failed_runs": int(rec["failed_runs"].sum()),
                   "errored_runs": int(res.frame["error"].notna().sum()) if n_runs else 0,
                   "runs_simulated": res.runs_simulated, "runs_reused": res.runs_reused},
        "study": {"name": res.study.study_name, "trials": int(rec["trial"].notna().sum()), "directions": list(spec.objectives)},
        "executor": res.where,
        "timings_s": res.timings,
        "runs_per_s": res.runs_simulated / res.timings["total_s"] if res.timings.get("total_s") else None,
        "robust_best": best,
        "pareto_front": {"x": "cycle_time_s", "y": "torque_error_Nm",
                         "recipes": [_recipe_entry(r, spec) for r in front.to_dict("records")]},
        "robust_front": {"x": "cycle_time_s", "y": "angle_spread_deg", "among": "robust recipes",
                         "recipes": [_recipe_entry(r, spec) for r in rfront.to_dict("records")]},
    }


def _robust(rec: pd.DataFrame) -> pd.DataFrame:
    """Recipes whose every draw stopped inside the torque window."""
    return rec[(rec["in_window_fraction"] >= 1.0) & (rec["failed_runs"] == 0)]


def sweep_plots(res: SweepResult, outdir: Path) -> list[Path]:
    """``pareto.png``: cycle time against torque error (colour = angle spread; recipes with a
    failed draw marked x) with the Pareto front, and, among the robust recipes, cycle time
    against angle spread with its front and the robust best. ``effects.png``: outcomes
    against each swept parameter (scatter, or box plots for few levels)."""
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
    fig, axs = plt.subplots(len(rows), len(sw), figsize=(3.2 * len(sw), 2.3 * len(rows)), squeeze=False)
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


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return _num_attr(x)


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
    if spec.diagnose_report:
        rp = Path(spec.diagnose_report)
        inputs.append(rp if rp.is_absolute() or not spec.source else Path(spec.source).parent / rp)
    outdir = Path(f"out/sweep-{spec.name}")
    report_p = check_output(a.report or outdir / "report.json", [lab.root, *inputs], "--report")
    plots_dir = Path(a.plots) if a.plots else outdir / "plots"
    check_output(plots_dir / "pareto.png", [lab.root, *inputs], "--plots")
    res = run_sweep(spec, lab, storage=a.storage, study_name=a.study, out=a.out or outdir / "runs.parquet",
                    jobs=a.jobs, scheduler=a.scheduler, inputs=inputs)
    tw = res.twin
    print(f"twin: test {tw.test}, {tw.source}")
    print(f"      alpha = {tw.alpha:.4f} (draw sd {spec.alpha_std_scale * tw.alpha_std_rel * tw.alpha:.4f}), "
          f"slowing threshold = {tw.slowing_scale:.4f} x setting" + (" (scaled)" if spec.slowing_torque == "scaled" else " (unused: 'model')"))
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
    report_p.write_text(json.dumps(_clean(rep), indent=2))
    print(f"wrote report: {report_p}")
    for p in sweep_plots(res, plots_dir):
        print(f"wrote plot: {p}")
    return 0
