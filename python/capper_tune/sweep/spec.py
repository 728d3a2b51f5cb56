"""The sweep spec (TOML): swept recipe parameters and their ranges, sampler, recipes,
draws, objectives, seed (:class:`SweepSpec`, :func:`load_spec`).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from capper_tune.errors import InputError
from capper_tune.paths import check_study_name
from capper_tune.twin.config import FIDELITIES

__all__ = ["DEFAULT_SPEC", "OBJECTIVES", "ParamRange", "SAMPLERS", "SWEEP_PARAMS", "SweepSpec", "load_spec"]



DEFAULT_SPEC = Path(__file__).resolve().parent.parent / "data" / "sweep_default.toml"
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
