"""The loaders' fuzz soak: 10,000 seeded byte-level cases over every lab format.

    python benches/bench_fuzz_soak.py [--cases 10000] [--seed 1] [--deadline 10]

The same engine as the fast suite's ``tests/test_fuzz_loaders.py`` (``tests/fuzzing.py``).
Prints the outcomes per format (loaded, refused with an InputError, crashed with another
exception, hung past the deadline, changed its input) and the first few failures in full.
Exits 1 if any case crashed, hung or changed its input.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from fuzzing import run_cases  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--deadline", type=float, default=10.0)
    a = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        res = run_cases(a.cases, a.seed, Path(d), a.deadline)
    wall = time.perf_counter() - t0
    kinds = ["ok", "input_error", "crash", "hang", "changed"]
    print(f"{a.cases} cases (seed {a.seed}, deadline {a.deadline:g} s per case) in {wall:.0f} s")
    print(f"{'format':20s} " + " ".join(f"{k:>12s}" for k in kinds))
    for t in sorted({r.target for r in res}):
        c = Counter(r.kind for r in res if r.target == t)
        print(f"{t:20s} " + " ".join(f"{c[k]:12d}" for k in kinds))
    c = Counter(r.kind for r in res)
    print(f"{'all':20s} " + " ".join(f"{c[k]:12d}" for k in kinds))
    bad = [r for r in res if r.kind in ("crash", "hang", "changed")]
    for r in bad[:5]:
        print(f"\n{r.target} {r.source} {r.mutation} case {r.seed}: {r.kind}\n{r.detail}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
