"""Exceptions raised by capper-tune.

Every defect found in an input file is reported as an :class:`InputError` that names the
file and, where one applies, the 1-based physical line, the column (a name or a number)
or the key (a dotted TOML key), or the spreadsheet cell. ``str(error)`` is always a single
line, e.g.::

    tests.csv: line 4, column 'cam_speed_deg_s': not a number: 'abc'
    machine.toml: key 'rotational.motor.pole_pairz': unknown key (did you mean 'pole_pairs'?)
    cam_low.xlsx: cell B57: height is not a number: 'abc'
"""

from __future__ import annotations

import os
import re
from typing import Any

__all__ = ["CapperError", "InputError", "SimulationError", "StorageError"]

_WS = re.compile(r"\s+")


def _one_line(text: str) -> str:
    """Collapse all whitespace runs (including newlines) into single spaces."""
    return _WS.sub(" ", str(text)).strip()


class CapperError(Exception):
    """Base class of every error raised on purpose by capper-tune."""


class InputError(CapperError):
    """A defect in an input file or mapping.

    Parameters
    ----------
    message
        What is wrong, in one line (newlines are collapsed).
    path
        The culprit file, shown exactly as given.
    line
        1-based physical line of the file, when known. For a spreadsheet cell this is the
        row number.
    column
        The column name (str) or 1-based column number (int), when known. For a
        spreadsheet cell this is the column letter.
    key
        The dotted key of a mapping (e.g. ``"rotational.motor.pole_pairs"``), when known.
    cell
        A spreadsheet cell reference such as ``"B2"``. When given, it is shown instead of
        line and column.

    Attributes
    ----------
    message, path, line, column, key, cell
        As given.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | os.PathLike[str] | None = None,
        line: int | None = None,
        column: int | str | None = None,
        key: str | None = None,
        cell: str | None = None,
    ) -> None:
        self.message: str = _one_line(message)
        self.path: str | os.PathLike[str] | None = path
        self.line: int | None = line
        self.column: int | str | None = column
        self.key: str | None = key
        self.cell: str | None = cell
        super().__init__(self._render())

    def _render(self) -> str:
        where: list[str] = []
        if self.cell is not None:
            where.append(f"cell {self.cell}")
        else:
            if self.line is not None:
                where.append(f"line {self.line}")
            if self.column is not None:
                col = repr(self.column) if isinstance(self.column, str) else str(self.column)
                where.append(f"column {col}")
        if self.key is not None:
            where.append(f"key {self.key!r}")
        parts: list[str] = []
        if self.path is not None:
            parts.append(_one_line(os.fspath(self.path)))
        if where:
            parts.append(", ".join(where))
        parts.append(self.message)
        return ": ".join(parts)

    def __str__(self) -> str:
        return self._render()

    def with_context(
        self,
        *,
        path: str | os.PathLike[str] | None = None,
        line: int | None = None,
        column: int | str | None = None,
        key: str | None = None,
        cell: str | None = None,
    ) -> InputError:
        """Return a copy with the missing location fields filled in.

        Fields already set on this error are kept; only ``None`` fields are replaced.
        """
        return InputError(
            self.message,
            path=self.path if self.path is not None else path,
            line=self.line if self.line is not None else line,
            column=self.column if self.column is not None else column,
            key=self.key if self.key is not None else key,
            cell=self.cell if self.cell is not None else cell,
        )

    def __reduce__(self) -> tuple[Any, ...]:
        # Keyword-only arguments are not in self.args; make the error picklable (dask,
        # multiprocessing) by rebuilding it through a helper.
        return (
            _rebuild_input_error,
            (self.message, self.path, self.line, self.column, self.key, self.cell),
        )


def _rebuild_input_error(
    message: str,
    path: str | os.PathLike[str] | None,
    line: int | None,
    column: int | str | None,
    key: str | None,
    cell: str | None,
) -> InputError:
    return InputError(message, path=path, line=line, column=column, key=key, cell=cell)


class SimulationError(CapperError):
    """A simulation failed (e.g. diverged).

    Parameters
    ----------
    message
        What went wrong.
    t
        Simulation time at which it was detected [s], when known.
    signal
        Name of the offending signal, when known.
    """

    def __init__(self, message: str, *, t: float | None = None, signal: str | None = None) -> None:
        self.message: str = _one_line(message)
        self.t: float | None = t
        self.signal: str | None = signal
        super().__init__(self._render())

    def _render(self) -> str:
        where: list[str] = []
        if self.t is not None:
            where.append(f"t = {self.t:.6g} s")
        if self.signal is not None:
            where.append(f"signal {self.signal!r}")
        return ": ".join([", ".join(where), self.message] if where else [self.message])

    def __str__(self) -> str:
        return self._render()

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild_simulation_error, (self.message, self.t, self.signal))


def _rebuild_simulation_error(message: str, t: float | None, signal: str | None) -> SimulationError:
    return SimulationError(message, t=t, signal=signal)


class StorageError(CapperError):
    """A study storage or an output file cannot be written or reached: a full disk, a
    read-only folder, a missing permission, a lost database connection. The command line
    exits with 4 (``capper-tune: storage failure: WHERE: CAUSE``).

    Parameters
    ----------
    where
        The file path or the storage URL, with any password removed.
    cause
        What the system or the database said, in one line.
    """

    def __init__(self, where: str | os.PathLike[str], cause: str) -> None:
        self.where: str = _one_line(os.fspath(where))
        self.cause: str = _one_line(cause)
        super().__init__(self._render())

    def _render(self) -> str:
        return f"{self.where}: {self.cause}"

    def __str__(self) -> str:
        return self._render()

    def __reduce__(self) -> tuple[Any, ...]:
        return (StorageError, (self.where, self.cause))
