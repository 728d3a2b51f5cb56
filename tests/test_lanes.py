"""Lockstep lanes in the core: a run's results depend only on the run.

Mixed batches (runs that stop at different times, early ends, a drive switch-off, an
engagement angle, effects of the library in lanes of their own, a speed disturbance that
runs alone, a run that fails its checks) must give, bit for bit, the same outputs and summaries with
``lanes=1`` (the scalar path), ``lanes=None`` (automatic), other thread counts and
another grouping (the batch reversed). ``wall_time_s`` is a timing and is left out.
"""

from __future__ import annotations

import dataclasses

import capper_tune as ct
import numpy as np
import pytest
from capper_tune import _core

EARLY = 0.04


@pytest.fixture(scope="module")
def run6() -> dict:
    return ct.config_for_test(ct.load_lab(), 6).to_core("averaged")


def _with(run: dict, **params: float) -> dict:
    return {**run, "params": {**run["params"], **params}}


def _mixed(run6: dict) -> list[dict]:
    runs = []
    for i in range(10):
        p: dict[str, float] = {"alpha": 0.75 + 0.05 * i, "T_slow": 0.45 + 0.04 * i}
        if i % 3 == 0:
            p["end_after_stop_s"] = EARLY + 0.01 * i
        if i % 4 == 1:
            p["stall_release"] = 0.05
        if i % 5 == 2:
            p["theta_eng"] = 0.3 + 0.1 * i
        runs.append(_with(run6, **p))
    runs.insert(2, _with(run6, viscous_b=1e-3))
    runs.insert(5, _with(run6, speed_dist_amp=0.5, speed_dist_freq=30.0))
    runs.insert(7, _with(run6, y_contact=1.0))  # never reached: an error in its place
    runs.append(_with(run6, rot_J_head=1e-9, rot_J_motor=1e-9))  # diverges
    return runs


def _key(r):
    if isinstance(r, BaseException):
        return (type(r).__name__, str(r))
    s = {k: np.float64(v).tobytes() for k, v in r["summary"].items() if k != "wall_time_s"}
    return (r["data"].tobytes(), r["data"].shape, s)


def test_mixed_batch_is_bit_identical_in_any_lanes(run6: dict) -> None:
    runs = _mixed(run6)
    one = [_key(r) for r in _core.simulate_batch(runs, "averaged", 1, True, 1)]
    assert any(isinstance(k[0], str) for k in one), "the batch holds an error"
    steps = {np.frombuffer(k[2]["steps"]).item() for k in one if not isinstance(k[0], str)}
    assert len(steps) > 1, "runs stop at different steps"
    for threads in (1, 2):
        auto = [_key(r) for r in _core.simulate_batch(runs, "averaged", threads, True, None)]
        assert auto == one, f"lanes=None, threads={threads}"
    back = [_key(r) for r in _core.simulate_batch(runs[::-1], "averaged", 1, True, _core.LANES)]
    assert back[::-1] == one, "another grouping"


#: effect parameter sets of the library's forms (core names), one run each
_EFFECTS = (
    {"top_load_k": 3.0e4, "top_load_preload": 50.0},
    {"top_load_k": 3.7e4, "top_load_preload": 60.0, "top_load_mu_r": 1.5e-3},
    {"viscous_b": 8e-3},
    {"coulomb_T": 0.08},
    {"stribeck_T": 0.05, "stribeck_omega": 5.0},
    {"periodic_amp": 0.15, "periodic_harmonic": 4.0, "periodic_phase": 0.4},
    {"engaged_viscous_b": 8e-3},
    {"eng_periodic_amp": 0.1, "eng_periodic_harmonic": 4.0, "eng_periodic_phase": -0.5, "eng_periodic_mean": 0.05},
    {"top_load_k": 3.7e4, "top_load_preload": 60.0, "top_load_mu_c": 2.0e-3},
    {"thread_weak_s": 0.3, "thread_weak_omega": 20.0},
    {"kt_scale": 0.9},
    {"inertia_scale": 1.3, "coulomb_T": 0.03},
)


