"""Lazy re-exports for the subpackages: a name is imported from its module on first use,
so that importing a package (and ``import capper_tune``) stays fast."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_exports(package: str, table: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` that import ``table[name]`` on demand.

    Parameters
    ----------
    package
        The package's ``__name__`` (for the error message).
    table
        Exported name -> the module that defines it.
    """

    def __getattr__(name: str) -> Any:
        mod = table.get(name)
        if mod is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(mod), name)

    def __dir__() -> list[str]:
        return sorted(table)

    return __getattr__, __dir__
