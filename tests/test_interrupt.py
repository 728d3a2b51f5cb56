"""A Ctrl-C that Python swallows still stops the command, with exit 130.

When SIGINT arrives while the main thread runs a finaliser (a ``__del__``, a weakref
callback such as SQLAlchemy's connection pool uses), the ``KeyboardInterrupt`` is raised
inside it and only reported as "Exception ignored": the command ran on and exited 0. This
is the one lost Ctrl-C of ``test_durability.py`` (1 run in 364). Here the signal is made to
land in a finaliser on purpose, mid-study.
"""

from __future__ import annotations

import gc
import os
import signal
from pathlib import Path

import optuna
import pytest
from capper_tune import interrupt
from capper_tune.cli import main
from optuna.trial import TrialState

optuna.logging.set_verbosity(optuna.logging.ERROR)


class _SignalInFinaliser:
    def __del__(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)  # the handler runs here: inside __del__
        for _ in range(1000):  # bytecode to run the handler on, still inside the finaliser
            pass


def test_a_swallowed_ctrl_c_exits_130_and_stops_the_study(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import capper_tune.identify.fit as fit

    calls = {"n": 0}
    real = fit.simulate

    def simulate(*a: object, **k: object) -> object:
        calls["n"] += 1
        if calls["n"] == 4:
            _SignalInFinaliser()  # dropped at once: CPython finalises it right here
            gc.collect()
            assert interrupt.requested()  # the signal did arrive
        return real(*a, **k)

    monkeypatch.setattr(fit, "simulate", simulate)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    spec = f"sqlite:///{tmp_path}/s.db"
    assert main(["fit", "--trials", "30", "--no-validate", "--storage", spec]) == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == "capper-tune: interrupted; stored results are intact"
    assert "Traceback" not in err and "Exception ignored" not in err
    trials = optuna.load_study(study_name="fit-test-6", storage=spec).get_trials(deepcopy=False)
    # it stopped at the next trial boundary, not at the end of the 30
    assert sum(t.state == TrialState.COMPLETE for t in trials) <= 4
    assert len(trials) <= 5
    assert signal.getsignal(signal.SIGINT) is not interrupt._handler  # handler restored


def test_the_swallow_is_real() -> None:
    """The premise: without the recording handler, the interrupt is lost in __del__."""
    prev = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _SignalInFinaliser()  # would raise KeyboardInterrupt here if it were not swallowed
        ran_on = True
    finally:
        signal.signal(signal.SIGINT, prev)
    assert ran_on