def test_effects_in_lanes_are_bit_identical(run6: dict) -> None:
    """Test 6 with each effect of the library (and the lab's speed-sensor disturbance on
    half of them), at different alphas, beside a plain run: the same bits whatever the
    lanes and threads; a chunk of eight effect runs runs in lockstep (its time loop
    divided among them: one wall time for all), each lane its run alone; every effect
    changes its run."""
    runs = [_with(run6, alpha=0.9 + 0.05 * i, **e) for i, e in enumerate(_EFFECTS)]
    runs += [_with(r, speed_dist_amp=1.0, speed_dist_per_rev=2.0) for r in runs[::2]]
    runs.insert(3, _with(run6))
    one = [_key(r) for r in _core.simulate_batch(runs, "averaged", 1, True, 1)]
    for threads in (1, 2):
        auto = [_key(r) for r in _core.simulate_batch(runs, "averaged", threads, True, None)]
        assert auto == one, f"lanes=None, threads={threads}"
    # the first eight effects and the last eight: every one in a lockstep chunk
    for first in (0, len(_EFFECTS) - _core.LANES):
        forms = list(enumerate(_EFFECTS))[first:first + _core.LANES]
        chunk = [_with(run6, alpha=0.9 + 0.05 * i, **e) for i, e in forms]
        res = _core.simulate_batch(chunk, "averaged", 1, True, None)
        assert len({r["summary"]["wall_time_s"] for r in res}) == 1, f"one lockstep chunk from {first}"
        for (i, e), r, run in zip(forms, res, chunk, strict=True):
            p = _core.simulate_batch([_with(run6, alpha=0.9 + 0.05 * i)], "averaged", 1, True, 1)[0]
            assert not np.array_equal(r["data"], p["data"]), f"{e} changes the run"
            alone = _core.simulate_batch([run], "averaged", 1, True, 1)[0]
            assert _key(r) == _key(alone), f"{e}: the chunk's lane is the run alone"


def test_switching_lanes_are_bit_identical(run6: dict) -> None:
    sw = ct.config_for_test(ct.load_lab(), 6).replace(t_end_s=0.7).to_core("switching")
    runs = [_with(sw, alpha=0.8 + 0.1 * i, T_slow=0.3 + 0.05 * i) for i in range(5)]
    one = [_key(r) for r in _core.simulate_batch(runs, "switching", 1, True, 1)]
    auto = [_key(r) for r in _core.simulate_batch(runs, "switching", 2, True, None)]
    assert auto == one


def test_batch_of_contact_groups_is_the_scalar_path(run6: dict) -> None:
    """A campaign fit's batch: each test at several alphas (consecutive runs sharing their
    steps up to contact fork once, ``simulate_groups_lanes``), with the lab's axial load
    and top-load friction, the speed-sensor disturbance on one test, an engagement angle,
    the early end, a lone run between the groups and a group of nine (more than one lane
    chunk): outputs and summaries bit for bit those of the scalar path, whatever the
    threads."""
    lab = ct.load_lab()
    eff = {"top_load_k": 3.9e4, "top_load_preload": 45.0, "top_load_mu_r": 2.0e-3, "theta_eng": 0.05,
           "end_after_stop_s": EARLY}
    bases = [ct.config_for_test(lab, t).to_core("averaged") for t in (2, 12, 6)]
    bases[1] = _with(bases[1], speed_dist_amp=1.0, speed_dist_per_rev=2.0)
    bases[2] = _with(bases[2], T_slow=0.55)  # tests 2 and 6 share their recipe
    runs = []
    for b, n in zip(bases, (7, 9, 5), strict=True):
        runs += [_with(b, **eff, alpha=0.9 + 0.07 * i) for i in range(n)]
        runs.append(_with(run6, alpha=1.3 + 0.1 * len(runs)))  # a group of one between the groups
    one = [_key(r) for r in _core.simulate_batch(runs, "averaged", 1, True, 1)]
    assert len({k[0] for k in one}) == len(runs), "every run differs"
    for threads in (1, 2):
        auto = [_key(r) for r in _core.simulate_batch(runs, "averaged", threads, True, None)]
        assert auto == one, f"lanes=None, threads={threads}"


