"""The journal storage's write lock, freed at once when the worker holding it is killed.

optuna's default lock for a journal file is a symbolic link ``<journal>.lock``, made for
file systems without working ``fcntl`` locks (NFS). A worker killed while it holds it
(during an append) leaves the link behind, and every other worker waits out the 30 s
grace period before breaking it.

:class:`JournalLock` keeps that link, so plain optuna processes (``optuna-dashboard
x.journal``, a script) still exclude and are excluded exactly as before, and adds two
things for capper-tune's own processes:

- an exclusive ``flock`` on ``<journal>.flock`` taken first. The kernel drops it when its
  holder dies, so while a process holds it no *live* capper-tune process holds the link;
- an owner file ``<journal>.lock.owner`` written right after the link is made: host, pid
  and the link's inode and ctime. Holding the flock, a process that finds a link whose
  owner file names this very link (same inode and ctime) and a dead pid on this host
  removes it at once, instead of after 30 s. A link without a matching owner file (a
  foreign optuna process, or a capper-tune process killed in the microseconds between
  making the link and writing its owner file) is left to optuna's grace period.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket

from optuna.storages.journal import JournalFileSymlinkLock
from optuna.storages.journal._file import BaseJournalFileLock

__all__ = ["JournalLock"]

_HOST = socket.gethostname()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class JournalLock(BaseJournalFileLock):
    """optuna's symlink lock on ``path``, plus a flock and an owner file (module docstring)."""

    def __init__(self, path: str):
        self._link = JournalFileSymlinkLock(path)
        self._link_path = path + ".lock"
        self._flock_path = path + ".flock"
        self._owner_path = path + ".lock.owner"
        self._fd: int | None = None

    def acquire(self) -> bool:
        fd = os.open(self._flock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            self._break_dead_owner()
            self._link.acquire()
            try:
                st = os.lstat(self._link_path)
                tmp = f"{self._owner_path}.{os.getpid()}"
                with open(tmp, "w") as f:
                    json.dump({"host": _HOST, "pid": os.getpid(), "ino": st.st_ino, "ctime_ns": st.st_ctime_ns}, f)
                os.replace(tmp, self._owner_path)
            except BaseException:
                self._link.release()
                raise
        except BaseException:
            os.close(fd)  # closing the descriptor drops the flock
            raise
        self._fd = fd
        return True

    def release(self) -> None:
        try:
            try:
                os.unlink(self._owner_path)
            except FileNotFoundError:
                pass
            self._link.release()
        finally:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    def _break_dead_owner(self) -> None:
        """Holding the flock: remove a link left by a dead capper-tune process (or by this one:
        a thread holding the link holds the flock too, so a link of this pid is stale)."""
        try:
            st = os.lstat(self._link_path)
            with open(self._owner_path) as f:
                owner = json.load(f)
        except (OSError, ValueError):
            return
        same_link = (owner.get("ino"), owner.get("ctime_ns")) == (st.st_ino, st.st_ctime_ns)
        if same_link and owner.get("host") == _HOST and isinstance(owner.get("pid"), int) and (owner["pid"] == os.getpid() or not _alive(owner["pid"])):
            try:
                os.unlink(self._link_path)
                os.unlink(self._owner_path)
            except FileNotFoundError:
                pass
