"""The ``--tests SPEC`` of a campaign fit: which tests of a lab campaign take part.

SPEC is ``all`` or a comma-separated list of test numbers and inclusive ranges, e.g.
``1-20`` or ``1-5,11-15`` or ``3,7,9-12``. Whitespace around the items is ignored. Every
number must be a test of the campaign's plan; a range that is empty (``5-3``), an item
given twice, or anything that is not a number is an :class:`InputError` naming the key
``--tests``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

from capper_tune.errors import InputError

__all__ = ["parse_tests", "spec_label"]

_ITEM = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")
KEY = "--tests"


def parse_tests(spec: str, available: Iterable[int]) -> list[int]:
    """The tests of ``spec``, in ascending order, checked against ``available``.

    Raises
    ------
    InputError
        Naming ``--tests``: an empty spec, an item that is not N or N-M, an empty range, a
        test given twice, or a test the campaign does not have.
    """
    avail = sorted({int(n) for n in available})
    text = (spec or "").strip()
    if not text:
        raise InputError("is empty: give 'all' or tests such as 1-20 or 1-5,11-15", key=KEY)
    if text.lower() == "all":
        if not avail:
            raise InputError("the campaign has no tests", key=KEY)
        return avail
    out: list[int] = []
    for item in text.split(","):
        m = _ITEM.match(item)
        if not m:
            raise InputError(f"cannot read {item.strip()!r}: expected N or N-M (e.g. 1-5,11-15) or 'all'", key=KEY)
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise InputError(f"empty range {lo}-{hi}: the first test must not be after the last", key=KEY)
        for n in range(lo, hi + 1):
            if n in out:
                raise InputError(f"test {n} is given twice", key=KEY)
            out.append(n)
    missing = [n for n in out if n not in set(avail)]
    if missing:
        have = f"{avail[0]}-{avail[-1]}" if avail == list(range(avail[0], avail[-1] + 1)) else ",".join(map(str, avail))
        raise InputError(f"test {missing[0]} is not in the campaign (its tests: {have})", key=KEY)
    return sorted(out)


def spec_label(spec: str) -> str:
    """The spec as a name part for studies and output folders: ``1-5,11-15`` -> ``1-5_11-15``."""
    text = (spec or "").strip().lower()
    return re.sub(r"[^0-9a-z-]+", "_", text.replace(" ", "")).strip("_") or "all"
