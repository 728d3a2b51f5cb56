"""Digests that say whether something derived from a lab folder is still current: the
folder's bytes (:func:`lab_digest`) and the sources of the code that derived it
(:func:`code_digest`). Reading only: nothing here writes a file.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Iterable
from pathlib import Path

__all__ = ["TWIN_REFERENCE", "code_digest", "lab_digest", "reference_digests"]

#: the fit study's user attribute that holds its reference test's derived settings and
#: their :func:`reference_digests` (written by ``run_fit``, read by the sweep's twin lookup)
TWIN_REFERENCE = "twin_reference"


def _tree(h: hashlib._Hash, root: Path, files: Iterable[Path]) -> None:
    for f in sorted(files, key=lambda p: p.relative_to(root).as_posix()):
        rel = f.relative_to(root).as_posix().encode()
        data = f.read_bytes()
        h.update(len(rel).to_bytes(8, "little") + rel + len(data).to_bytes(8, "little"))
        h.update(data)


def lab_digest(root: str | Path) -> str:
    """SHA-256 of every regular file under the lab folder ``root``, by relative path and
    content (a renamed, added, removed or edited file changes it; the files' times do not)."""
    r = Path(root)
    h = hashlib.sha256(b"capper-tune lab v1\0")
    _tree(h, r, (f for f in r.rglob("*") if f.is_file()))
    return h.hexdigest()


def code_digest(*subpackages: str) -> str:
    """SHA-256 of the Python sources of the named ``capper_tune`` subpackages (for
    example ``"identify"``, ``"io"``): it changes with any edit of that code."""
    pkg = Path(__file__).resolve().parent.parent
    h = hashlib.sha256(b"capper-tune code v1\0")
    for sub in subpackages:
        d = pkg / sub
        h.update(sub.encode() + b"\0")
        _tree(h, pkg, d.rglob("*.py"))
    return h.hexdigest()


def _versions(dists: Iterable[str]) -> str:
    """The installed versions of the named distributions and of Python, as one string
    (from the packages' metadata: nothing is imported)."""
    from importlib import metadata

    out = [f"python {sys.version}"]
    for d in dists:
        try:
            out.append(f"{d} {metadata.version(d)}")
        except metadata.PackageNotFoundError:
            out.append(f"{d} absent")
    return "; ".join(out)


def reference_digests(root: str | Path) -> dict[str, str]:
    """What a stored reference (the detected engagement angle and measured drive settings
    of a fit's reference test) was derived from: the lab folder's bytes, and the code that
    derived it: the sources of the alignment and the loaders (``identify``, ``io``) and
    the versions of Python, numpy, scipy and pandas (the filters, the fits and the CSV
    parser the alignment runs on)."""
    h = hashlib.sha256(code_digest("identify", "io").encode())
    h.update(_versions(("numpy", "scipy", "pandas")).encode())
    return {"lab": lab_digest(root), "code": h.hexdigest()}
