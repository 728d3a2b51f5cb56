"""Where outputs may go: never onto an input, and names that cannot escape their folder."""

from __future__ import annotations

import re
from pathlib import Path

from capper_tune.errors import InputError

__all__ = ["check_output", "check_study_name", "default_storage", "storage_url"]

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
    return p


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
