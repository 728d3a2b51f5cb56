"""Where outputs may go: never onto an input, and names that cannot escape their folder;
and how they are written: whole or not at all (:func:`atomic_write`)."""

from __future__ import annotations

import os
import re
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from capper_tune.errors import InputError

__all__ = ["atomic_write", "check_output", "check_study_name", "default_storage", "storage_url",
           "write_bytes", "write_text"]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")


def check_study_name(name: str) -> str:
    """A study name: letters, digits, ``_ . -``; no path separators, no ``..``."""
    if not _NAME.match(name) or ".." in name:
        raise InputError("study name must be 1-100 of [A-Za-z0-9_.-], starting with a letter or digit", key="--study")
    return name


def check_output(path: str | Path, inputs: list[Path], flag: str) -> Path:
    """Resolve an output path; refuse one that would write into an input folder or file."""
    p = Path(path).expanduser()
    rp = p.resolve()
    for root in inputs:
        r = Path(root).resolve()
        if rp == r or r in rp.parents:
            raise InputError(f"refusing to write inside the input data folder {r}", path=p, key=flag)
    if rp.is_dir():
        raise InputError("is a directory, expected a file", path=p, key=flag)
    rp.parent.mkdir(parents=True, exist_ok=True)
    probe_writable(p.parent, p)
    return p


def probe_writable(folder: str | os.PathLike[str], target: str | os.PathLike[str] | None = None) -> None:
    """Create and remove a file in ``folder``, so that a read-only folder or a missing
    permission is reported before a long run rather than after it (as a
    :class:`~capper_tune.errors.StorageError`, exit 4). A full disk still lets an empty
    file be created; :func:`atomic_write` catches that at the write. The error names
    ``target`` (the file to be written) when given, else the folder."""
    from capper_tune.failures import from_oserror

    f = Path(folder) / f".capper-tune-probe-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        os.close(os.open(f, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except OSError as e:
        raise from_oserror(e, where=Path(target if target is not None else folder)) from None
    os.unlink(f)


def default_storage() -> str:
    """``sqlite:///studies/capper.db`` relative to the working directory."""
    return "sqlite:///studies/capper.db"


def storage_url(storage: str | None) -> str:
    """Normalise ``--storage``: an RDB URL, or a ``*.journal`` file path."""
    s = storage or default_storage()
    if s.startswith("sqlite:///"):
        db = Path(s[len("sqlite:///"):])
        db.parent.mkdir(parents=True, exist_ok=True)
    elif s.endswith(".journal"):
        Path(s).expanduser().parent.mkdir(parents=True, exist_ok=True)
    elif "://" not in s:
        raise InputError("expected an RDB URL (sqlite:///..., postgresql://...) or a *.journal file", key="--storage")
    return s


@contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Write a file whole or not at all: yields a temporary path in the same folder (a
    hidden name with the same suffix, so writers that go by the suffix, such as
    matplotlib's ``savefig``, pick the right format); once the block has written it, the
    file is flushed to disk and renamed onto ``path`` (``os.replace``, atomic on POSIX).

    If the block raises, the temporary file is removed and ``path`` is left as it was (the
    previous file, or none), never truncated. An ``OSError`` (a full disk, a read-only
    folder, a missing permission) becomes a :class:`~capper_tune.errors.StorageError`
    naming ``path`` (exit 4), or an :class:`~capper_tune.errors.InputError` when the path
    itself cannot be one.

    Example::

        with atomic_write("out/report.html") as tmp:
            tmp.write_text(html)
    """
    from capper_tune.failures import from_oserror

    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}{p.suffix}")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, p)
    except OSError as e:
        _remove(tmp)
        raise from_oserror(e, where=p) from e
    except BaseException:
        _remove(tmp)
        raise


def _remove(p: Path) -> None:
    try:
        p.unlink()
    except OSError:
        pass


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write`); returns the path."""
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return Path(path)


def write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`); returns the path."""
    return write_bytes(path, text.encode(encoding))
