"""Identifying the twin from measurements: the alignment of each trace to the cycle,
the metrics that compare a run with a test, the settings read off the traces, the fit
(``capper-tune fit``) and closing the loop (``capper-tune diagnose``, in :mod:`.diagnose`).

Data flow: :mod:`capper_tune.io` -> :mod:`.align` -> :mod:`.cases` (a test with its
config) -> :mod:`capper_tune.twin.sim` -> :mod:`.metrics` -> :mod:`.fit` and
:mod:`.diagnose` -> optuna studies (:mod:`capper_tune.studies`) and reports.
"""

from __future__ import annotations

from capper_tune._lazy import lazy_exports

_EXPORTS = {
    "ACCEPT_DBIC": "capper_tune.identify.diagnose.scoring",
    "ACCEPT_EVIDENCE": "capper_tune.identify.diagnose.scoring",
    "Alignment": "capper_tune.identify.align",
    "CandidateResult": "capper_tune.identify.diagnose.scoring",
    "Case": "capper_tune.identify.cases",
    "DEFAULT_TRIALS": "capper_tune.identify.fit",
    "Events": "capper_tune.identify.metrics",
    "FIT_PARAMS": "capper_tune.identify.fit",
    "METRICS": "capper_tune.identify.metrics",
    "STOP_TOLERANCE_RAD": "capper_tune.identify.align",
    "align_trace": "capper_tune.identify.align",
    "aligned_frame": "capper_tune.identify.align",
    "compare": "capper_tune.identify.metrics",
    "diagnose_command": "capper_tune.identify.diagnose.run",
    "evaluate": "capper_tune.identify.cases",
    "evidence_of": "capper_tune.identify.diagnose.scoring",
    "fit_command": "capper_tune.identify.fit",
    "fit_loss": "capper_tune.identify.cases",
    "measured_comparison": "capper_tune.identify.metrics",
    "measured_settings": "capper_tune.identify.drive",
    "prepare_cases": "capper_tune.identify.cases",
    "reference_check": "capper_tune.identify.reference_check",
    "reference_check_text": "capper_tune.identify.reference_check",
    "run_diagnose": "capper_tune.identify.diagnose.run",
    "run_fit": "capper_tune.identify.fit",
    "series_summary": "capper_tune.identify.cases",
    "sim_comparison": "capper_tune.identify.metrics",
    "speed_disturbance": "capper_tune.identify.align",
    "torque_angle_curve": "capper_tune.identify.metrics",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
