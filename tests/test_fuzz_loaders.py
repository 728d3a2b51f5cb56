"""Every lab-file loader under a seeded byte-level fuzzer (``tests/fuzzing.py``): 300
cases, 50 per format, each with a 10 s deadline. A loader either loads the mutated file or
refuses it with an InputError; never another exception, never a hang, never a change to
its input. The 10,000-case soak is ``benches/bench_fuzz_soak.py``."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from fuzzing import run_cases

CASES = 300


def test_loaders_survive_300_fuzzed_files(tmp_path: Path) -> None:
    res = run_cases(CASES, seed=20261216, scratch=tmp_path)
    bad = [r for r in res if r.kind not in ("ok", "input_error")]
    assert not bad, "\n\n".join(f"{r.target} {r.source} {r.mutation} seed {r.seed}: {r.kind}\n{r.detail}" for r in bad[:5])
    assert len(res) == CASES
    per_target = Counter(r.target for r in res)
    assert len(per_target) == 6 and set(per_target.values()) == {CASES // 6}
    # the fuzzer is not vacuous: most mutations are caught, on every format
    refused = Counter(r.target for r in res if r.kind == "input_error")
    assert all(refused[t] >= 10 for t in per_target), refused


def test_an_integer_beyond_the_float_range_is_refused(tmp_path: Path) -> None:
    """Found by the soak (cases 4464 and 8580 of seed 1): ``float(10**400)`` raised an
    OverflowError through load_machine; a count too large for the core is refused too."""
    import re

    import pytest
    from capper_tune.errors import InputError
    from capper_tune.io.machine import load_machine
    from fuzzing import LAB

    text = (LAB / "machine.toml").read_text()
    for key, where in (("moving_mass_kg", "vertical.mechanics.moving_mass_kg"), ("pole_pairs", "pole_pairs")):
        bad = re.sub(rf"^({key}\s*=\s*)\S+", lambda m: m.group(1) + "9" * 400, text, count=1, flags=re.M)
        assert bad != text
        f = tmp_path / "machine.toml"
        f.write_text(bad)
        with pytest.raises(InputError) as ei:
            load_machine(f)
        assert where in str(ei.value) and len(str(ei.value)) < 200
