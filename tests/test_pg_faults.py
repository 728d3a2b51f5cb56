"""PostgreSQL faults, against a real server (started as in ``test_postgres.py``):

- a worker killed with -9 mid-trial while another works the same study: its RUNNING trial
  is failed through optuna's heartbeats (the other worker sees it stale after the grace
  period) and retried once, with the same parameters, by RetryFailedTrialCallback;
- the server restarted mid-study: the worker either carries on (the pool reconnects) or
  stops with exit 4 and one line naming the URL; the same command then finishes the study.

Either way no finished trial is lost or changed, and none is duplicated.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import optuna
import psycopg2
import pytest
from capper_tune.identify.fit import FIT_PARAMS
from capper_tune.studies import GRACE_S
from optuna.trial import FrozenTrial, TrialState
from test_postgres import _capper_tune, _free_port, _pg_bin

optuna.logging.set_verbosity(optuna.logging.ERROR)
COMPLETE, RUNNING, FAIL = TrialState.COMPLETE, TrialState.RUNNING, TrialState.FAIL


@pytest.fixture(scope="module")
def pg() -> Iterator[dict[str, object]]:
    """A running server of our own (it gets restarted); yields its URL and a restart()."""
    import pwd

    bindir = _pg_bin()
    data = Path(tempfile.mkdtemp(prefix="capper-pgf-"))
    as_user: list[str] = []
    if os.geteuid() == 0:
        pw = pwd.getpwnam("postgres")
        os.chown(data, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    port = _free_port()

    def run(*cmd: object) -> None:
        subprocess.run(as_user + [str(c) for c in cmd], check=True, capture_output=True, text=True, timeout=120)

    run(bindir / "initdb", "-D", data / "db", "-A", "trust", "-U", "capper", "-E", "UTF8", "--no-sync")
    with open(data / "db" / "postgresql.conf", "a") as f:
        f.write(f"listen_addresses = '127.0.0.1'\nport = {port}\nunix_socket_directories = '{data}'\n"
                "fsync = off\nmax_connections = 100\n")
    ctl = [bindir / "pg_ctl", "-D", data / "db", "-l", data / "server.log", "-w", "-t", "60"]
    run(*ctl, "start")
    try:
        con = psycopg2.connect(host="127.0.0.1", port=port, user="capper", dbname="postgres")
        con.autocommit = True
        for db in ("kill9", "restart"):
            con.cursor().execute(f"CREATE DATABASE {db}")
        con.close()
        yield {"url": lambda db: f"postgresql://capper@127.0.0.1:{port}/{db}",
               "restart": lambda: run(*ctl, "-m", "fast", "restart")}
    finally:
        subprocess.run(as_user + [str(bindir / "pg_ctl"), "-D", str(data / "db"), "-m", "immediate", "-w", "stop"],
                       capture_output=True, timeout=120)
        shutil.rmtree(data, ignore_errors=True)


def _trials(url: str, name: str) -> list[FrozenTrial]:
    st = optuna.storages.RDBStorage(url.replace("postgresql://", "postgresql+psycopg2://"))
    try:
        return optuna.load_study(study_name=name, storage=st).get_trials(deepcopy=True)
    except KeyError:
        return []
    finally:
        st.engine.dispose()


def _start(argv: list[str], cwd: Path, log: str) -> subprocess.Popen[bytes]:
    with open(cwd / log, "wb") as err:
        return subprocess.Popen(argv, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err)


def _wait_complete(url: str, name: str, n: int, procs: list[subprocess.Popen[bytes]], timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while sum(t.state == COMPLETE for t in _trials(url, name)) < n:
        assert all(p.poll() is None for p in procs), "a worker ended early"
        assert time.monotonic() < deadline, "too slow"
        time.sleep(0.1)


def _kept(before: list[FrozenTrial], after: list[FrozenTrial], one_worker: bool) -> None:
    """Every trial finished before the fault is there, unchanged; nothing recorded twice:
    trial numbers and ids are unique, and with one worker no parameters were run twice.
    (Two workers of one seeded Sobol stage may draw the same point at the same instant, a
    known property of optuna's QMCSampler under concurrency, and the retry of a killed
    trial then repeats it too: two trials, not one trial stored twice.)"""
    by = {t.number: t for t in after}
    for t in before:
        if t.state == COMPLETE:
            assert by[t.number].state == COMPLETE
            assert by[t.number].params == t.params and by[t.number].value == t.value
    assert sorted(by) == list(range(len(after)))
    assert len({t._trial_id for t in after}) == len(after)
    if one_worker:
        complete = [t for t in after if t.state == COMPLETE]
        assert len({tuple(sorted(t.params.items())) for t in complete}) == len(complete)


@pytest.mark.slow
def test_worker_killed_mid_trial_is_retried_through_heartbeats(pg: dict, tmp_path: Path) -> None:
    # enough trials that b runs on well past the grace period after a dies: 90 left b
    # 7.4 s on a quiet machine (the premise below failed); 400 give it about 30 s
    url, name, total = pg["url"]("kill9"), "pg-kill9", 400
    argv = [_capper_tune(), "fit", "--trials", str(total), "--no-validate", "--storage", url, "--study", name]
    a = _start(argv, tmp_path, "a.err")
    _wait_complete(url, name, 3, [a])
    b = _start(argv, tmp_path, "b.err")  # already running when a dies: no pid check helps it
    _wait_complete(url, name, 1, [a, b])
    while True:  # stop a inside one of its trials, tagged and with all its parameters
        assert a.poll() is None and b.poll() is None
        os.kill(a.pid, signal.SIGSTOP)
        before = _trials(url, name)
        mine = [t for t in before if t.state == RUNNING and t.user_attrs.get("worker_pid") == a.pid]
        if len(mine) == 1 and set(mine[0].params) == set(FIT_PARAMS) and any(
                t.user_attrs.get("worker_pid") == b.pid for t in before):
            break
        os.kill(a.pid, signal.SIGCONT)
        time.sleep(0.02)
    os.kill(a.pid, signal.SIGKILL)
    killed_at = time.monotonic()
    assert a.wait(timeout=30) == -signal.SIGKILL
    assert b.wait(timeout=600) == 0, (tmp_path / "b.err").read_text()
    assert "Traceback" not in (tmp_path / "b.err").read_text()
    assert time.monotonic() - killed_at > GRACE_S  # b outlived the grace period
    after = _trials(url, name)
    (stale,) = mine
    by = {t.number: t for t in after}
    assert by[stale.number].state == FAIL  # failed as stale, by b's heartbeat check
    retries = [t for t in after if t.system_attrs.get("failed_trial") == stale.number]
    assert len(retries) == 1 and retries[0].params == stale.params and retries[0].state == COMPLETE
    assert retries[0].user_attrs["worker_pid"] == b.pid
    _kept(before, after, one_worker=False)
    assert total <= sum(t.state == COMPLETE for t in after) <= total + 1
    assert [t.number for t in after if t.state != COMPLETE] == [stale.number]


@pytest.mark.slow
def test_server_restarted_mid_study_loses_nothing(pg: dict, tmp_path: Path) -> None:
    url, name, total = pg["url"]("restart"), "pg-restart", 40
    argv = [_capper_tune(), "fit", "--trials", str(total), "--no-validate", "--storage", url, "--study", name]
    w = _start(argv, tmp_path, "w.err")
    _wait_complete(url, name, 5, [w])
    before = _trials(url, name)
    pg["restart"]()
    restarted = time.monotonic()
    rc = w.wait(timeout=600)
    err = (tmp_path / "w.err").read_text()
    assert "Traceback" not in err, err
    if rc == 4:  # stopped cleanly: one line, naming the URL
        lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.startswith("capper-tune:")]
        assert len(lines) == 1 and lines[0].startswith(f"capper-tune: storage failure: {url}: "), err
    else:
        assert rc == 0, err  # or it reconnected and finished
    print(f"worker after the restart: exit {rc}: {err.strip().splitlines()[-1] if err.strip() else ''}")
    # A trial created just before the restart and never started has no tag and no heartbeat;
    # the next run fails it once it is older than the grace period (recover_stale_trials).
    time.sleep(max(0.0, GRACE_S + 1 - (time.monotonic() - restarted)))
    r = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    after = _trials(url, name)
    _kept(before, after, one_worker=True)
    assert total <= sum(t.state == COMPLETE for t in after) <= total + 1
    assert not [t for t in after if t.state == RUNNING]
