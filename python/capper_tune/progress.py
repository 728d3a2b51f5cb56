"""Progress bars: live on a terminal, a few plain lines on anything else.

Every progress bar of the package (fit, diagnose, sweep, aligning the tests) goes through
:func:`progress_bar`, built on tqdm's own options:

- on a terminal, tqdm's defaults: a live bar redrawn in place;
- on a stream that is not a terminal (a log file, a pipe, CI): one line when the bar
  starts, at most one line every :data:`LOG_INTERVAL_S` seconds (``mininterval``, with
  ``miniters=1`` so tqdm's monitor thread never forces extra refreshes), and one line at
  the end (``leave=True``). Each update ends with a newline instead of tqdm's carriage
  return, so a log holds whole lines and no redraw.

Update a bar with :func:`advance_to` (``update``), never ``refresh``: a forced refresh
ignores ``mininterval``.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import IO, Any, TypeVar

from tqdm import tqdm

__all__ = ["LOG_INTERVAL_S", "advance_to", "progress_bar"]

#: seconds between two progress lines on a stream that is not a terminal
LOG_INTERVAL_S = 10.0

T = TypeVar("T")


class _Lines:
    """A text stream for tqdm that writes each status as one line: tqdm prefixes a redraw
    with ``\\r`` and clears a bar with blanks; here a status becomes ``status\\n`` and a
    blank write nothing."""

    def __init__(self, stream: IO[str]):
        self.stream = stream

    def write(self, s: str) -> int:
        text = s.replace("\r", "").rstrip()
        if text:
            self.stream.write(text + "\n")
        return len(s)

    def flush(self) -> None:
        self.stream.flush()


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or an odd stream
        return False


def progress_bar(iterable: Iterable[T] | None = None, *, total: int | None = None, desc: str = "", unit: str = "it",
                 initial: int = 0, enabled: bool = True, leave: bool = True, file: IO[str] | None = None) -> tqdm[T]:
    """A tqdm bar on ``file`` (default ``sys.stderr``): live on a terminal, otherwise at most
    a line every :data:`LOG_INTERVAL_S` s plus a first and a last line.

    ``leave`` applies to a terminal only: a log always keeps the last line, which says how
    the job ended.
    """
    stream = file if file is not None else sys.stderr
    kw: dict[str, Any] = {"total": total, "desc": desc, "unit": unit, "initial": initial, "disable": not enabled}
    if _is_terminal(stream):
        return tqdm(iterable, file=stream, leave=leave, **kw)
    return tqdm(iterable, file=_Lines(stream), leave=True, mininterval=LOG_INTERVAL_S, maxinterval=LOG_INTERVAL_S,
                miniters=1, ncols=80, ascii=True, dynamic_ncols=False, **kw)


def advance_to(bar: tqdm[Any], n: int) -> None:
    """Move ``bar`` forward to ``n`` (a count read from the study, which other workers
    also raise); tqdm then draws it no more often than its ``mininterval``."""
    if n > bar.n:
        bar.update(n - bar.n)
