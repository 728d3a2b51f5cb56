"""A seeded byte-level fuzzer over every lab-file loader (not a test module itself).

Used by ``tests/test_fuzz_loaders.py`` (a few hundred cases in the fast suite) and by
``benches/bench_fuzz_soak.py`` (10,000 cases). Each case takes one bundled lab file,
mutates its bytes with a seeded RNG, writes the copy into a scratch folder and runs that
format's loader on it under a deadline. A case ends in one of:

- ``ok``: the loader returned (the mutation left a valid file);
- ``input_error``: it raised :class:`capper_tune.errors.InputError`, the one expected way
  to refuse a file;
- ``crash``: any other exception (a traceback a user would see), with its text;
- ``hang``: the deadline passed;
- ``changed``: the loader modified its input (the file's hash differs afterwards).

The mutations are the ones of the issue's earlier hand-run fuzz: byte flips, truncation,
inserted and deleted bytes, odd numbers put in place of numbers, duplicated and dropped
lines, UTF-16, CR-only line ends, a byte-order mark, zeroed and empty files.
"""

from __future__ import annotations

import hashlib
import re
import signal
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

LAB = Path(__file__).resolve().parents[1] / "python" / "capper_tune" / "data" / "lab"

_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
_ODD = [b"nan", b"NaN", b"inf", b"-inf", b"1e999", b"-1e999", b"1e-320", b"0", b"-0", b"",
        b"9" * 400, b"0x1F", b"1,5", b"1_000", b"\xff\xfe", b"\x00", b"1e", b"--1", b"+", b"."]


class _Deadline(BaseException):
    """Raised by the alarm when a case overruns (a BaseException, so no loader eats it)."""


def _machine() -> Any:
    from capper_tune.io.machine import load_machine

    return load_machine(LAB / "machine.toml")


def _loaders() -> dict[str, tuple[list[Path], Callable[[Path], Any]]]:
    from capper_tune.io.cam import load_cam
    from capper_tune.io.machine import load_machine
    from capper_tune.io.plan import load_reopen, load_test_plan
    from capper_tune.io.tester import load_tester_curve
    from capper_tune.io.trace import load_trace

    machine = _machine()
    return {
        "machine.toml": ([LAB / "machine.toml"], load_machine),
        "tests.csv": ([LAB / "tests.csv"], lambda p: load_test_plan(p, LAB / "cam")),
        "reopen.csv": ([LAB / "reopen.csv"], load_reopen),
        "runs/*.csv": (sorted((LAB / "runs").glob("*.csv"))[:3], lambda p: load_trace(p, machine)),
        "torque_char/*.txt": (sorted((LAB / "torque_char").glob("*.txt")), load_tester_curve),
        "cam/*.xlsx": (sorted((LAB / "cam").glob("*.xlsx")), load_cam),
    }


def _lines(data: bytes) -> list[bytes]:
    return data.splitlines(keepends=True) or [data]


def mutate(data: bytes, rng: np.random.Generator) -> tuple[bytes, str]:
    """One seeded mutation (sometimes two stacked); returns the bytes and its name."""
    ops = ["flip", "truncate", "insert", "delete", "odd_number", "dup_line", "drop_line",
           "utf16", "cr_only", "bom", "zero", "empty", "swap_lines"]
    name = str(rng.choice(ops))
    n = len(data)
    if name == "flip":
        b = bytearray(data)
        for i in rng.integers(0, max(n, 1), size=int(rng.integers(1, 9))):
            if n:
                b[i] ^= 1 << int(rng.integers(0, 8))
        out = bytes(b)
    elif name == "truncate":
        out = data[: int(rng.integers(0, max(n, 1)))]
    elif name == "insert":
        i = int(rng.integers(0, n + 1))
        out = data[:i] + rng.integers(0, 256, size=int(rng.integers(1, 64))).astype(np.uint8).tobytes() + data[i:]
    elif name == "delete":
        i = int(rng.integers(0, max(n, 1)))
        out = data[:i] + data[i + int(rng.integers(1, 256)):]
    elif name == "odd_number":
        spans = [m.span() for m in _NUMBER.finditer(data[:200_000])]
        if not spans:
            return mutate(data, rng)
        out = data
        for k in sorted(rng.choice(len(spans), size=min(len(spans), int(rng.integers(1, 4))), replace=False), reverse=True):
            a, z = spans[int(k)]
            out = out[:a] + _ODD[int(rng.integers(0, len(_ODD)))] + out[z:]
    elif name in ("dup_line", "drop_line", "swap_lines"):
        ls = _lines(data)
        i = int(rng.integers(0, len(ls)))
        if name == "dup_line":
            ls.insert(i, ls[i])
        elif name == "drop_line":
            del ls[i]
        else:
            j = int(rng.integers(0, len(ls)))
            ls[i], ls[j] = ls[j], ls[i]
        out = b"".join(ls)
    elif name == "utf16":
        out = data.decode("utf-8", "replace").encode("utf-16")
    elif name == "cr_only":
        out = data.replace(b"\r\n", b"\n").replace(b"\n", b"\r")
    elif name == "bom":
        out = b"\xef\xbb\xbf" + data
    elif name == "zero":
        out = bytes(n)
    else:
        out = b""
    if rng.random() < 0.15:  # now and then, two at once
        out, second = mutate(out, rng)
        name = f"{name}+{second}"
    return out, name


@dataclass(frozen=True)
class Outcome:
    target: str
    source: str
    mutation: str
    seed: int
    kind: str  # ok | input_error | crash | hang | changed
    detail: str = ""


def _alarm(signum: int, frame: Any) -> None:
    raise _Deadline


def run_cases(n: int, seed: int, scratch: Path, deadline_s: float = 10.0) -> list[Outcome]:
    """Run ``n`` cases, spread round-robin over the loaders, each seeded from ``seed``."""
    from capper_tune.errors import InputError

    loaders = _loaders()
    names = list(loaders)
    originals = {p: p.read_bytes() for files, _ in loaders.values() for p in files}
    out: list[Outcome] = []
    prev = signal.signal(signal.SIGALRM, _alarm)
    try:
        for k in range(n):
            target = names[k % len(names)]
            files, load = loaders[target]
            rng = np.random.default_rng([seed, k])
            src = files[int(rng.integers(0, len(files)))]
            data, how = mutate(originals[src], rng)
            case = scratch / f"case{k % 4}"
            case.mkdir(exist_ok=True)
            f = case / src.name
            f.write_bytes(data)
            before = hashlib.sha256(data).digest()
            kind, detail = "ok", ""
            try:
                signal.setitimer(signal.ITIMER_REAL, deadline_s)
                try:
                    load(f)
                finally:
                    signal.setitimer(signal.ITIMER_REAL, 0)
            except _Deadline:
                kind, detail = "hang", f"over {deadline_s} s"
            except InputError as e:
                kind, detail = "input_error", str(e)
            except Exception:
                kind, detail = "crash", traceback.format_exc()
            if kind != "hang" and hashlib.sha256(f.read_bytes()).digest() != before:
                kind = "changed"
            out.append(Outcome(target, src.name, how, k, kind, detail))
    finally:
        signal.signal(signal.SIGALRM, prev)
    changed = [p for p, b in originals.items() if p.read_bytes() != b]
    if changed:  # the bundled originals are never touched
        out.append(Outcome("bundled", str(changed), "", -1, "changed"))
    return out
