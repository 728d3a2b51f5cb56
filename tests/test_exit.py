"""The CLI's exit (``cli.entry``): it closes the storages' connections and freezes gc
before the interpreter's teardown. What a command wrote must be whole and in its files:
the SQLite database one file again (its write-ahead log checkpointed, no ``-wal`` left
beside it), the report, and every line it printed through a pipe."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

from capper_tune import studies
from test_cli_commands import _env  # the checkout under test on PYTHONPATH, Agg


def test_a_command_leaves_its_sqlite_file_whole(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    p = subprocess.run([sys.executable, "-m", "capper_tune.cli", "fit", "--test", "6", "--trials", "3",
                        "--storage", f"sqlite:///{db}", "--report", str(tmp_path / "r.json"), "--plots", str(tmp_path / "p"),
                        "--artifacts", str(tmp_path / "a")], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    # the log is checkpointed into the file and removed: the database is this one file
    assert not (tmp_path / "s.db-wal").exists()
    assert not (tmp_path / "s.db-shm").exists()
    con = sqlite3.connect(db)
    try:
        states = [r[0] for r in con.execute("SELECT state FROM trials")]
    finally:
        con.close()
    assert states == ["COMPLETE"] * 3
    assert json.loads((tmp_path / "r.json").read_text())["fitted"]
    # stdout reached the pipe to its last line
    assert p.stdout.rstrip().splitlines()[-1].startswith("wrote study note: 'fit-test-6'")


def test_close_storages_closes_and_a_storage_reconnects(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    st = studies.make_storage(f"sqlite:///{db}")
    sid = st.create_new_study([studies.optuna.study.StudyDirection.MINIMIZE], "x")
    assert (tmp_path / "s.db-wal").exists()  # WAL mode, a connection open
    studies.close_storages()
    assert not (tmp_path / "s.db-wal").exists()
    assert st.get_study_name_from_id(sid) == "x"  # the pool opens a new connection
