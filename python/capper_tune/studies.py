"""optuna storages and study bookkeeping shared by fit, diagnose and sweep.

- ``sqlite:///...`` (the default, ``studies/capper.db``) for one process;
- a ``*.journal`` file for several processes on one machine (optuna's JournalStorage with
  a file backend, which takes file locks instead of SQLite's database lock);
- any RDB URL, e.g. ``postgresql://user@host/db``, for several machines.

Durability: RDB storages run optuna heartbeats, so a killed worker's RUNNING trial is
failed after the grace period and retried (RetryFailedTrialCallback). Every storage also
gets an immediate check at start: a RUNNING trial owned by a process of this host that no
longer exists is failed and its parameters are enqueued again.
"""

from __future__ import annotations

import datetime
import json
import os
import socket
import sqlite3
import time
import warnings
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy.exc
from optuna.storages import RetryFailedTrialCallback
from optuna.trial import TrialState
from sqlalchemy import event
from sqlalchemy.engine import Engine

from capper_tune import interrupt
from capper_tune.errors import InputError
from capper_tune.failures import classify, from_oserror, note_storage, redact, sqlite_file
from capper_tune.paths import check_study_name, probe_writable, storage_url

__all__ = ["HEARTBEAT_S", "TrialCounter", "close_storages", "count_trials", "make_storage", "open_storage", "open_study", "recover_stale_trials", "tag_trial"]

HEARTBEAT_S = 2
GRACE_S = 8
_HOST = socket.gethostname()
# The engines of the RDB storages opened here (see close_storages).
_ENGINES: weakref.WeakSet[Engine] = weakref.WeakSet()


@event.listens_for(Engine, "connect")
def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    """SQLite in WAL mode with synchronous=NORMAL: a commit is one WAL append, durable
    across process kills (the case that matters here), and much faster than the default
    rollback journal with a full fsync per write."""
    if isinstance(dbapi_conn, sqlite3.Connection):
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()


def make_storage(storage: str | None) -> optuna.storages.BaseStorage:
    """The optuna storage for a ``--storage`` value."""
    url = storage_url(storage)
    note_storage(url)
    if url.endswith(".journal") and "://" not in url:
        path = Path(url).expanduser()
        try:
            return optuna.storages.JournalStorage(_journal_backend(str(path)))
        except (ValueError, UnicodeDecodeError, KeyError, TypeError) as e:  # json errors are ValueErrors
            raise InputError(f"not an optuna journal file ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                             "move it away or give another --storage", path=url) from None
    check_sqlite_file(url)
    shown = redact(url)
    engine: dict[str, Any] = {"pool_pre_ping": True}  # a server restarted between writes: reconnect
    if url.startswith("sqlite"):
        engine = {"connect_args": {"timeout": 60}}
    if url.startswith("postgresql://"):
        # SQLAlchemy 2.1 defaults to psycopg 3; the project ships psycopg2
        try:
            import psycopg  # noqa: F401
        except ImportError:
            url = "postgresql+psycopg2://" + url[len("postgresql://"):]
    last: Exception | None = None
    for attempt in range(5):
        try:
            with warnings.catch_warnings():  # heartbeat API names move between optuna versions
                warnings.simplefilter("ignore")
                rdb = optuna.storages.RDBStorage(
                    url,
                    engine_kwargs=engine,
                    heartbeat_interval=HEARTBEAT_S,
                    grace_period=GRACE_S,
                    failed_trial_callback=RetryFailedTrialCallback(max_retry=3),
                )
            _ENGINES.add(rdb.engine)
            return rdb
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError) as e:
            # two workers creating optuna's tables at the same instant: the loser retries
            last = e
            time.sleep(0.2 * (attempt + 1))
        except Exception as e:  # sqlalchemy / driver errors: a bad URL or an unreachable server
            known = classify(e)  # a full disk, a read-only folder, a file that is no database
            if known is not None and not _driver_open_failure(e):
                raise known from None
            raise InputError(f"cannot open storage {shown}: {str(e).splitlines()[0]}", key="--storage") from None
    raise InputError(f"cannot open storage {shown}: {str(last).splitlines()[0]}", key="--storage")