def test_overrides_in_lanes_are_the_scalar_path(run6: dict) -> None:
    names = ["alpha", "theta_eng", "T_slow", "end_after_stop_s"]
    rows = []
    for i in range(21):
        t_slow = 0.5 if i < 8 else (0.6 if i < 13 else 0.4 + 0.02 * i)
        rows.append([0.8 + 0.02 * i, 0.5 * (i % 3), t_slow, EARLY * (i % 2)])
    v = np.array(rows)
    j = _core.SUMMARY_NAMES.index("wall_time_s")
    s1, e1 = _core.simulate_overrides(run6, names, v, "averaged", 1, 1)
    for threads in (1, 2):
        s2, e2 = _core.simulate_overrides(run6, names, v, "averaged", threads, None)
        assert np.delete(s1, j, axis=1).tobytes() == np.delete(s2, j, axis=1).tobytes()
        assert [repr(e) for e in e1] == [repr(e) for e in e2]


def _recipes_with_draws(n_recipes: int, draws: int) -> np.ndarray:
    """A sweep's matrix: recipes that differ in what the steps up to contact read (the
    cam speed, so the contact step; the rotation start; the speeds, the current limit,
    the slowing torque), each with draws that differ only after contact."""
    rows = []
    for r in range(n_recipes):
        recipe = [3.14159 * (1.0 + 0.07 * (r % 4)), 30.0 + 3.0 * r, 6.0 + 0.5 * r, 0.45 + 0.03 * r,
                  0.10 + 0.015 * r, 1.7 + 0.05 * r]
        for d in range(draws):
            rows.append([*recipe, 1.9 + 0.03 * d + 0.01 * r, 0.5 * (d % 3), EARLY * ((d + r) % 2)])
    return np.array(rows)


_RECIPE_NAMES = ["cam_speed", "omega_head", "omega_closure", "T_slow", "t_rot_start", "rot_I_lim",
                 "alpha", "theta_eng", "end_after_stop_s"]


@pytest.mark.parametrize("extra", [{}, {"speed_dist_amp": 0.5, "speed_dist_per_rev": 3.0},
                                   {"viscous_b": 2e-3, "top_load_k": 3e4, "top_load_preload": 20.0, "top_load_mu_r": 1e-3}],
                         ids=["plain", "disturbance", "effects"])
def test_recipes_prefixes_in_lockstep_are_the_scalar_path(run6: dict, extra: dict) -> None:
    """Recipes' steps up to contact in lockstep, up to eight recipes at a time (11 here,
    so a full chunk and a partial one), each lane forking at its own step before contact,
    then each recipe's draws from its fork: bit for bit the scalar path's runs."""
    base = _with(run6, **extra)
    v = _recipes_with_draws(11, 5)
    j = _core.SUMMARY_NAMES.index("wall_time_s")
    s1, e1 = _core.simulate_overrides(base, _RECIPE_NAMES, v, "averaged", 1, 1)
    assert len({round(x, 9) for x in s1[:, _core.SUMMARY_NAMES.index("t_contact_s")]}) == 4  # four contact steps
    assert np.isfinite(s1[:, _core.SUMMARY_NAMES.index("final_wrap_angle_rad")]).all()
    for threads in (1, 2):
        s2, e2 = _core.simulate_overrides(base, _RECIPE_NAMES, v, "averaged", threads, None)
        assert np.delete(s1, j, axis=1).tobytes() == np.delete(s2, j, axis=1).tobytes()
        assert [repr(e) for e in e1] == [repr(e) for e in e2]
    # and each run is the run simulate gives alone
    runs = [_with(base, **dict(zip(_RECIPE_NAMES, row, strict=True))) for row in v[::7]]
    alone = _core.simulate_batch(runs, "averaged", 1, False, 1)
    for row, r in zip(s2[::7], alone, strict=True):
        assert [np.float64(r["summary"][k]).tobytes() for k in _core.SUMMARY_NAMES if k != "wall_time_s"] == \
            [np.float64(x).tobytes() for k, x in zip(_core.SUMMARY_NAMES, row, strict=True) if k != "wall_time_s"]


