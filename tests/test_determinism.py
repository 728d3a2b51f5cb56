"""The same seed gives the same fit, whatever storage it lands in.

Two ``fit`` runs with one seed into two fresh storages of different kinds (SQLite and a
journal file) must propose the same trials in the same order, get bit-identical losses and
report identical best parameters and switching-check metrics. (Bit-identical simulation outputs for any thread count of ``simulate_batch`` are
tested in ``test_core_api.py``.)
"""

from __future__ import annotations

import json
from pathlib import Path

import optuna
import pytest
from capper_tune.cli import main
from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend
from optuna.trial import TrialState

optuna.logging.set_verbosity(optuna.logging.ERROR)

TRIALS = 8


def _fit(tmp: Path, tag: str, storage: str, seed: int) -> tuple[dict, list[tuple[dict, float]]]:
    report = tmp / f"{tag}.json"
    argv = ["fit", "--trials", str(TRIALS), "--no-validate", "--seed", str(seed),
            "--storage", storage, "--study", "det", "--report", str(report)]
    assert main(argv) == 0
    st = JournalStorage(JournalFileBackend(storage)) if storage.endswith(".journal") else storage
    trials = optuna.load_study(study_name="det", storage=st).get_trials(deepcopy=False)
    assert [t.state for t in trials] == [TrialState.COMPLETE] * TRIALS
    return json.loads(report.read_text()), [(t.params, t.value) for t in trials]


def test_same_seed_same_fit_in_two_fresh_storages(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    rep_a, trials_a = _fit(tmp_path, "a", f"sqlite:///{tmp_path}/a.db", seed=7)
    rep_b, trials_b = _fit(tmp_path, "b", str(tmp_path / "b.journal"), seed=7)
    assert trials_a == trials_b  # same proposals, same order, bit-identical losses
    assert rep_a["fitted"] == rep_b["fitted"]
    assert rep_a["study"]["best_loss"] == rep_b["study"]["best_loss"]
    assert rep_a["switching_check"]["switching"] == rep_b["switching_check"]["switching"]
    assert rep_a["measured_settings"] == rep_b["measured_settings"]
