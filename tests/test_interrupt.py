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
import time
from collections.abc import Callable
from pathlib import Path

import optuna
import pytest
from capper_tune import interrupt
from capper_tune.cli import main
from optuna.trial import TrialState

optuna.logging.set_verbosity(optuna.logging.ERROR)


class _SignalInFinaliser:
    """Sends SIGINT from its ``__del__`` and stays inside it until the handler has run
    (``fired()``), so the handler's KeyboardInterrupt is raised inside the finaliser
    even when another thread holds the GIL for a while."""

    def __init__(self, fired: Callable[[], bool]) -> None:
        self.fired = fired

    def __del__(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + 30
        while not self.fired() and time.monotonic() < deadline:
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
            _SignalInFinaliser(interrupt.requested)  # dropped at once: finalised right here
            gc.collect()
            assert interrupt.requested()  # the signal did arrive
        return real(*a, **k)

    monkeypatch.setattr(fit, "simulate", simulate)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    spec = f"sqlite:///{tmp_path}/s.db"
    # as started from a terminal: a pytest started in the background (`cmd &` in a script)
    # inherits SIGINT ignored, and the CLI rightly keeps ignoring it then
    prev = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        rc = main(["fit", "--trials", "30", "--no-validate", "--storage", spec])
        after_main = signal.getsignal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, prev)
    assert rc == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == "capper-tune: interrupted; stored results are intact"
    assert "Traceback" not in err and "Exception ignored" not in err
    trials = optuna.load_study(study_name="fit-test-6", storage=spec).get_trials(deepcopy=False)
    # it stopped at the next trial boundary, not at the end of the 30
    assert sum(t.state == TrialState.COMPLETE for t in trials) <= 4
    assert len(trials) <= 5
    assert after_main is signal.default_int_handler  # main put the handler back
    # and the request is spent: library code run in-process after main() (the next test
    # on this worker) must not raise it again
    assert not interrupt.requested()
    interrupt.check()


def test_the_swallow_is_real() -> None:
    """The premise: a plain raising SIGINT handler (Python's default does the same) that
    runs inside a finaliser has its KeyboardInterrupt swallowed; the code runs on."""
    fired: list[int] = []

    def plain(signum: int, frame: object) -> None:
        fired.append(signum)
        raise KeyboardInterrupt

    prev = signal.signal(signal.SIGINT, plain)
    try:
        _SignalInFinaliser(lambda: bool(fired))  # would raise here if it were not swallowed
        ran_on = True
    finally:
        signal.signal(signal.SIGINT, prev)
    assert fired == [signal.SIGINT] and ran_on
