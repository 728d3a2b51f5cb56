"""Storage and output failures: exit 4, one line naming the path or URL and the cause.

Real failures, not mocks, wherever the system can make them:

- **a full disk**: a small tmpfs mounted for the test (``mount -t tmpfs -o size=...``),
  filled by the study itself or by a filler file, then grown (``remount,size=``) so the
  same command can finish the study;
- **a read-only folder**: a tmpfs mounted ``ro``;
- **a missing permission**: as root, chmod does not deny anything, so the folder is made
  immutable (``chattr +i``, EPERM); as another user it is ``chmod 555`` (EACCES);
- **a corrupt storage**: a file that is not a SQLite database (or not a journal) where the
  storage should be, also the default one the user never typed.

Mounting needs root (or passwordless sudo), as the CI runs; without it these tests fail
and say so rather than skip. The lost PostgreSQL connection is in ``test_pg_faults.py``.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import optuna
import pytest
from capper_tune.cli import main
from capper_tune.errors import InputError, StorageError
from capper_tune.failures import classify, redact
from capper_tune.paths import atomic_write, write_text
from optuna.storages import JournalStorage
from optuna.trial import TrialState

optuna.logging.set_verbosity(optuna.logging.ERROR)

COMPLETE = TrialState.COMPLETE


def _capper_tune() -> str:
    exe = Path(sys.executable).with_name("capper-tune")
    assert exe.is_file(), f"console script not installed next to {sys.executable}"
    return str(exe)


def _as_root(*cmd: str) -> None:
    pre = [] if os.geteuid() == 0 else ["sudo", "-n"]
    r = subprocess.run(pre + list(cmd), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, f"{' '.join(cmd)} failed (these tests need root or sudo -n): {r.stderr}"


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Callable[..., Path]]:
    """``tmpfs(size, ro=False)`` mounts a fresh tmpfs under tmp_path; unmounted after."""
    mounted: list[Path] = []

    def mount(size: str, ro: bool = False) -> Path:
        d = tmp_path / f"fs{len(mounted)}"
        d.mkdir()
        _as_root("mount", "-t", "tmpfs", "-o", f"size={size},mode=1777" + (",ro" if ro else ""), "tmpfs", str(d))
        mounted.append(d)
        return d

    yield mount
    for d in mounted:
        subprocess.run((["sudo", "-n"] if os.geteuid() else []) + ["umount", "-l", str(d)], capture_output=True)


def _grow(d: Path, size: str) -> None:
    _as_root("mount", "-o", f"remount,size={size}", str(d))


@pytest.fixture
def denied_dir(tmp_path: Path) -> Iterator[Path]:
    """A folder this process may not write into, whoever it runs as."""
    d = tmp_path / "denied"
    d.mkdir()
    if os.geteuid() == 0:
        subprocess.run(["chattr", "+i", str(d)], check=True, capture_output=True)
    else:
        d.chmod(0o555)
    try:
        yield d
    finally:
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(d)], capture_output=True)
        d.chmod(0o755)


DENIED = "Operation not permitted" if os.geteuid() == 0 else "Permission denied"


def _fill(d: Path, leave: int) -> Path:
    """Fill the file system of ``d`` up to ``leave`` bytes free."""
    filler = d / "filler"
    free = shutil.disk_usage(d).free
    with open(filler, "wb") as f:
        f.write(b"\0" * max(free - leave, 0))
    return filler


def _run(argv: list[str], cwd: Path) -> tuple[int, str]:
    r = subprocess.run([_capper_tune(), *argv], cwd=cwd, capture_output=True, text=True, timeout=300)
    return r.returncode, r.stderr


def _one_line(err: str) -> str:
    """The single capper-tune line of stderr (progress bars aside); no traceback."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.startswith("capper-tune:")]
    assert len(lines) == 1, err
    assert err.rstrip().endswith(lines[0]), err  # and it is the last thing said
    return lines[0]


def _trials(spec: str, name: str) -> list[optuna.trial.FrozenTrial]:
    storage: optuna.storages.BaseStorage
    if spec.endswith(".journal"):
        from optuna.storages.journal import JournalFileBackend

        storage = JournalStorage(JournalFileBackend(spec))
    else:
        storage = optuna.storages.RDBStorage(spec)
    return optuna.load_study(study_name=name, storage=storage).get_trials(deepcopy=False)


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


# ----- a full disk ---------------------------------------------------------------------


