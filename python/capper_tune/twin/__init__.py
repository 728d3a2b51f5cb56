"""The twin: the machine config, the core's runs, the effect library's vocabulary,
the cap's characteristic f(theta), the speed-PI design, the plain-Python reference of the
time loop, and synthetic campaigns made by the twin itself.

Data flow: :mod:`capper_tune.io` (lab files) -> :mod:`.config` (one immutable
:class:`Config`) -> :mod:`.sim` (the Rust core, ``capper_tune._core``) -> results that
:mod:`capper_tune.identify` compares with the measurements.
"""

from __future__ import annotations

from capper_tune._lazy import lazy_exports

_EXPORTS = {
    "COUNTER_RANGE_DEG": "capper_tune.twin.synthetic.campaign",
    "CapPair": "capper_tune.twin.config",
    "Characteristic": "capper_tune.twin.characteristic",
    "Config": "capper_tune.twin.config",
    "CoreException": "capper_tune.twin.sim",
    "DivergedError": "capper_tune.twin.sim",
    "EFFECTS": "capper_tune.twin.effects",
    "ENGAGEMENT_RANGE_DEG": "capper_tune.twin.synthetic.campaign",
    "EffectSpec": "capper_tune.twin.effects",
    "FINE_DT_S": "capper_tune.twin.synthetic._format",
    "InvalidParameterError": "capper_tune.twin.sim",
    "InvalidTableError": "capper_tune.twin.sim",
    "LOT_SPREAD": "capper_tune.twin.synthetic.campaign",
    "ModelSettings": "capper_tune.twin.config",
    "NOISE": "capper_tune.twin.synthetic.campaign",
    "OUTPUT_NAMES": "capper_tune.twin.reference",
    "ParamSpec": "capper_tune.twin.effects",
    "Recipe": "capper_tune.twin.config",
    "ReferenceDiverged": "capper_tune.twin.reference",
    "SWITCH_OFF_DELAY_S": "capper_tune.twin.synthetic.campaign",
    "SimResult": "capper_tune.twin.sim",
    "TRACE_HEADER": "capper_tune.twin.synthetic._format",
    "TRIGGER_RANGE_S": "capper_tune.twin.synthetic.campaign",
    "TRUE_MODEL_SETTINGS": "capper_tune.twin.synthetic.campaign",
    "alpha_spread": "capper_tune.twin.characteristic",
    "characteristic_for_lab": "capper_tune.twin.config",
    "config_for_test": "capper_tune.twin.config",
    "design_speed_pi": "capper_tune.twin.gains",
    "effect_core_params": "capper_tune.twin.effects",
    "fit_characteristic": "capper_tune.twin.characteristic",
    "generate_campaign": "capper_tune.twin.synthetic.campaign",
    "load_config": "capper_tune.twin.config",
    "main": "capper_tune.twin.synthetic.cli",
    "missing_requires": "capper_tune.twin.effects",
    "ready_candidates": "capper_tune.twin.effects",
    "simulate": "capper_tune.twin.sim",
    "simulate_batch": "capper_tune.twin.sim",
    "simulate_reference": "capper_tune.twin.reference",
    "validate_effects": "capper_tune.twin.effects",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
