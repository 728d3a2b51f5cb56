"""Shared pytest fixtures.

- ``lab_copy``: a writable copy of the bundled lab folder in a temporary directory, for
  tests that plant a defect in one file.
- ``tree_hash``: a function mapping a folder to {relative path: sha256}, to check that
  loaders leave every file byte-identical.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
from collections.abc import Callable
from pathlib import Path

import pytest

BUNDLED_LAB = Path(__file__).resolve().parents[1] / "python" / "capper_tune" / "data" / "lab"


def _hash_tree(root: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for p in sorted(Path(root).rglob("*")):
        if p.is_file():
            out[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def lab_copy(tmp_path: Path) -> Path:
    """A writable copy of the bundled lab folder; returns its root (``tmp_path / "lab"``)."""
    dst = tmp_path / "lab"
    shutil.copytree(BUNDLED_LAB, dst)
    for dirpath, _dirnames, filenames in os.walk(dst):
        os.chmod(dirpath, os.stat(dirpath).st_mode | stat.S_IWUSR | stat.S_IXUSR)
        for name in filenames:
            p = os.path.join(dirpath, name)
            os.chmod(p, os.stat(p).st_mode | stat.S_IWUSR)
    return dst


@pytest.fixture
def tree_hash() -> Callable[[Path], dict[str, str]]:
    """Function: folder -> {relative posix path: sha256 hex digest} of every file."""
    return _hash_tree
