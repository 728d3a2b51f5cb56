"""The fit command: a study resumes, a finished study runs no more trials, the report
has the documented shape, and the stub of the extension matches it."""

from __future__ import annotations

import json
import subprocess
import sys

import optuna
import pytest
from capper_tune.cli import main
from capper_tune.identify.metrics import METRICS


def _complete(url: str, name: str) -> list[optuna.trial.FrozenTrial]:
    st = optuna.load_study(study_name=name, storage=url)
    return [t for t in st.trials if t.state == optuna.trial.TrialState.COMPLETE]


def test_fit_resumes_and_finished_study_adds_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path}/s.db"
    args = ["fit", "--test", "6", "--storage", url, "--study", "t", "--no-validate"]
    assert main([*args, "--trials", "6"]) == 0
    first = _complete(url, "t")
    assert len(first) == 6
    # resume to a larger total: only the missing trials run, the old ones are kept as they were
    assert main([*args, "--trials", "10"]) == 0
    second = _complete(url, "t")
    assert len(second) == 10
    assert [(t.number, t.params, t.value) for t in second[:6]] == [(t.number, t.params, t.value) for t in first]
    # finished: no new trial, and the stored result is printed again
    capsys.readouterr()
    assert main([*args, "--trials", "10"]) == 0
    out = capsys.readouterr().out
    assert "finished earlier; stored result" in out
    assert len(_complete(url, "t")) == 10
    best = optuna.load_study(study_name="t", storage=url).best_params
    assert f"{best['alpha']:.4f}" in out


def test_fit_report_shape(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rep = tmp_path / "r.json"
    assert main(["fit", "--test", "6", "--trials", "8", "--storage", f"sqlite:///{tmp_path}/s.db", "--report", str(rep), "--plots", str(tmp_path / "p")]) == 0
    r = json.loads(rep.read_text())
    assert r["reference_test"] == 6
    from capper_tune.identify.fit import FIT_PARAMS

    assert set(r["fitted"]) == set(FIT_PARAMS) >= {"slowing_torque_Nm", "alpha"}
    assert r["study"]["name"] == "fit-test-6" and r["study"]["trials"] == 8
    assert len(r["tests"]) == 20
    for t in r["tests"]:
        assert set(t["before"]) == set(METRICS) and set(t["after"]) == set(METRICS)
    for s in ("low", "high"):
        assert set(r["summary"][s]["before"]) == set(METRICS)
    assert set(r["switching_check"]["switching"]) == set(METRICS)
    for f in ("overlay_test_06.png", "error_table.png", "trials.png"):
        assert (tmp_path / "p" / f).stat().st_size > 10_000


def test_journal_storage_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    j = tmp_path / "fit.journal"
    assert main(["fit", "--trials", "3", "--storage", str(j), "--no-validate"]) == 0
    assert j.stat().st_size > 0


@pytest.mark.parametrize("bad", ["0", "-3"])
def test_trials_must_be_positive(tmp_path, monkeypatch, bad, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "--trials", bad, "--storage", f"sqlite:///{tmp_path}/s.db", "--no-validate"]) == 2
    assert "--trials" in capsys.readouterr().err


def test_core_stub_matches_extension():
    r = subprocess.run([sys.executable, "-m", "mypy.stubtest", "capper_tune._core"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