def test_lanes_other_than_one_or_auto_are_refused(run6: dict) -> None:
    with pytest.raises(_core.InvalidParameterError, match="lanes"):
        _core.simulate_batch([run6], "averaged", None, False, 3)
    with pytest.raises(_core.InvalidParameterError, match="lanes"):
        _core.simulate_overrides(run6, ["alpha"], np.ones((2, 1)), "averaged", None, 0)
    assert _core.LANE_ISA in ("avx512", "avx2+fma", "sse2")


#: a child process: the mixed batch and runs with effects, both fidelities, lanes=1 and
#: lanes=None; prints the kernels' instruction set and a digest of every output's bytes
_ISA_CHILD = """
import hashlib, sys
import capper_tune as ct
import numpy as np
from capper_tune import _core
sys.path.insert(0, {tests!r})
from test_lanes import _EFFECTS, _key, _mixed, _with
run6 = ct.config_for_test(ct.load_lab(), 6).to_core("averaged")
runs = _mixed(run6) + [_with(run6, **fx) for fx in _EFFECTS]
h = hashlib.sha256()
for fid, rs in (("averaged", runs), ("switching", runs[:3] + runs[-2:])):
    for lanes in (1, None):
        for k in map(_key, _core.simulate_batch(rs, fid, 1, True, lanes)):
            h.update(repr(k).encode())
print(_core.LANE_ISA, h.hexdigest())
"""


@pytest.mark.slow
def test_every_instruction_set_gives_the_same_bits() -> None:
    """The kernels compiled for AVX-512, for AVX2 and for the baseline (each picked by
    capping ``CAPPER_TUNE_ISA`` in a fresh process) give the same bytes for every run of a
    mixed batch, lockstep and scalar, both fidelities. A cap above what the CPU has runs
    the CPU's best, so on an older CPU the higher rows repeat a lower one."""
    import os
    import pathlib
    import subprocess
    import sys

    code = _ISA_CHILD.format(tests=str(pathlib.Path(__file__).parent))
    order = ["sse2", "avx2+fma", "avx512"]
    best = order.index(_core.LANE_ISA)
    got = {}
    for cap in order:
        env = {**os.environ, "CAPPER_TUNE_ISA": cap}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        isa, digest = out.stdout.split()
        assert isa == order[min(order.index(cap), best)], f"cap {cap} ran {isa}"
        got[cap] = digest
    assert len(set(got.values())) == 1, got


def test_simulate_alphas_is_simulate_batch_of_the_replaced_configs() -> None:
    """``sim.simulate_alphas`` (the campaign profile's batch: each test's run dict made
    once, only its alpha changed) gives, result for result, ``simulate_batch`` of
    ``config.replace(alpha=a)``: the same outputs and summaries bit for bit, the same
    configs, with the early end, effects and a config without alphas."""
    from capper_tune.twin.sim import simulate_alphas, simulate_batch

    lab = ct.load_lab()
    c2 = ct.config_for_test(lab, 2).replace(effects={"axial_load": {"stiffness_N_per_m": 3.9e4, "preload_N": 45.0},
                                                        "top_load_friction": {"mu_r_m": 2e-3}})
    c12 = ct.config_for_test(lab, 12).replace(slowing_torque_Nm=0.55)
    cfgs, alphas = [c2, ct.config_for_test(lab, 6), c12], [[0.9, 1.1, 1.3], [], [1.0, 1.2]]
    got = simulate_alphas(cfgs, alphas, "averaged", return_exceptions=True, end_after_stop_s=EARLY)
    flat = [c.replace(alpha=a) for c, al in zip(cfgs, alphas, strict=True) for a in al]
    want = simulate_batch(flat, "averaged", return_exceptions=True, end_after_stop_s=EARLY)
    assert [len(g) for g in got] == [3, 0, 2]
    for g, w in zip([r for rs in got for r in rs], want, strict=True):
        assert all(getattr(g.config, f.name) == getattr(w.config, f.name) for f in dataclasses.fields(w.config))
        assert g.data.tobytes() == w.data.tobytes()
        assert {k: v for k, v in g.summary.items() if k != "wall_time_s"} == {k: v for k, v in w.summary.items() if k != "wall_time_s"}
    full = simulate_batch([flat[-1]], "averaged")[0]
    assert got[2][-1].summary["steps"] < full.summary["steps"], "the run without effects ended early"
