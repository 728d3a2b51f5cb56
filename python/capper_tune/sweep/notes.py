"""What ``capper-tune sweep`` leaves in its study and beside its report: the summary
(:func:`capper_tune.summary.sweep_doc`, with the robust best recipe) as the study note and
``report.html``, and the plots attached to one trial of the front: the robust best
recipe's, else the first recipe of the Pareto front, else the first trial of optuna's
front (a spec whose objectives leave out the torque error or the cycle time).

With the default objectives the robust best recipe is on the front: every draw inside the
torque window makes its torque error zero, and among such recipes it has the shortest
cycle time, so no recipe beats it on both; a recipe not dominated on two objectives is not
dominated on more.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import optuna

from capper_tune.publish import share
from capper_tune.summary import sweep_doc

__all__ = ["publish_sweep", "showcase_trial"]


def _best_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """``study.best_trials`` without its deep copy of every trial: the same two steps of
    optuna's own (whether the study is constrained, then its front), on the trials as the
    storage holds them. The copy was a third of the time on a 500-trial sweep."""
    try:
        from optuna.study._constrained_optimization import _is_constrained_optimization
        from optuna.study._multi_objective import _get_pareto_front_trials_by_trials
    except ImportError:  # another optuna layout: the public property
        return study.best_trials
    trials = study.get_trials(deepcopy=False)
    return _get_pareto_front_trials_by_trials(trials, study.directions, consider_constraint=_is_constrained_optimization(trials))


def showcase_trial(study: optuna.Study, rep: Mapping[str, Any]) -> optuna.trial.FrozenTrial | None:
    """The trial the plots go to: a best trial of the study's front (module docstring)."""
    front = _best_trials(study)
    if not front:
        return None
    by_number = {t.number: t for t in front}
    rb = rep["robust_best"]
    for r in [*rb.get("recipes", [])[:1], *rep["pareto_front"]["recipes"][:1]]:
        if r["trial"] in by_number:
            return by_number[r["trial"]]
    return min(front, key=lambda t: t.number)


def publish_sweep(study: optuna.Study, rep: Mapping[str, Any], plots: Sequence[Path], *, artifacts: Path, report_path: Path) -> None:
    """``report.html``, the note and the plots; prints where they went."""
    share(study, sweep_doc(rep), plots, trial=showcase_trial(study, rep), artifacts=artifacts, report_path=report_path)
