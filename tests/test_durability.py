"""Killed and interrupted runs, and concurrent workers on one machine.

- ``kill -9`` of a ``fit`` mid-study (SQLite and a journal file), then the same command
  again: the study ends with exactly ``--trials`` COMPLETE trials, every trial completed
  before the kill is still there unchanged, nothing is duplicated, and the trial that was
  RUNNING when the worker died is FAILed and retried with the same parameters.
- Ctrl-C: exit 130, the study intact, and the same command finishes it.
- Four processes on one study through a ``*.journal`` file: all exit 0, no locking
  failures, every trial recorded.
- ``kill -9`` of a ``sweep`` between checkpoints, then the same command: the parts written
  before the kill are kept as they are, and the study ends with one trial per recipe.

The worker is stopped (SIGSTOP) before the kill so the test knows the state it kills: a
RUNNING trial that already carries its worker tag and its parameters.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import optuna
import pandas as pd
import pytest
from capper_tune.identify.fit import FIT_PARAMS
from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend
from optuna.trial import FrozenTrial, TrialState

optuna.logging.set_verbosity(optuna.logging.ERROR)

TRIALS = 40  # enough that a worker is still running when the poll catches it mid-trial (16 ended first once the core ran the twin in lanes)
STUDY = "durable"
COMPLETE, RUNNING, FAIL = TrialState.COMPLETE, TrialState.RUNNING, TrialState.FAIL


def _capper_tune() -> str:
    exe = Path(sys.executable).with_name("capper-tune")
    assert exe.is_file(), f"console script not installed next to {sys.executable}"
    return str(exe)


def _reader(spec: str) -> Callable[[], list[FrozenTrial]]:
    """A function returning the study's trials (empty until the worker has created it).

    The storage is opened only once the worker's study exists, so the reader never races
    the worker in creating the schema."""
    journal = spec.endswith(".journal") and "://" not in spec
    storages: list[optuna.storages.BaseStorage] = []

    def exists() -> bool:
        if journal:
            return Path(spec).is_file() and Path(spec).stat().st_size > 0
        db = Path(spec.removeprefix("sqlite:///"))
        if not db.is_file():
            return False
        try:
            with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10) as con:
                return con.execute("SELECT count(*) FROM studies").fetchone()[0] > 0
        except sqlite3.OperationalError:  # the schema is not there yet
            return False

    def read() -> list[FrozenTrial]:
        if not storages:
            if not exists():
                return []
            storages.append(JournalStorage(JournalFileBackend(spec)) if journal
                            else optuna.storages.RDBStorage(spec))
        try:
            return optuna.load_study(study_name=STUDY, storage=storages[0]).get_trials(deepcopy=True)
        except KeyError:
            return []

    return read


def _fit(spec: str | None, trials: int = TRIALS, seed: int = 0) -> list[str]:
    argv = [_capper_tune(), "fit", "--trials", str(trials), "--no-validate", "--study", STUDY]
    argv += ["--seed", str(seed)]
    return argv + (["--storage", spec] if spec else [])


def _default_sigint() -> None:
    # A parent that ignores SIGINT (nohup, some CI runners) would make the child ignore it too.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(argv: list[str], cwd: Path, log: str) -> subprocess.Popen[bytes]:
    with open(cwd / log, "wb") as err:
        return subprocess.Popen(argv, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err,
                                preexec_fn=_default_sigint)


def _journal_lock(spec: str) -> Path | None:
    """The lock optuna's journal file backend holds while it appends (a symlink)."""
    return Path(spec + ".lock") if spec.endswith(".journal") and "://" not in spec else None