@pytest.mark.slow
def test_full_disk_default_storage_exits_4_then_the_study_finishes(tmpfs: Callable[..., Path]) -> None:
    """The issue's case: ``fit`` with its default SQLite storage on a 300 KB disk."""
    d = tmpfs("300k")
    rc, err = _run(["fit", "--trials", "12", "--no-validate"], d)
    assert rc == 4, err
    assert _one_line(err) == "capper-tune: storage failure: sqlite:///studies/capper.db: database or disk is full"
    assert not list((d / "out").rglob("*.json"))  # no report of a study that did not finish
    with sqlite3.connect(d / "studies" / "capper.db") as con:
        assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    _grow(d, "4m")  # space freed: the same command finishes the same study
    rc, err = _run(["fit", "--trials", "12", "--no-validate"], d)
    assert rc == 0, err
    trials = _trials(f"sqlite:///{d}/studies/capper.db", "fit-test-6")
    assert sum(t.state == COMPLETE for t in trials) == 12
    assert not [t for t in trials if t.state == TrialState.RUNNING]
    assert json.loads((d / "out" / "fit-test-6" / "report.json").read_text())["study"]["trials"] == 12


@pytest.mark.slow
def test_full_disk_journal_keeps_every_finished_trial(tmpfs: Callable[..., Path]) -> None:
    """A journal filling its disk mid-study: no half line is left in it, every trial it
    recorded as finished is still there, and after space is freed the study finishes."""
    d = tmpfs("1m")
    journal = d / "s.journal"
    filler = _fill(d, leave=24 * 1024)  # about a dozen trials' worth of journal
    argv = ["fit", "--trials", "60", "--no-validate", "--storage", str(journal), "--report", str(d / "r.json")]
    rc, err = _run(argv, d)
    assert rc == 4, err
    assert _one_line(err) == f"capper-tune: storage failure: {journal}: No space left on device"
    assert journal.read_bytes().endswith(b"\n")  # whole lines only
    before = {t.number: (t.params, t.value) for t in _trials(str(journal), "fit-test-6") if t.state == COMPLETE}
    assert 3 <= len(before) < 60
    filler.unlink()
    rc, err = _run(argv, d)
    assert rc == 0, err
    after = _trials(str(journal), "fit-test-6")
    assert sum(t.state == COMPLETE for t in after) == 60
    assert {n: (t.params, t.value) for t in after if (n := t.number) in before} == before


