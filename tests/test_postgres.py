"""Several machines: ``fit --storage postgresql://...`` against a real PostgreSQL server.

The module starts a throw-away server on loopback (Debian's ``postgresql`` package:
``initdb`` and ``pg_ctl`` from ``/usr/lib/postgresql/*/bin``; a temporary data directory,
a free port, ``listen_addresses = 127.0.0.1``, trust authentication). ``initdb`` refuses to
run as root, so as root the server runs as the ``postgres`` system user the package
creates. Two ``fit`` workers then share one study through it, as two machines would.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import optuna
import psycopg2
import pytest
from capper_tune.cli import main
from optuna.trial import TrialState

optuna.logging.set_verbosity(optuna.logging.ERROR)


def _pg_bin() -> Path:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(p.split("/")[4]))
    if found:
        return Path(found[-1]).parent
    initdb = shutil.which("initdb")
    assert initdb, "PostgreSQL server binaries not found: apt-get install -y postgresql"
    return Path(initdb).resolve().parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def pg_server() -> Iterator[dict[str, object]]:
    """A running server; yields host, port and user. Stopped and removed afterwards."""
    bindir = _pg_bin()
    data = Path(tempfile.mkdtemp(prefix="capper-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:
        pw = pwd.getpwnam("postgres")  # created by Debian's postgresql package
        os.chown(data, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    port = _free_port()
    run = lambda *cmd: subprocess.run(as_user + [str(c) for c in cmd], check=True,  # noqa: E731
                                      capture_output=True, text=True, timeout=120)
    run(bindir / "initdb", "-D", data / "db", "-A", "trust", "-U", "capper", "-E", "UTF8",
        "--no-sync")
    conf = (f"listen_addresses = '127.0.0.1'\nport = {port}\nunix_socket_directories = '{data}'\n"
            "fsync = off\nsynchronous_commit = off\nmax_connections = 200\n")
    with open(data / "db" / "postgresql.conf", "a") as f:  # a test server: speed over safety
        f.write(conf)
    run(bindir / "pg_ctl", "-D", data / "db", "-l", data / "server.log", "-w", "-t", "60", "start")
    try:
        con = psycopg2.connect(host="127.0.0.1", port=port, user="capper", dbname="postgres")
        con.autocommit = True
        con.cursor().execute("CREATE DATABASE capper")
        con.close()
        yield {"host": "127.0.0.1", "port": port, "user": "capper"}
    finally:
        run(bindir / "pg_ctl", "-D", data / "db", "-m", "fast", "-w", "stop")
        shutil.rmtree(data, ignore_errors=True)


def _url(pg: dict[str, object], db: str = "capper", driver: str = "") -> str:
    return f"postgresql{driver}://{pg['user']}@{pg['host']}:{pg['port']}/{db}"


def _capper_tune() -> str:
    exe = Path(sys.executable).with_name("capper-tune")
    assert exe.is_file(), f"console script not installed next to {sys.executable}"
    return str(exe)


def test_two_workers_share_one_postgres_study(pg_server: dict[str, object], tmp_path: Path) -> None:
    total = 80  # long enough that both workers are running before it ends (16 ended within the first worker's start-up once fits got faster)
    url = _url(pg_server)  # what a user types; the driver is the project's business
    argv = [_capper_tune(), "fit", "--trials", str(total), "--no-validate",
            "--storage", url, "--study", "pg-two-workers"]
    logs = [tmp_path / f"w{i}.err" for i in range(2)]
    procs = []
    for log in logs:
        with open(log, "wb") as err:
            procs.append(subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err))
    codes = [p.wait(timeout=600) for p in procs]
    errs = [log.read_text() for log in logs]
    assert codes == [0, 0], errs
    assert all("Traceback" not in e for e in errs), errs

    # The test reads the study back through psycopg2 explicitly (a test-side choice).
    study = optuna.load_study(study_name="pg-two-workers", storage=_url(pg_server, driver="+psycopg2"))
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    # each worker stops once `total` are complete; the other may finish the one in flight
    assert total <= len(complete) <= total + 1
    assert len(complete) == len(trials)  # no FAIL, nothing left RUNNING
    assert sorted(t.number for t in trials) == list(range(len(trials)))
    per_worker = {p.pid: sum(t.user_attrs["worker_pid"] == p.pid for t in complete) for p in procs}
    assert all(n >= 1 for n in per_worker.values()), per_worker
    assert sum(per_worker.values()) == len(complete)
    print(f"postgres, 2 workers asked for {total}: {len(complete)} COMPLETE, per worker {per_worker}")


def test_unreachable_database_exits_2(
    pg_server: dict[str, object], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    rc = main(["fit", "--trials", "2", "--no-validate", "--storage", _url(pg_server, db="no_such_db")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(lines) == 1 and "key '--storage'" in lines[0], lines
    assert "no_such_db" in lines[0], lines  # the server's own word: that database does not exist
