"""capper-tune: digital twin and tuning engine for servo capping machines.

The heavy imports (the Rust extension, optuna, matplotlib) are loaded on first use so
that ``import capper_tune`` stays fast and the data layer works on its own.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "load_lab": ("capper_tune.io", "load_lab"),
    "Lab": ("capper_tune.io", "Lab"),
    "InputError": ("capper_tune.errors", "InputError"),
    "config_for_test": ("capper_tune.twin.config", "config_for_test"),
    "load_config": ("capper_tune.twin.config", "load_config"),
    "Config": ("capper_tune.twin.config", "Config"),
    "simulate": ("capper_tune.twin.sim", "simulate"),
    "simulate_batch": ("capper_tune.twin.sim", "simulate_batch"),
    "SimResult": ("capper_tune.twin.sim", "SimResult"),
    "design_speed_pi": ("capper_tune.twin.gains", "design_speed_pi"),
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'capper_tune' has no attribute {name!r}")
