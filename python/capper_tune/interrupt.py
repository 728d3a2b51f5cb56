"""Ctrl-C that cannot be lost.

Python turns SIGINT into a ``KeyboardInterrupt`` raised in whatever Python code the main
thread runs at that instant. If that code is a finaliser (a ``__del__``, a weakref
callback of SQLAlchemy's connection pool, a garbage-collector callback), the exception is
only printed as "Exception ignored in ..." and the command runs on to the end, then
exits 0. Libraries that catch ``BaseException`` and carry on do the same.

So the command line installs :func:`install`'s handler: it records the request before it
raises. :func:`check`, called at the start and the end of every trial
(:func:`capper_tune.studies.tag_trial`, :class:`capper_tune.studies.TrialCounter`) and
after every sweep batch, raises the interrupt again if it was swallowed; and
:func:`capper_tune.cli.main` exits 130 whenever one was requested, whatever happened to
the exception.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any

__all__ = ["check", "install", "requested", "reset", "uninstall"]

_requested = threading.Event()
_previous: list[Any] = []


def _handler(signum: int, frame: FrameType | None) -> None:
    _requested.set()
    raise KeyboardInterrupt


def install() -> bool:
    """Install the recording SIGINT handler (main thread only); clears an earlier
    request. Returns whether it was installed."""
    _requested.clear()
    if threading.current_thread() is not threading.main_thread() or _previous:
        return False
    prev = signal.getsignal(signal.SIGINT)
    if prev == signal.SIG_IGN:  # started in the background with Ctrl-C ignored: keep that
        return False
    _previous.append(prev)
    signal.signal(signal.SIGINT, _handler)
    return True


def uninstall() -> None:
    """Restore the handler :func:`install` replaced (for callers of ``main()`` in-process)."""
    if _previous and threading.current_thread() is threading.main_thread():
        prev: Callable[..., Any] | int | None = _previous.pop()
        signal.signal(signal.SIGINT, prev if prev is not None else signal.default_int_handler)


def reset() -> None:
    """Forget an earlier request (a new command starts)."""
    _requested.clear()


def requested() -> bool:
    """Whether Ctrl-C was pressed since :func:`install`."""
    return _requested.is_set()


def check() -> None:
    """Raise ``KeyboardInterrupt`` if Ctrl-C was pressed (again, if it was swallowed)."""
    if _requested.is_set():
        raise KeyboardInterrupt