def _freeze_mid_trial(p: subprocess.Popen[bytes], read: Callable[[], list[FrozenTrial]],
                      lock: Path | None = None, min_complete: int = 3,
                      timeout: float = 180.0) -> list[FrozenTrial]:
    """Poll until ``min_complete`` trials are COMPLETE, then SIGSTOP the worker at a moment
    when its RUNNING trial is tagged with its pid and has all its parameters, and it does not
    hold the journal's lock (``lock``). Returns the trials as stored while it is stopped.

    A worker killed inside the journal lock leaves the lock behind, and the next worker waits
    out optuna's 30 s grace period before breaking it: correct, but slow for a test."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert p.poll() is None, f"the worker ended early (exit {p.returncode})"
        if sum(t.state == COMPLETE for t in read()) >= min_complete:
            os.kill(p.pid, signal.SIGSTOP)
            trials = read()
            running = [t for t in trials if t.state == RUNNING]
            if (len(running) == 1 and running[0].user_attrs.get("worker_pid") == p.pid
                    and set(running[0].params) == set(FIT_PARAMS)
                    and not (lock and os.path.lexists(lock))):
                return trials
            os.kill(p.pid, signal.SIGCONT)
        time.sleep(0.02)
    p.kill()
    raise AssertionError("no mid-trial moment found before the timeout")


def _key(t: FrozenTrial) -> tuple[tuple[str, float], ...]:
    return tuple(sorted(t.params.items()))


def _check_resumed(before: list[FrozenTrial], after: list[FrozenTrial], total: int) -> FrozenTrial:
    """The invariants of a study resumed after its worker died in one trial. Returns the
    retried copy of the stale trial."""
    done_before = {t.number: t for t in before if t.state == COMPLETE}
    (stale,) = [t for t in before if t.state == RUNNING]
    by_number = {t.number: t for t in after}
    assert len(by_number) == len(after)  # trial numbers are unique
    complete = [t for t in after if t.state == COMPLETE]
    assert len(complete) == total  # one worker: exactly --trials, no overshoot
    # nothing completed before the kill was lost or changed
    for n, t in done_before.items():
        assert by_number[n].state == COMPLETE
        assert by_number[n].params == t.params and by_number[n].value == t.value
    # the stale trial is FAILed (not left RUNNING) and retried exactly once, same parameters
    assert by_number[stale.number].state == FAIL
    retries = [t for t in complete if t.user_attrs.get("retried_from") == stale.number]
    assert len(retries) == 1
    assert retries[0].params == stale.params
    # no duplicates, and nothing else failed or left behind
    assert len({_key(t) for t in complete}) == len(complete)
    assert [t.number for t in after if t.state != COMPLETE] == [stale.number]
    assert len(after) == total + 1
    return retries[0]


@pytest.mark.parametrize("kind", ["sqlite", "journal"])
def test_kill_9_then_same_command_finishes_the_study(kind: str, tmp_path: Path) -> None:
    spec = f"sqlite:///{tmp_path}/studies/s.db" if kind == "sqlite" else str(tmp_path / "s.journal")
    argv = _fit(spec)
    p = _start(argv, tmp_path, "first.err")
    before = _freeze_mid_trial(p, _reader(spec), _journal_lock(spec))
    os.kill(p.pid, signal.SIGKILL)
    assert p.wait(timeout=30) == -signal.SIGKILL
    n_before = sum(t.state == COMPLETE for t in before)
    assert 3 <= n_before < TRIALS

    r = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    after = _reader(spec)()
    retry = _check_resumed(before, after, TRIALS)
    assert retry.user_attrs["worker_pid"] not in (None, p.pid)  # run by the new worker


def test_ctrl_c_exits_130_and_leaves_the_study_intact(tmp_path: Path) -> None:
    argv = _fit(None)  # the default storage, sqlite:///studies/capper.db under the CWD
    spec = f"sqlite:///{tmp_path}/studies/capper.db"
    p = _start(argv, tmp_path, "first.err")
    before = _freeze_mid_trial(p, _reader(spec))
    os.kill(p.pid, signal.SIGCONT)
    os.kill(p.pid, signal.SIGINT)  # Ctrl-C, sent to a running worker as a terminal would
    assert p.wait(timeout=60) == 130
    err = (tmp_path / "first.err").read_text()
    assert err.strip().splitlines()[-1] == "capper-tune: interrupted; stored results are intact"
    assert "Traceback" not in err
    mid = _reader(spec)()
    done_before = {t.number: t for t in before if t.state == COMPLETE}
    (interrupted,) = [t for t in before if t.state == RUNNING]
    kept = {t.number: (t.state, t.params, t.value) for t in mid if t.number in done_before}
    assert kept == {n: (COMPLETE, t.params, t.value) for n, t in done_before.items()}
    # Where the interrupt lands decides how the trial in progress is left: closed by the
    # worker (FAIL; or COMPLETE if its result was being stored), or RUNNING when the store
    # itself was interrupted, for the next run to recover. No other trial is in flight.
    assert [t.number for t in mid if t.state == RUNNING] in ([], [interrupted.number])
    assert max(t.number for t in mid) == interrupted.number

    r = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    after = _reader(spec)()
    assert sum(t.state == COMPLETE for t in after) == TRIALS
    assert not [t for t in after if t.state == RUNNING]
    kept = {t.number: (t.state, t.params, t.value) for t in after if t.number in done_before}
    assert kept == {n: (COMPLETE, t.params, t.value) for n, t in done_before.items()}


def test_four_processes_share_one_journal_study(tmp_path: Path) -> None:
    spec = str(tmp_path / "shared.journal")
    total = 60  # long enough for the four to overlap despite their different start-up times
    argv = _fit(spec, trials=total)
    procs = [_start(argv, tmp_path, f"w{i}.err") for i in range(4)]
    codes = [p.wait(timeout=600) for p in procs]
    errs = [(tmp_path / f"w{i}.err").read_text() for i in range(4)]
    assert codes == [0, 0, 0, 0], errs
    for e in errs:
        assert "Traceback" not in e and "locked" not in e.lower(), e
    trials = _reader(spec)()
    complete = [t for t in trials if t.state == COMPLETE]
    # Each worker stops once the study holds `total`; the other three may each finish the
    # trial they had in flight, so the study can hold up to total + 3.
    assert total <= len(complete) <= total + 3
    assert len(complete) == len(trials)  # no FAIL, nothing left RUNNING
    assert sorted(t.number for t in trials) == list(range(len(trials)))
    pids = {t.user_attrs["worker_pid"] for t in complete}
    assert pids <= {p.pid for p in procs}
    assert len(pids) >= 2  # they really worked the study together
    per_worker = {p.pid: sum(t.user_attrs["worker_pid"] == p.pid for t in complete) for p in procs}
    print(f"journal, 4 workers asked for {total}: {len(complete)} COMPLETE, per worker {per_worker}")


# ----- sweep: kill -9 between checkpoints ------------------------------------------------

RECIPES, SAMPLES, BATCH = 96, 8, 64  # 8 recipes per checkpoint part, 12 parts


def test_kill_9_sweep_then_same_command_finishes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A sweep killed after some checkpoint parts: the same command keeps those parts as
    they are, runs the rest, and the study ends with one trial per recipe; every trial it
    held before the kill is unchanged."""
    from capper_tune.cli import main
    from capper_tune.sweep.spec import DEFAULT_SPEC

    spec = tmp_path / "spec.toml"
    lines = []
    for ln in DEFAULT_SPEC.read_text().splitlines():
        key = ln.split("=")[0].strip()
        value = {"recipes": RECIPES, "samples": SAMPLES, "batch_runs": BATCH}.get(key)
        lines.append(f"{key} = {value}" if value is not None else ln)
    spec.write_text("\n".join(lines) + "\n")
    journal = str(tmp_path / "s.journal")
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "--trials", "3", "--no-validate", "--storage", journal]) == 0  # the twin

    argv = [_capper_tune(), "sweep", "--spec", str(spec), "--storage", journal]
    p = _start(argv, tmp_path, "sweep.err")
    parts_glob = "out/sweep-*/runs.parquet.parts/*/part-*.parquet"
    deadline = time.monotonic() + 300
    lock = _journal_lock(journal)
    while True:  # at least 3 parts on disk, and the sweep not inside the journal's lock
        assert p.poll() is None, (tmp_path / "sweep.err").read_text()
        assert time.monotonic() < deadline, "no checkpoint parts before the timeout"
        if len(list(tmp_path.glob(parts_glob))) >= 3:
            os.kill(p.pid, signal.SIGSTOP)
            if lock is not None and not os.path.lexists(lock):
                break
            os.kill(p.pid, signal.SIGCONT)
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)
    assert p.wait(timeout=30) == -signal.SIGKILL
    parts_before = {q: (q.stat().st_mtime_ns, q.read_bytes()) for q in tmp_path.glob(parts_glob)}
    assert 3 <= len(parts_before) < RECIPES * SAMPLES // BATCH  # killed mid-sweep
    storage = JournalStorage(JournalFileBackend(journal))
    name = next(n for n in optuna.get_all_study_names(storage) if n.startswith("sweep-"))

    def by_recipe() -> dict[int, list[FrozenTrial]]:
        out: dict[int, list[FrozenTrial]] = {}
        for t in optuna.load_study(study_name=name, storage=storage).get_trials(deepcopy=False):
            out.setdefault(t.user_attrs["sweep"]["recipe"], []).append(t)
        return out

    before = by_recipe()

    assert main(["sweep", "--spec", str(spec), "--storage", journal]) == 0
    after = by_recipe()
    assert sorted(after) == list(range(RECIPES))  # one trial per recipe, none twice
    assert all(len(ts) == 1 and ts[0].state == COMPLETE for ts in after.values())
    for r, (t,) in before.items():
        assert after[r][0].values == t.values and after[r][0].params == t.params
    for q, (mtime, data) in parts_before.items():  # kept, not recomputed
        assert q.stat().st_mtime_ns == mtime and q.read_bytes() == data
    runs = pd.read_parquet(next(tmp_path.glob("out/sweep-*/runs.parquet")))
    assert len(runs) == RECIPES * SAMPLES
    assert not runs.duplicated(["recipe", "sample"]).any()
