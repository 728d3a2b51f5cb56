"""Storage and output failures, told apart from bad input, in one line each.

A full disk, a read-only folder, a missing permission or a lost database connection can
surface anywhere: in an output write, in SQLite, in optuna's journal file, in PostgreSQL's
driver, and often wrapped by SQLAlchemy and optuna (``StorageInternalError``, or optuna's
own ``AssertionError: Should not reach.`` raised while it handles a failed commit).
:func:`classify` walks an exception's chain (``__cause__`` and ``__context__``) down to the
system's or the database's own word and returns

- a :class:`~capper_tune.errors.StorageError` (exit 4) naming the file or the storage URL
  (password removed) and the cause, or
- an :class:`~capper_tune.errors.InputError` (exit 2) for a path that cannot be one (a
  missing parent that cannot be created, a directory given as a file) and for a storage
  file that is not a SQLite database, naming that file, or
- ``None``: not a storage or output failure.

The storages a process opened are recorded by :func:`note_storage` so that a database
error, which does not know its URL, can be named.
"""

from __future__ import annotations

import errno
import os
import re
import sqlite3
from collections.abc import Iterator
from pathlib import Path

from capper_tune.errors import CapperError, InputError, StorageError

__all__ = ["classify", "from_oserror", "note_storage", "opened_storages", "redact", "sqlite_file"]

_OPENED: list[str] = []

#: errnos that say the path itself is wrong (bad input, exit 2); every other OSError on an
#: output or a storage is the environment's refusal (exit 4)
_BAD_PATH = {errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG, errno.ELOOP, errno.EINVAL}

#: SQLite's messages for a file that is not (or no longer) a database
_CORRUPT = ("file is not a database", "database disk image is malformed", "not a database")

_ERRNO_IN_TEXT = re.compile(r"\[errno (\d+)\]", re.IGNORECASE)


def redact(url: str) -> str:
    """A storage URL without its password (``postgresql://u:***@h/db``); paths unchanged."""
    if "://" not in url or "@" not in url:
        return url
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # not a URL SQLAlchemy parses: drop everything between :// and @
        head, rest = url.split("://", 1)
        return f"{head}://***@{rest.rsplit('@', 1)[1]}"


def note_storage(url: str) -> None:
    """Record a storage this process opened (the last one names a database failure)."""
    if url in _OPENED:
        _OPENED.remove(url)
    _OPENED.append(url)


def opened_storages() -> list[str]:
    return list(_OPENED)


def sqlite_file(url: str) -> Path | None:
    """The database file of a ``sqlite:///`` URL (None for other URLs and for memory)."""
    for prefix in ("sqlite:///", "sqlite+pysqlite:///"):
        if url.startswith(prefix):
            rest = url[len(prefix):].split("?", 1)[0]
            return Path(rest) if rest and rest != ":memory:" else None
    return None


def _where_storage() -> str:
    return redact(_OPENED[-1]) if _OPENED else "the study storage"


def _chain(e: BaseException) -> Iterator[BaseException]:
    seen: set[int] = set()
    todo: list[BaseException] = [e]
    while todo:
        x = todo.pop(0)
        if id(x) in seen:
            continue
        seen.add(id(x))
        yield x
        todo += [y for y in (x.__cause__, x.__context__) if y is not None]


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0].strip() if text else type(e).__name__


def _errno_of(e: OSError) -> int | None:
    if e.errno is not None:
        return e.errno
    m = _ERRNO_IN_TEXT.search(str(e))  # pyarrow: "... Detail: [errno 28] No space left on device"
    return int(m.group(1)) if m else None


def from_oserror(e: OSError, where: str | os.PathLike[str] | None = None) -> CapperError:
    """The error for an OSError on an output or a storage at ``where`` (default: the
    error's own file name)."""
    code = _errno_of(e)
    path = where if where is not None else (e.filename or "")
    cause = os.strerror(code) if code is not None and not e.strerror else (e.strerror or _first_line(e))
    if code in _BAD_PATH:
        return InputError(cause, path=path or None)
    if code == errno.ENOSPC and where is not None and e.filename and os.fspath(e.filename) != os.fspath(where):
        cause = f"{cause} (writing {e.filename})"
    return StorageError(path or _where_storage(), cause)


def _is_driver_error(x: BaseException) -> bool:
    """An error of a PostgreSQL driver (psycopg2, psycopg 3), told by its module."""
    mod = type(x).__module__ or ""
    return mod.split(".")[0] in ("psycopg2", "psycopg")


def _sqlite(x: sqlite3.Error) -> CapperError:
    msg = _first_line(x)
    url = next((u for u in reversed(_OPENED) if sqlite_file(u) is not None), None)
    if any(c in msg.lower() for c in _CORRUPT):
        f = sqlite_file(url) if url else None
        return InputError(f"not a SQLite database ({msg}); move it away or give another --storage",
                          path=f, key=None if f else "--storage")
    return StorageError(redact(url) if url else _where_storage(), msg)


def classify(e: BaseException) -> CapperError | None:
    """The storage or output failure inside ``e``'s chain, or None (see the module doc)."""
    chain = list(_chain(e))
    for x in chain:  # already ours
        if isinstance(x, StorageError | InputError):
            return x
    for x in chain:  # the system's or the database's own word first
        if isinstance(x, sqlite3.Error):
            return _sqlite(x)
        if _is_driver_error(x):
            return StorageError(_where_storage(), _first_line(x))
        if isinstance(x, OSError) and not isinstance(x, BrokenPipeError):
            return from_oserror(x)
    try:
        import optuna
        import sqlalchemy.exc
    except ImportError:  # pragma: no cover - both are dependencies
        return None
    for x in chain:  # then the wrappers, when they hold nothing more precise
        if isinstance(x, sqlalchemy.exc.OperationalError | sqlalchemy.exc.InterfaceError
                      | sqlalchemy.exc.DisconnectionError | optuna.exceptions.StorageInternalError):
            return StorageError(_where_storage(), _first_line(x))
    return None
