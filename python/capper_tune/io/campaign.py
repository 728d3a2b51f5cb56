"""A lab campaign folder as one object: :class:`Lab` and :func:`load_lab` (the
bundled campaign by default). Traces and tester curves load lazily.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from capper_tune.errors import InputError
from capper_tune.io._read import PathLike
from capper_tune.io.cam import Cam, load_cam
from capper_tune.io.machine import Machine, load_machine
from capper_tune.io.plan import TestPlan, TestRow, load_reopen, load_test_plan
from capper_tune.io.tester import TesterCurve, load_tester_curve
from capper_tune.io.trace import Trace, load_trace

__all__ = ["Lab", "bundled_lab_path", "load_lab"]



def bundled_lab_path() -> Path:
    """Path of the lab campaign bundled with the package (``capper_tune/data/lab``)."""
    return Path(__file__).resolve().parent.parent / "data" / "lab"


class Lab:
    """A loaded lab campaign folder.

    Attributes
    ----------
    root
        The folder.
    machine
        The data sheet.
    plan
        The test plan.
    reopen
        Sample -> opening torque [Nm] (empty when ``reopen.csv`` is absent).
    cams
        Cam sheets referenced by the plan, keyed by file name.
    tester
        Torque-tester curves keyed by sample id.
    """

    def __init__(
        self,
        root: Path,
        machine: Machine,
        plan: TestPlan,
        reopen: Mapping[str, float],
        cams: Mapping[str, Cam],
        tester: Mapping[str, TesterCurve],
    ) -> None:
        self.root: Path = root
        self.machine: Machine = machine
        self.plan: TestPlan = plan
        self.reopen: dict[str, float] = dict(reopen)
        self.cams: dict[str, Cam] = dict(cams)
        self.tester: dict[str, TesterCurve] = dict(tester)
        self._traces: dict[int, Trace] = {}
        self._lock = threading.Lock()
        #: results derived from the whole campaign, computed once (align.align_lab)
        self.derived: dict[str, Any] = {}

    def __repr__(self) -> str:
        return f"Lab(root={str(self.root)!r}, tests={len(self.plan)}, tester={sorted(self.tester)})"

    @property
    def tests(self) -> list[int]:
        """Test numbers of the plan, in file order."""
        return self.plan.tests

    def row(self, test: int) -> TestRow:
        """The plan row of ``test``."""
        return self.plan.row(test)

    def series(self, test: int) -> str:
        """The series name of ``test``."""
        return self.plan.row(test).series

    def cam(self, test: int) -> Cam:
        """The cam sheet used by ``test``."""
        return self.cams[self.plan.row(test).cam_sheet]

    def trace_path(self, test: int) -> Path:
        """Path of the trace of ``test`` (``runs/test_NN.csv``; need not exist)."""
        runs = self.root / "runs"
        for name in (f"test_{test:02d}.csv", f"test_{test}.csv"):
            if (runs / name).is_file():
                return runs / name
        return runs / f"test_{test:02d}.csv"

    def trace(self, test: int) -> Trace:
        """The trace of ``test``, loaded on first use and cached."""
        self.plan.row(test)  # InputError naming tests.csv when absent from the plan
        with self._lock:
            tr = self._traces.get(test)
            if tr is None:
                p = self.trace_path(test)
                if not p.is_file():
                    raise InputError(f"trace of test {test} not found", path=p)
                tr = load_trace(p, self.machine)
                self._traces[test] = tr
            return tr


def load_lab(path: PathLike | None = None) -> Lab:
    """Load a lab campaign folder (default: the bundled copy).

    Eagerly loads ``machine.toml``, ``tests.csv``, ``reopen.csv`` (optional), the cam
    sheets referenced by the plan and every ``torque_char/*.txt``; traces load lazily via
    :meth:`Lab.trace`.

    Raises
    ------
    InputError
        Not a lab folder (naming the missing file), or any defect of its files.
    """
    root = Path(path) if path is not None else bundled_lab_path()
    if not root.is_dir():
        raise InputError("lab folder not found (not a directory)", path=root)
    for name in ("machine.toml", "tests.csv"):
        if not (root / name).is_file():
            raise InputError(f"not a lab folder: {name} is missing", path=root / name)
    for name in ("cam", "runs", "torque_char"):
        if not (root / name).is_dir():
            raise InputError(f"not a lab folder: folder {name}/ is missing", path=root / name)
    machine = load_machine(root / "machine.toml")
    plan = load_test_plan(root / "tests.csv", cam_dir=root / "cam")
    reopen = load_reopen(root / "reopen.csv") if (root / "reopen.csv").exists() else {}
    cams = {
        name: load_cam(root / "cam" / name) for name in dict.fromkeys(r.cam_sheet for r in plan)
    }
    tester: dict[str, TesterCurve] = {}
    files = sorted((root / "torque_char").glob("*.txt"))
    if not files:
        raise InputError("no torque-tester files (*.txt)", path=root / "torque_char")
    for f in files:
        c = load_tester_curve(f)
        if c.sample in tester:
            raise InputError(f"duplicate tester sample {c.sample!r}", path=f, key="Sample")
        tester[c.sample] = c
    return Lab(root=root, machine=machine, plan=plan, reopen=reopen, cams=cams, tester=tester)
