"""Type stub of the Rust extension ``capper_tune._core`` (kept by hand; checked by
``python -m mypy.stubtest capper_tune._core`` in the tests)."""

from typing import Any, TypedDict

import numpy as np
import numpy.typing as npt

__all__ = [
    "CoreException",
    "DATA_DRIVEN_FEATURES",
    "DivergedError",
    "InvalidParameterError",
    "InvalidTableError",
    "LANES",
    "LANE_ISA",
    "OUTPUT_NAMES",
    "PARAM_NAMES",
    "SUMMARY_NAMES",
    "design_speed_pi",
    "simulate",
    "simulate_batch",
    "simulate_overrides",
]

OUTPUT_NAMES: list[str]
PARAM_NAMES: list[str]
SUMMARY_NAMES: list[str]
DATA_DRIVEN_FEATURES: list[str]
LANES: int  # runs per lockstep SIMD group
LANE_ISA: str  # the kernels' instruction set on this CPU: "avx512", "avx2+fma" or "sse2" (capped by CAPPER_TUNE_ISA)

class CoreException(Exception): ...
class InvalidParameterError(CoreException): ...
class InvalidTableError(CoreException): ...
class DivergedError(CoreException): ...

class _Run(TypedDict):
    params: dict[str, float]
    cam_angle: npt.NDArray[np.float64]
    cam_height: npt.NDArray[np.float64]
    poly: npt.NDArray[np.float64]
    dd_coeffs: npt.NDArray[np.float64]

def simulate(run: _Run | dict[str, Any], fidelity: str = "averaged", outputs: bool = True) -> dict[str, Any]:
    """One run. Returns ``{"summary": dict[str, float], "data": (n, 19) float64 array}``
    (no ``data`` when ``outputs`` is false)."""

def simulate_batch(
    runs: list[_Run] | list[dict[str, Any]],
    fidelity: str = "averaged",
    threads: int | None = None,
    outputs: bool = True,
    lanes: int | None = None,
) -> list[dict[str, Any] | CoreException]:
    """Runs in parallel (rayon, GIL released); a failed run gives its exception in place.
    ``lanes``: runs per lockstep SIMD group, None (automatic, ``LANES``), 1 (the scalar
    path, one run at a time) or ``LANES``; results are bit-identical whatever it is."""

def simulate_overrides(
    base: _Run | dict[str, Any],
    names: list[str],
    values: npt.NDArray[np.float64],
    fidelity: str = "averaged",
    threads: int | None = None,
    lanes: int | None = None,
) -> tuple[npt.NDArray[np.float64], list[CoreException | None]]:
    """Runs of one base run dict, run i with parameters ``names[j] = values[i, j]``, in
    parallel (rayon, GIL released); summaries only, as an (n, len(SUMMARY_NAMES)) array
    (a row of NaN where a run failed) and each run's exception or None. An unknown name
    or a column count other than ``len(names)`` raises. Consecutive runs that differ only
    in ``alpha``, ``theta_eng`` and ``end_after_stop_s`` run their common steps up to
    contact once; every result is still that of ``simulate`` (``wall_time_s`` includes the
    shared steps). ``lanes`` as in ``simulate_batch``."""

def design_speed_pi(
    k_t: float, inertia: float, pole_pairs: float, t_i: float, t_omega: float, k_i: float = 1.0
) -> tuple[float, float]:
    """Symmetric-optimum speed PI gains (K_ps [A/(rad/s)], K_is [A/rad])."""
