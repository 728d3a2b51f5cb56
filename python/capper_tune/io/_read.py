"""Reading lab files safely: bytes, strict UTF-8, control characters, TOML and
delimited tables, with errors that name the file, the 1-based line and the column.
"""

from __future__ import annotations

import difflib
import io
import os
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from capper_tune.errors import InputError

PathLike = str | os.PathLike[str]


_TOML_POS = re.compile(r"\(at line (\d+), column (\d+)\)")


def _read_bytes(path: PathLike, what: str) -> bytes:
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found", path=path)
    if p.is_dir():
        raise InputError(f"{what} is a directory, expected a file", path=path)
    try:
        return p.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read {what}: {e.strerror or e}", path=path) from None


def _decode_utf8(data: bytes, path: PathLike) -> str:
    """Strict UTF-8 decoding (BOM allowed); binary content becomes an InputError."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise InputError(
            f"not a UTF-8 text file (undecodable byte 0x{data[e.start]:02x}; binary data?)",
            path=path,
            line=line,
        ) from None
    _reject_control_chars(text, path)
    return text


_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


def _reject_control_chars(text: str, path: PathLike) -> None:
    m = _CONTROL.search(text)
    if m is not None:
        line = text.count("\n", 0, m.start()) + 1
        raise InputError(
            f"binary data: control character 0x{ord(m.group()):02x} in a text file",
            path=path,
            line=line,
        )


def _parse_toml(text: str, path: PathLike) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e)
        m = _TOML_POS.search(msg)
        line = col = None
        if m is not None:
            line, col = int(m.group(1)), int(m.group(2))
            msg = _TOML_POS.sub("", msg).strip()
        elif "end of document" in msg:
            line = text.count("\n") + (0 if text.endswith("\n") else 1)
            msg = msg.replace("(at end of document)", "at end of document").strip()
        raise InputError(f"TOML syntax error: {msg}", path=path, line=line, column=col) from None


# --------------------------------------------------------------------------------------
# CSV helpers
# --------------------------------------------------------------------------------------


def _physical_lines(text: str) -> list[str]:
    """Split into physical lines (LF or CRLF), without line terminators."""
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return [ln[:-1] if ln.endswith("\r") else ln for ln in lines]


def _read_table(
    lines: Sequence[str],
    first_line: int,
    path: PathLike,
    *,
    sep: str,
    quoting: int,
    what: str,
) -> tuple[list[str], pd.DataFrame, np.ndarray]:
    """Parse a header row plus data rows with pandas, keeping every cell as text.

    Parameters
    ----------
    lines
        The physical lines, header first. Trailing blank lines are ignored.
    first_line
        1-based physical line number of the header in the file.

    Returns
    -------
    header, cells, line_numbers
        Stripped header names, a DataFrame of stripped strings (columns 0..n-1), and the
        1-based physical line of every row.
    """
    lines = list(lines)
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise InputError(f"no header row ({what})", path=path, line=first_line)
    body = "\n".join(lines)
    try:
        df = pd.read_csv(
            io.StringIO(body),
            sep=sep,
            header=None,
            dtype=str,
            keep_default_na=False,
            skip_blank_lines=False,
            quoting=quoting,
            engine="c",
        )
    except pd.errors.ParserError as e:
        m = re.search(r"line (\d+)", str(e))
        line = first_line + int(m.group(1)) - 1 if m else None
        raise InputError(f"malformed row: {e}", path=path, line=line) from None
    except (pd.errors.EmptyDataError, ValueError) as e:
        raise InputError(f"cannot parse table: {e}", path=path, line=first_line) from None
    df = df.apply(lambda c: c.str.strip())
    header = [str(h) for h in df.iloc[0].tolist()]
    cells = df.iloc[1:].reset_index(drop=True)
    cells.columns = list(range(cells.shape[1]))
    line_numbers = first_line + 1 + np.arange(len(cells))
    if len(lines) != len(cells) + 1:  # pandas merged or split lines: cannot map rows
        raise InputError("row count does not match the number of lines", path=path)
    return header, cells, line_numbers


def _check_columns(
    header: Sequence[str],
    required: Sequence[str],
    path: PathLike,
    line: int,
    *,
    exact: bool,
) -> dict[str, int]:
    """Map required column names to positions; missing/duplicate/unknown are errors."""
    pos: dict[str, int] = {}
    for i, name in enumerate(header):
        if name == "":
            raise InputError("empty column name", path=path, line=line, column=i + 1)
        if name in pos:
            raise InputError("duplicate column", path=path, line=line, column=name)
        pos[name] = i
    for name in required:
        if name not in pos:
            close = difflib.get_close_matches(name, [h for h in header if h not in required], 1)
            hint = f" (found {close[0]!r} instead?)" if close else ""
            raise InputError(f"missing column{hint}", path=path, line=line, column=name)
    if exact:
        for name in header:
            if name not in required:
                raise InputError("unknown column", path=path, line=line, column=name)
    return {name: pos[name] for name in required}


def _numeric_column(
    cells: pd.Series,
    lines: np.ndarray,
    path: PathLike,
    column: str,
    *,
    decimal_comma: bool = False,
) -> np.ndarray:
    """Convert a column of text cells to finite float64, naming the first bad cell."""
    raw = cells.astype(str)
    text = raw.str.replace(",", ".", regex=False) if decimal_comma else raw
    if decimal_comma:
        bad_sep = raw.str.contains(".", regex=False).to_numpy()
    else:
        bad_sep = np.zeros(len(raw), dtype=bool)
    values = pd.to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(values) | bad_sep
    if bad.any():
        i = int(np.argmax(bad))
        s = raw.iloc[i]
        if s == "":
            msg = "missing value"
        elif np.isnan(values[i]) and s.strip().lower().lstrip("+-") in ("nan", "na"):
            msg = f"not a finite number: {s!r}"
        elif np.isinf(values[i]):
            msg = f"not a finite number: {s!r}"
        else:
            msg = f"not a number: {s!r}"
        raise InputError(msg, path=path, line=int(lines[i]), column=column)
    return values


# --------------------------------------------------------------------------------------
# Test plan
# --------------------------------------------------------------------------------------

