"""Running the twin: :func:`simulate` and :func:`simulate_batch` over the Rust core.

The core returns SI arrays and a summary; this module turns them into a pandas frame with
engineering units in the column names (mm, deg, rpm), and a summary dict with units in
the keys. The GIL is released inside the core while it runs.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from capper_tune import _core
from capper_tune.twin.config import Config

__all__ = ["CoreException", "DivergedError", "InvalidParameterError", "InvalidTableError", "SimResult", "simulate", "simulate_alphas", "simulate_batch"]



CoreException = _core.CoreException
InvalidParameterError = _core.InvalidParameterError
InvalidTableError = _core.InvalidTableError
DivergedError = _core.DivergedError

_RAD2DEG = 180.0 / math.pi
_RADS2RPM = 60.0 / (2.0 * math.pi)

#: core channel -> (frame column, factor)
_FRAME = {
    "time_s": ("time_s", 1.0),
    "height_m": ("head_height_mm", 1e3),
    "height_ref_m": ("head_height_ref_mm", 1e3),
    "vert_speed_m_s": ("head_vert_speed_mm_s", 1e3),
    "head_angle_rad": ("head_angle_deg", _RAD2DEG),
    "head_speed_rad_s": ("head_speed_rpm", _RADS2RPM),
    "head_speed_meas_rad_s": ("head_speed_meas_rpm", _RADS2RPM),
    "wrap_angle_rad": ("wrap_angle_deg", _RAD2DEG),
    "rot_torque_Nm": ("rot_torque_Nm", 1.0),
    "rot_shaft_torque_Nm": ("rot_shaft_torque_Nm", 1.0),
    "vert_torque_Nm": ("vert_torque_Nm", 1.0),
    "load_torque_Nm": ("load_torque_Nm", 1.0),
    "iq_ref_rot_A": ("iq_ref_rot_A", 1.0),
    "iq_ref_vert_A": ("iq_ref_vert_A", 1.0),
    "iq_rot_A": ("iq_rot_A", 1.0),
    "iq_vert_A": ("iq_vert_A", 1.0),
    "rot_speed_ref_rad_s": ("rot_speed_ref_rpm", _RADS2RPM),
    "axial_force_N": ("axial_force_N", 1.0),
    "id_rot_A": ("id_rot_A", 1.0),
}
FRAME_COLUMNS = [_FRAME[n][0] for n in _core.OUTPUT_NAMES]
_FACTORS = np.array([_FRAME[n][1] for n in _core.OUTPUT_NAMES])


def _summary(raw: dict[str, float]) -> dict[str, float]:
    s = dict(raw)
    out: dict[str, float] = {
        "final_wrap_angle_deg": s.pop("final_wrap_angle_rad") * _RAD2DEG,
        "closure_time_ms": s.pop("closure_time_s") * 1e3,
        "closure_torque_Nm": s.pop("closure_torque_Nm"),
        "max_vert_error_capping_mm": s.pop("max_vert_error_capping_m") * 1e3,
        "stalled": bool(s.pop("stalled")),
        "steps": int(s.pop("steps")),
    }
    out.update(s)
    return out


@dataclass(frozen=True, eq=False)
class SimResult:
    """One run.

    Attributes
    ----------
    config : the config that was run
    fidelity : "averaged" or "switching"
    summary : scalar results, units in the keys (NaN where an event did not happen)
    data : (n, 19) float64 array in SI, columns ``_core.OUTPUT_NAMES``; None if the
        run was made without outputs
    """

    config: Config
    fidelity: str
    summary: dict[str, Any]
    data: np.ndarray | None

    @property
    def frame(self) -> pd.DataFrame:
        """The outputs with engineering units (mm, deg, rpm) in the column names."""
        if self.data is None:
            raise ValueError("this run was made with outputs=False")
        return pd.DataFrame(self.data * _FACTORS, columns=FRAME_COLUMNS)

    def si(self, name: str) -> np.ndarray:
        """One SI channel by its core name (see ``_core.OUTPUT_NAMES``)."""
        if self.data is None:
            raise ValueError("this run was made with outputs=False")
        return self.data[:, _core.OUTPUT_NAMES.index(name)]


def simulate(config: Config, fidelity: str | None = None) -> SimResult:
    """Simulate one config.

    Raises
    ------
    InvalidParameterError, InvalidTableError
        A parameter or table is out of range; ``.name`` is the parameter.
    DivergedError
        NaN, inf or runaway; ``.t`` [s] and ``.signal`` tell where.
    """
    fid = fidelity or config.model.fidelity
    r = _core.simulate(config.to_core(fid), fid, True)
    return SimResult(config, fid, _summary(r["summary"]), r["data"])


def simulate_batch(
    configs: Sequence[Config],
    fidelity: str | None = None,
    threads: int | None = None,
    outputs: bool = True,
    return_exceptions: bool = False,
    end_after_stop_s: float = 0.0,
    lanes: int | None = None,
) -> list[SimResult | Exception]:
    """Simulate many configs in parallel in the core (rayon, GIL released), several runs
    per core in lockstep SIMD lanes.

    Results keep the input order and are bit-identical whatever ``threads`` and ``lanes``
    are (``lanes``: None automatic, 1 the scalar path). A run that fails raises its core
    exception, or, with ``return_exceptions=True``, gives the exception in its place.
    ``end_after_stop_s`` > 0 (at least 0.03 s + 2 output steps) ends each run that long
    after the head has settled for good, where the core can (its rows up to then, and the
    spindle's summary, are those of the full run).
    """
    if not configs:
        return []
    fid = fidelity or configs[0].model.fidelity
    runs = [c.to_core(fid) for c in configs]
    if end_after_stop_s > 0.0:
        for r in runs:
            r["params"]["end_after_stop_s"] = float(end_after_stop_s)
    raw = _core.simulate_batch(runs, fid, threads, outputs, lanes)
    out: list[SimResult | Exception] = []
    for c, r in zip(configs, raw, strict=True):
        if isinstance(r, BaseException):
            if not return_exceptions:
                raise r
            out.append(r)
        else:
            out.append(SimResult(c, fid, _summary(r["summary"]), r.get("data")))
    return out


def simulate_alphas(
    configs: Sequence[Config],
    alphas: Sequence[Sequence[float]],
    fidelity: str | None = None,
    threads: int | None = None,
    return_exceptions: bool = False,
    end_after_stop_s: float = 0.0,
    lanes: int | None = None,
) -> list[list[SimResult | Exception]]:
    """Each config at each of its alphas: ``simulate_batch`` of
    ``[c.replace(alpha=a) for c, al in zip(configs, alphas) for a in al]``, result for
    result (bit for bit: the same run dicts), in the same order, one list per config.

    The run dict of each config is built once and only its alpha changes, and a result's
    config is the cap's alpha replaced (``dataclasses.replace``, its checks run): a
    campaign profile runs each test at 7-19 alphas, and ``Config.replace`` plus
    ``to_core`` per run cost about 50 us. A config's runs go to the core side by side, so
    they take their common steps up to contact once (``simulate_batch``)."""
    fid = fidelity or (configs[0].model.fidelity if configs else "averaged")
    runs, owners = [], []
    for i, (c, al) in enumerate(zip(configs, alphas, strict=True)):
        if len(al) == 0:
            continue
        run = c.to_core(fid)
        if end_after_stop_s > 0.0:
            run["params"]["end_after_stop_s"] = float(end_after_stop_s)
        for a in al:
            cfg = dataclasses.replace(c, cap=dataclasses.replace(c.cap, alpha=float(a)))
            runs.append({**run, "params": {**run["params"], "alpha": cfg.cap.alpha}})
            owners.append((i, cfg))
    out: list[list[SimResult | Exception]] = [[] for _ in configs]
    if not runs:
        return out
    raw = _core.simulate_batch(runs, fid, threads, True, lanes)
    for (i, cfg), r in zip(owners, raw, strict=True):
        if isinstance(r, BaseException):
            if not return_exceptions:
                raise r
            out[i].append(r)
        else:
            out[i].append(SimResult(cfg, fid, _summary(r["summary"]), r.get("data")))
    return out