def test_full_disk_leaves_the_previous_report(tmpfs: Callable[..., Path], tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """Outputs on a full disk: the old report stays as it was, no temporary file is left,
    and the study (elsewhere) keeps its finished trials."""
    d = tmpfs("512k")
    report = d / "report.json"
    report.write_text('{"previous": true}\n')
    old = _sha(report)
    filler = _fill(d, leave=0)
    listing = sorted(os.listdir(d))
    spec = f"sqlite:///{tmp_path}/s.db"
    argv = ["fit", "--trials", "3", "--no-validate", "--storage", spec, "--report", str(report)]
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(argv) == 4
    assert _one_line(capsys.readouterr().err) == f"capper-tune: storage failure: {report}: No space left on device"
    assert _sha(report) == old and sorted(os.listdir(d)) == listing
    assert sum(t.state == COMPLETE for t in _trials(spec, "fit-test-6")) == 3
    filler.unlink()
    assert main(argv) == 0
    assert json.loads(report.read_text())["study"]["trials"] == 3


# ----- a read-only folder, a missing permission ----------------------------------------


def test_read_only_folder_exits_4_before_the_study(tmpfs: Callable[..., Path], tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    ro = tmpfs("64k", ro=True)
    monkeypatch.chdir(tmp_path)
    art = ["--artifacts", str(tmp_path / "artifacts")]  # the storage's own folder is the one refused
    cases = {
        "sqlite": (["--storage", f"sqlite:///{ro}/s.db", *art], f"{ro}/s.db"),
        "journal": (["--storage", str(ro / "s.journal"), *art], f"{ro}/s.journal"),
        # the plots' artifact store defaults to the storage's folder: it is refused first
        "artifacts": (["--storage", f"sqlite:///{ro}/s.db"], f"{ro}/artifacts"),
        "report": (["--storage", f"sqlite:///{tmp_path}/s.db", "--report", str(ro / "r.json")], f"{ro}/r.json"),
    }
    for argv, where in cases.values():
        capsys.readouterr()
        assert main(["fit", "--trials", "2", "--no-validate", *argv]) == 4
        assert _one_line(capsys.readouterr().err) == f"capper-tune: storage failure: {where}: Read-only file system"
    assert not (tmp_path / "s.db").exists()  # the report's folder was refused before the study ran


def test_missing_permission_exits_4(denied_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    art = ["--artifacts", str(tmp_path / "artifacts")]  # the storage's own folder is the one refused
    for argv, where in ((["--storage", f"sqlite:///{denied_dir}/s.db", *art], f"{denied_dir}/s.db"),
                        (["--storage", str(denied_dir / "s.journal"), *art], f"{denied_dir}/s.journal"),
                        (["--storage", f"sqlite:///{denied_dir}/s.db"], f"{denied_dir}/artifacts"),
                        (["--plots", str(denied_dir / "plots")], f"{denied_dir}/plots")):
        capsys.readouterr()
        assert main(["fit", "--trials", "2", "--no-validate", *argv]) == 4
        line = _one_line(capsys.readouterr().err)
        assert line.startswith(f"capper-tune: storage failure: {where}") and line.endswith(DENIED), line
    assert os.listdir(denied_dir) == []


def test_sweep_parquet_on_a_read_only_folder_exits_4(tmpfs: Callable[..., Path], tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    ro = tmpfs("64k", ro=True)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["sweep", "--runs", "2", "--samples", "2", "--out", str(ro / "runs.parquet")]) == 4
    assert _one_line(capsys.readouterr().err) == f"capper-tune: storage failure: {ro}/runs.parquet: Read-only file system"


# ----- a corrupt storage -----------------------------------------------------------------


@pytest.mark.parametrize("content", [b"this is not a database\n" * 200, b"SQLite format 3\x00" + bytes(range(256)) * 40])
def test_corrupt_default_storage_exits_2_naming_the_file(content: bytes, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """The user never typed --storage: the line still names the file."""
    (tmp_path / "studies").mkdir()
    db = tmp_path / "studies" / "capper.db"
    db.write_bytes(content)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["fit", "--trials", "2", "--no-validate"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("capper-tune: error: studies/capper.db: not a SQLite database"), line
    assert db.read_bytes() == content  # never modified


def test_corrupt_journal_exits_2_naming_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    j = tmp_path / "s.journal"
    j.write_bytes(b'{"op_code": 0}\n\x9c\xff not json at all\n{"x": 1}\n')
    before = j.read_bytes()
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["fit", "--trials", "2", "--no-validate", "--storage", str(j)]) == 2
    assert _one_line(capsys.readouterr().err).startswith(f"capper-tune: error: {j}: not an optuna journal file")
    assert j.read_bytes() == before


# ----- the pieces: atomic writes, the chain of a storage failure -------------------------


def test_atomic_write_leaves_the_previous_file_or_none(tmp_path: Path) -> None:
    p = tmp_path / "report.json"
    write_text(p, "old")
    with pytest.raises(RuntimeError), atomic_write(p) as tmp:
        tmp.write_text("half of the n")
        raise RuntimeError("the writer failed")
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["report.json"]
    q = tmp_path / "new.json"
    with pytest.raises(RuntimeError), atomic_write(q) as tmp:
        tmp.write_text("half")
        raise RuntimeError
    assert not q.exists() and os.listdir(tmp_path) == ["report.json"]
    with atomic_write(p) as tmp:
        assert tmp.parent == p.parent and tmp.suffix == ".json" and tmp.name.startswith(".")
        tmp.write_text("new")
    assert p.read_text() == "new" and os.listdir(tmp_path) == ["report.json"]


def test_atomic_write_maps_os_errors(tmp_path: Path) -> None:
    p = tmp_path / "plot.png"
    for code, kind in ((errno.ENOSPC, StorageError), (errno.EROFS, StorageError), (errno.EACCES, StorageError),
                       (errno.ENOENT, InputError)):
        with pytest.raises(kind) as ei, atomic_write(p):
            raise OSError(code, os.strerror(code))
        assert str(ei.value) == f"{p}: {os.strerror(code)}"
    assert os.listdir(tmp_path) == []


def test_save_figure_is_atomic(tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from capper_tune.plots import save_figure

    p = tmp_path / "pareto.png"
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    save_figure(fig, p)
    good = p.read_bytes()
    assert good.startswith(b"\x89PNG")
    fig, _ = plt.subplots()

    def half(path: Path, **_: object) -> None:  # a writer cut short half-way
        Path(path).write_bytes(good[: len(good) // 2])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    fig.savefig = half  # type: ignore[method-assign]
    with pytest.raises(StorageError, match="pareto.png: No space left on device"):
        save_figure(fig, p)
    assert p.read_bytes() == good and os.listdir(tmp_path) == ["pareto.png"]


def test_a_lost_connection_inside_optuna_is_named_without_its_password() -> None:
    """The chain optuna raises when a commit fails (its ``AssertionError: Should not
    reach.`` while handling a StorageInternalError from SQLAlchemy from the driver)."""
    import psycopg2
    import sqlalchemy.exc
    from capper_tune.failures import note_storage

    url = "postgresql://capper:s3cret@db.example:5432/capper"
    note_storage(url)
    driver = psycopg2.OperationalError("server closed the connection unexpectedly\n\tThis probably means ...")
    try:
        try:
            try:
                raise sqlalchemy.exc.OperationalError("UPDATE trials ...", {}, driver) from driver
            except sqlalchemy.exc.OperationalError as e:
                raise optuna.exceptions.StorageInternalError("An exception is raised during the commit.") from e
        except optuna.exceptions.StorageInternalError:
            raise AssertionError("Should not reach.")  # noqa: B904 - as optuna does
    except AssertionError as e:
        known = classify(e)
    assert isinstance(known, StorageError)
    assert str(known) == "postgresql://capper:***@db.example:5432/capper: server closed the connection unexpectedly"
    assert "s3cret" not in redact(url) and classify(ValueError("x")) is None
