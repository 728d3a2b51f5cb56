"""What ``capper-tune sweep`` leaves in its study and beside its report: the summary
(:func:`capper_tune.summary.sweep_doc`, with the robust best recipe) as the study note and
``report.html``, and the plots attached to one trial of the front: the robust best
recipe's, else the first recipe of the Pareto front.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import optuna

from capper_tune.publish import share
from capper_tune.summary import sweep_doc

__all__ = ["publish_sweep", "showcase_trial"]


def showcase_trial(study: optuna.Study, rep: Mapping[str, Any]) -> optuna.trial.FrozenTrial | None:
    """The trial the plots go to (see the module docstring), or None without one."""
    rb = rep["robust_best"]
    picks = [r["trial"] for r in rb.get("recipes", [])[:1]] + [r["trial"] for r in rep["pareto_front"]["recipes"][:1]]
    numbers = [n for n in picks if n is not None]
    if not numbers:
        return None
    for t in study.get_trials(deepcopy=False):
        if t.number == numbers[0]:
            return t
    return None


def publish_sweep(study: optuna.Study, rep: Mapping[str, Any], plots: Sequence[Path], *, artifacts: Path, report_path: Path) -> None:
    """``report.html``, the note and the plots; prints where they went."""
    share(study, sweep_doc(rep), plots, trial=showcase_trial(study, rep), artifacts=artifacts, report_path=report_path)