def close_storages() -> None:
    """Close the pooled connections of every RDB storage :func:`make_storage` opened that
    is still alive. Each commit is already durable; closing the last connection to an
    SQLite file also checkpoints its write-ahead log into the file and removes the
    ``-wal`` and ``-shm`` files beside it, so the database is one file again. The CLI
    calls it before it exits (``cli.entry``); a storage used afterwards reconnects."""
    for eng in list(_ENGINES):
        eng.dispose()


def open_storage(storage: str | optuna.storages.BaseStorage | None) -> optuna.storages.BaseStorage:
    """The storage for a ``--storage`` value, to open several studies on (or the same
    study several times) with one connection and one cache of the trials read.

    optuna wraps an RDB storage in a trial cache each time a study is created or loaded
    from it (``optuna.storages.get_storage``), so every ``load_study`` on a bare
    ``RDBStorage`` reads the study's trials again; the wrapped storage returned here is
    used as it is. A journal storage already holds its trials.
    """
    if isinstance(storage, optuna.storages.BaseStorage):
        return storage
    return optuna.storages.get_storage(make_storage(storage))


def _journal_backend(path: str) -> Any:
    """optuna's journal file backend, with appends that are whole or not at all: a write
    cut short (a full disk) is cut back off the file, so the next append does not land
    after half a line, which would make the journal unreadable from there on."""
    from optuna.storages.journal import JournalFileBackend
    from optuna.storages.journal._file import get_lock_file

    class _WholeLines(JournalFileBackend):
        def append_logs(self, logs: list[dict[str, Any]]) -> None:
            data = ("\n".join(json.dumps(log, separators=(",", ":")) for log in logs) + "\n").encode("utf-8")
            with get_lock_file(self._lock):
                fd = os.open(self._file_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
                try:
                    size = os.fstat(fd).st_size
                    try:
                        view = memoryview(data)
                        while view:
                            view = view[os.write(fd, view):]
                        os.fsync(fd)
                    except BaseException:
                        os.ftruncate(fd, size)
                        raise
                finally:
                    os.close(fd)

    from capper_tune._journal_lock import JournalLock

    return _WholeLines(path, lock_obj=JournalLock(path))


_SQLITE_MAGIC = b"SQLite format 3\x00"


def check_sqlite_file(url: str) -> None:
    """Refuse, naming the file, a ``sqlite:///`` storage that exists but is not a SQLite
    database (SQLite itself would only say "file is not a database", at the first query)."""
    db = sqlite_file(url)
    if db is None:
        return
    if not db.is_file():  # SQLite would only say "unable to open database file"
        probe_writable(db.parent, db)
        return
    try:
        with open(db, "rb") as f:
            head = f.read(len(_SQLITE_MAGIC))
    except OSError as e:
        raise from_oserror(e, where=db) from None
    if head and head != _SQLITE_MAGIC:
        raise InputError("not a SQLite database; move it away or give another --storage", path=db)


def _driver_open_failure(e: BaseException) -> bool:
    """A PostgreSQL server that refuses the connection at start (a wrong database, user or
    host) is bad input, as before; a lost connection later is a storage failure."""
    from capper_tune.failures import _chain, _is_driver_error

    return any(_is_driver_error(x) for x in _chain(e))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def tag_trial(trial: optuna.trial.Trial) -> None:
    """Record which process runs a trial, for :func:`recover_stale_trials`; first, stop
    if Ctrl-C was pressed and swallowed on its way (:mod:`capper_tune.interrupt`)."""
    interrupt.check()
    trial.set_user_attr("worker_host", _HOST)
    trial.set_user_attr("worker_pid", os.getpid())


def _tag_at_start(study: optuna.Study) -> None:
    """Tag every trial this process starts in the storage write that starts it.

    optuna creates a trial in ``study.ask()`` and runs the sampler before the objective
    sees it, so a tag written by the objective leaves a window in which a killed worker
    leaves a RUNNING trial that :func:`recover_stale_trials` cannot attribute (and, on a
    journal, no heartbeat ever fails it). Here a new trial is created from a template
    carrying the tags (one insert in an RDB, one journal line), and a queued trial is
    tagged by the write right after the one that makes it RUNNING (it cannot be tagged
    before: another worker may win it).
    """
    storage = study._storage
    if getattr(storage, "_capper_tags_at_start", False):  # a storage shared by several studies
        return
    create, set_state = storage.create_new_trial, storage.set_trial_state_values

    def create_new_trial(study_id: int, template_trial: optuna.trial.FrozenTrial | None = None) -> int:
        if template_trial is None:
            template_trial = optuna.trial.create_trial(state=TrialState.RUNNING, user_attrs=_tags())
        return create(study_id, template_trial)

    def set_trial_state_values(trial_id: int, state: TrialState, values: Any = None) -> bool:
        ok = set_state(trial_id, state=state, values=values)
        if ok and state == TrialState.RUNNING:
            for k, v in _tags().items():
                storage.set_trial_user_attr(trial_id, k, v)
        return ok

    storage.create_new_trial = create_new_trial  # type: ignore[method-assign]
    storage.set_trial_state_values = set_trial_state_values  # type: ignore[method-assign]
    storage._capper_tags_at_start = True  # type: ignore[attr-defined]


def _tags() -> dict[str, Any]:
    return {"worker_host": _HOST, "worker_pid": os.getpid()}


def recover_stale_trials(study: optuna.Study) -> int:
    """Fail RUNNING trials whose worker process (on this host) is gone and re-enqueue
    their parameters. Returns how many were recovered.

    Also failed: a RUNNING trial with no worker tag and no parameters that is older than
    the grace period. Its worker lost the storage between creating it and starting it
    (a database restart), so it has no heartbeat either and would stay RUNNING for ever;
    a live worker tags its trial within milliseconds of creating it."""
    n = 0
    now = datetime.datetime.now()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        host, pid = t.user_attrs.get("worker_host"), t.user_attrs.get("worker_pid")
        orphan = (host is None and pid is None and not t.params and t.datetime_start is not None
                  and (now - t.datetime_start).total_seconds() > GRACE_S)
        if not orphan and (host != _HOST or not isinstance(pid, int) or _pid_alive(pid) and pid != os.getpid()):
            continue
        try:
            study._storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
        except Exception:  # another worker got there first
            continue
        if t.params:
            study.enqueue_trial(t.params, user_attrs={"retried_from": t.number}, skip_if_exists=False)
        n += 1
    return n


def open_study(
    storage: str | optuna.storages.BaseStorage | None,
    name: str,
    sampler: optuna.samplers.BaseSampler,
    direction: str | list[str] = "minimize",
) -> optuna.Study:
    """Create or load a study; recovers stale trials of dead local workers.

    ``storage``: a ``--storage`` value, or a storage opened before (:func:`open_storage`:
    a job that opens several studies of one storage opens it once, and the trials it has
    read stay in that storage's cache).
    """
    check_study_name(name)
    st = storage if isinstance(storage, optuna.storages.BaseStorage) else make_storage(storage)
    kw: dict[str, Any] = {"directions": direction} if isinstance(direction, list) else {"direction": direction}
    study = optuna.create_study(storage=st, study_name=name, sampler=sampler, load_if_exists=True, **kw)
    _tag_at_start(study)
    n = recover_stale_trials(study)
    if n:
        print(f"recovered {n} interrupted trial(s) of a killed worker; they will be retried")
    return study


def count_trials(study: optuna.Study, states: tuple[TrialState, ...] = (TrialState.COMPLETE,)) -> int:
    return len(study.get_trials(deepcopy=False, states=states))


class TrialCounter:
    """A callback stopping the study once ``total`` trials are complete (across all
    workers), and updating a progress bar."""

    def __init__(self, total: int, bar: Any = None, on_trial: Callable[[optuna.trial.FrozenTrial], None] | None = None):
        self.total = total
        self.bar = bar
        self.on_trial = on_trial

    def __call__(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        interrupt.check()
        done = count_trials(study)
        if self.bar is not None:
            from capper_tune.progress import advance_to

            advance_to(self.bar, min(done, self.total))
        if self.on_trial:
            self.on_trial(trial)
        if done >= self.total:
            study.stop()
