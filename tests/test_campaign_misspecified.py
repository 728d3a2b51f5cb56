"""Campaigns whose effect is *not* in the effect library's exact forms (issue 13, item 7).

Each campaign comes from :func:`capper_tune.twin.synthetic.foreign.generate_foreign_campaign`:
the plain-Python reference model with a torque form outside the library (a viscous-like drag
c sqrt(omega) while engaged, a triangle-wave periodic torque with a mean part locked to the
engagement, a friction c F^2 of the head's axial force) and a population of cap samples, in
the lab's formats. On each, the campaign diagnose must name
the nearest library effect and recover its size (:mod:`capper_tune.identify.effect_size`:
the mean extra spindle torque over the engaged part of each test, averaged over the tests)
within 20 % of the planted form's.

Budget (the whole file, ~5 minutes on the 2-core machine): small campaigns (3 low + 3 high
tests), 3 folds, the diagnose's own trial budgets, a restricted candidate list (the nearest
effect and two plausible rivals, one on the spring machine; those of the library that exist
at the time) and one greedy round. Only the F^2-friction machine has the head spring (its friction needs the force), and
two rounds with ``axial_load`` among its candidates: on the other two a spring would need
that extra round too (unmodelled, its misfit on the vertical channel inflates the dispersion
that divides every spindle effect's evidence), which the budget does not hold. Nothing here
is tuned to make a case pass: a case the diagnose fails is marked xfail(strict) with its
measured numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from capper_tune.identify.effect_size import (
    effect_size,
    engaged_window,
    law_torque,
    library_law,
    twin_runs,
)
from capper_tune.io.campaign import load_lab
from capper_tune.twin.reference import OUTPUT_NAMES
from capper_tune.twin.synthetic._format import FINE_DT_S, SAMPLE_PERIOD_S
from capper_tune.twin.synthetic.foreign import (
    DEFAULT_HEAD_SPRING,
    FORMS,
    ForeignForm,
    generate_foreign_campaign,
    simulate_foreign,
    true_config,
)

pytestmark = pytest.mark.slow

N_LOW = N_HIGH = 3
SEED = 11
#: the candidates per form: the nearest effect, then two plausible rivals; on the machine with
#: the head spring (the F^2 friction needs its force) the axial load too, in a round of its
#: own, and one rival (the budget; viscous_friction measured Delta BIC +4.5 and +17 there)
CANDIDATES = {
    "viscous_engaged_sqrt": ("engaged_viscous_friction", "viscous_friction", "engaged_friction"),
    "periodic_mean_engaged": ("engagement_periodic_torque", "engaged_friction", "angle_periodic_torque"),
    "force_squared_friction": ("axial_load", "top_load_friction", "engaged_friction"),
}
#: the machines with a head spring (the others have none: see the module docstring)
SPRING = {"force_squared_friction"}
#: greedy rounds: the spindle effect, after the axial load where there is a spring
ROUNDS = {form: 2 if form in SPRING else 1 for form in CANDIDATES}
C = {n: i for i, n in enumerate(OUTPUT_NAMES)}


def _existing(names: tuple[str, ...]) -> list[str]:
    from capper_tune.twin.effects import EFFECTS

    return [n for n in names if n in EFFECTS]


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict[str, Any]]]:
    root = tmp_path_factory.mktemp("foreign")
    out = {}
    for form in FORMS:
        spring = DEFAULT_HEAD_SPRING if form in SPRING else None
        truth = generate_foreign_campaign(root / form, form, head_spring=spring, n_low=N_LOW, n_high=N_HIGH, seed=SEED)
        out[form] = (root / form, truth)
    return out


# --------------------------------------------------------------------------------------
# the generator
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("form", sorted(FORMS))
def test_generated_trace_carries_the_form(campaigns: dict, form: str) -> None:
    """The files load; the logged spindle torque of a test exceeds the same test run without
    the form (the same config, its head spring included) by the form's torque, over
    the engaged part at head speed; the truth's planted size is the form's on that run."""
    folder, truth = campaigns[form]
    lab = load_lab(folder)
    assert lab.plan.tests == list(range(1, N_LOW + N_HIGH + 1))
    assert json.loads((folder / "truth.json").read_text())["form"] == form
    test = 1
    cfg = true_config(lab, truth, test)
    ff = ForeignForm(form, truth["form_params"])
    with_form = simulate_foreign(cfg, ff)
    without = simulate_foreign(cfg, None)
    tt = truth["tests"][str(test)]
    # the noiseless run is the one the files were written from
    assert with_form.summary["final_wrap_angle_deg"] == pytest.approx(tt["final_wrap_angle_deg"], abs=1e-9)

    # the trace's torque (a 1 ms mean of the drive's estimate) against the run without the form
    fr = lab.trace(test).frame
    ratio = round(SAMPLE_PERIOD_S / FINE_DT_S)
    k_cam0 = round(tt["t_cam0_s"] / FINE_DT_S)
    j = np.arange(len(fr))
    end = j * ratio - k_cam0  # fine row index of each sample instant, in simulation time
    win, times = engaged_window(with_form.data, with_form.run)
    t_lo, t_hi = times["t_engaged_s"] + 0.02, with_form.summary["t_slowing_s"] - 0.005
    sel = (end - ratio >= 0) & (end * FINE_DT_S >= t_lo) & (end * FINE_DT_S <= t_hi)
    assert sel.sum() > 50, "too short an engaged window at head speed"

    def block_mean(x: np.ndarray) -> np.ndarray:
        cs = np.concatenate([[0.0], np.cumsum(x)])
        return (cs[end[sel] + 1] - cs[end[sel] + 1 - ratio]) / ratio

    diff = fr["rot_torque_Nm"].to_numpy()[sel] - block_mean(without.data[:, C["rot_torque_Nm"]])
    expected = block_mean(law_torque(with_form.data, with_form.run, ff))
    assert np.mean(expected) > 0.03
    assert np.mean(diff) == pytest.approx(np.mean(expected), rel=0.1)
    assert np.sqrt(np.mean((diff - expected) ** 2)) < 0.02  # the trace's noise is 0.01 Nm
    if form == "periodic_mean_engaged":
        assert np.corrcoef(diff, expected)[0, 1] > 0.8

    size = effect_size([(with_form.data, with_form.run)], ff)
    assert size["mean_Nm"] == pytest.approx(truth["planted_size"]["per_test"][str(test)]["mean_Nm"], rel=0.01)


def test_generator_draws_a_population(campaigns: dict) -> None:
    for form, (_, truth) in campaigns.items():
        alphas = [s["alpha"] for s in truth["samples"]]
        assert len(alphas) == N_LOW + N_HIGH and 0.85 < min(alphas) and max(alphas) < 1.15 and np.std(alphas) > 0.005
        assert [truth["tests"][str(t)]["series"] for t in range(1, 7)] == ["low"] * N_LOW + ["high"] * N_HIGH
        assert truth["nearest"] == FORMS[form].nearest and truth["planted_size"]["mean_Nm"] > 0.03


# --------------------------------------------------------------------------------------
# the campaign diagnose on them
# --------------------------------------------------------------------------------------


def _diagnose(folder: Path, form: str) -> tuple[dict[str, Any], Any]:
    from capper_tune.identify.campaign_diagnose import run_campaign_diagnose

    lab = load_lab(folder)
    rep = run_campaign_diagnose(lab, "all", candidates=_existing(CANDIDATES[form]), folds=3, rounds=ROUNDS[form],
                                storage=f"sqlite:///{folder / 'studies.db'}",
                                seed=0, progress=False, log=lambda *_: None,
                                draws=8)  # the intervals' draws: they change nothing the tests here check
    return rep, lab


def _case(form: str, xfail: str | None = None) -> Any:
    return pytest.param(form, marks=pytest.mark.xfail(strict=True, reason=xfail)) if xfail else form


#: the cases the diagnose fails today, with what it measured (6 tests, seed 11, 3 folds; the
#: F^2 numbers on e045b35 and 06c7e13; the periodic numbers on main e045b35 with forms, still
#: failing on 06c7e13; the sqrt drag on 06c7e13, where the start point traced from the residuals and the folds'
#: own searches landed; it passed on e045b35: engaged_viscous_friction, size 0.090 against
#: 0.107 Nm); strict: a case that starts passing must lose its mark. The F^2 friction lost
#: its mark in session 15: with the slowing torque searched alone from the traced point
#: (``campaign._line_search``), axial_load and top_load_friction, size 0.1148 Nm against
#: a planted 0.1136
FAILS = {
    "viscous_engaged_sqrt": "nothing accepted (session 15): engaged_viscous_friction Delta BIC +3.40 at b_e = 0 (the search "
                            "stays at the effect off), viscous_friction +3.40 (b = 0), engaged_friction +2.06 (0.136 Nm); "
                            "on 06c7e13: +13.18 (b_e 0.00141 Nm s/rad); on e045b35 engaged_viscous_friction was accepted, "
                            "b_e 0.00279, size 0.090 against a planted 0.107 Nm",
    "periodic_mean_engaged": "the form is found but not accepted (session 15): engagement_periodic_torque A 0.109 Nm, k 2.98/rev, "
                             "m 0.034 Nm (planted: a triangle of peak 0.12 Nm, fundamental 0.097, k 3, m 0.05) at Delta BIC "
                             "+4.03, where its 4 parameters cost 4 ln 30 = 13.6; before session 15's line search in the slowing "
                             "torque, k = 1.56 and +15.66. On 10 + 10 tests (seed 3, 5 folds) it is accepted, size 0.0543 Nm "
                             "against a planted 0.0514 (README)",
}


@pytest.mark.parametrize("form", [_case(f, FAILS.get(f)) for f in sorted(FORMS)])
def test_diagnose_names_the_nearest_effect_and_its_size(campaigns: dict, form: str) -> None:
    folder, truth = campaigns[form]
    spec = FORMS[form]
    if not _existing((spec.nearest, *spec.also_near)):
        pytest.skip(f"the library has no {spec.nearest} yet")
    rep, lab = _diagnose(folder, form)
    named = [e for e in rep["accepted"] if e in (spec.nearest, *spec.also_near)]
    msg = (f"accepted {rep['accepted']}, candidates "
           + "; ".join(f"{r['effect']}: dBIC {r['delta_bic']:+.2f}, held-out {r['heldout_loss']}, params {r['params']}" for r in rep["candidates"]))
    assert named, msg
    eff = named[0]
    fitted = effect_size(twin_runs(lab, rep), library_law(eff, rep["final_model"]["effects"][eff]))
    planted = truth["planted_size"]
    print(f"{form}: accepted {rep['accepted']}; {eff} {rep['final_model']['effects'][eff]}: size {fitted['mean_Nm']:.4f} Nm "
          f"(RMS {fitted['rms_Nm']:.4f}) against planted {planted['mean_Nm']:.4f} Nm (RMS {planted['rms_Nm']:.4f}); "
          f"population {rep['final_model']['population']}, base {rep['final_model']['base']}")
    assert fitted["mean_Nm"] == pytest.approx(planted["mean_Nm"], rel=0.2), (
        f"{eff} {rep['final_model']['effects'][eff]}: size {fitted['mean_Nm']:.4f} Nm (RMS {fitted['rms_Nm']:.4f}) against planted "
        f"{planted['mean_Nm']:.4f} Nm (RMS {planted['rms_Nm']:.4f}); {msg}")
    assert math.isfinite(fitted["rms_Nm"])
