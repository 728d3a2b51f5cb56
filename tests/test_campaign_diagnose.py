"""The campaign diagnose (``capper-tune diagnose --tests SPEC``).

Fast: the delete-a-fold jackknife against its formula (covariance, t intervals, the log
parameters, the bound rule, the draws' moments); the search space and the flat parameter
split; the CLI's exit-2 errors naming their flag.

Slow: small own-model campaigns (the project's generator, so they show the machinery,
not the method on foreign data; tests/test_campaign_misspecified.py and the README's
shared campaigns do that): a planted dry friction is named, and its size recovered; the
report holds the issue's contract keys.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from capper_tune.cli import main
from capper_tune.errors import InputError
from capper_tune.identify import campaign as camp
from capper_tune.identify import campaign_diagnose as cd
from capper_tune.identify.metrics import METRICS
from scipy.stats import t as student

#: the bundled lab (the package's own copy; a fresh clone has no ../shared)
LAB = Path(__file__).resolve().parents[1] / "python" / "capper_tune" / "data" / "lab"

SPACE = {"slowing_torque_Nm": (0.2, 1.6, False), "coulomb_friction.torque_Nm": (0.0, 0.5, False),
         "top_load_friction.mu_r_m": (1e-4, 2e-2, True)}  # fmt: skip


def _fo(**shared: float) -> SimpleNamespace:
    return SimpleNamespace(shared=dict(shared))


def _folds(rows: list[tuple[float, float, float]]) -> list[SimpleNamespace]:
    return [_fo(**{"slowing_torque_Nm": a, "coulomb_friction.torque_Nm": b, "top_load_friction.mu_r_m": c}) for a, b, c in rows]


ROWS = [(0.50, 0.080, 2e-3), (0.52, 0.075, 2.2e-3), (0.49, 0.085, 1.8e-3), (0.51, 0.079, 2.1e-3), (0.48, 0.081, 1.9e-3)]
FULL = {"slowing_torque_Nm": 0.50, "coulomb_friction.torque_Nm": 0.080, "top_load_friction.mu_r_m": 2e-3}


def test_jackknife_covariance_and_intervals_follow_the_formula() -> None:
    jk = cd.Jackknife.of(_fo(**FULL), _folds(ROWS), SPACE)
    th = np.array([[a, b, math.log(c)] for a, b, c in ROWS])
    k = len(ROWS)
    want = (k - 1) / k * (th - th.mean(0)).T @ (th - th.mean(0))
    np.testing.assert_allclose(jk.cov, want, rtol=1e-12, atol=0)
    iv = jk.intervals(SPACE)
    q = student.ppf(0.975, k - 1)
    sd = math.sqrt(want[1, 1])
    u = iv["coulomb_friction.torque_Nm"]
    assert u["lo95"] == pytest.approx(0.080 - q * sd, rel=1e-12) and u["hi95"] == pytest.approx(0.080 + q * sd, rel=1e-12)
    assert u["identifiable"] is True
    # a log parameter: symmetric on the log, so the interval is geometric about the value
    m = iv["top_load_friction.mu_r_m"]
    assert m["lo95"] * m["hi95"] == pytest.approx(2e-3**2, rel=1e-9)
    assert m["hi95"] / 2e-3 == pytest.approx(math.exp(q * math.sqrt(want[2, 2])), rel=1e-9)
    # base parameters are keyed base.<name>
    assert "base.slowing_torque_Nm" in iv
    corr = jk.correlation()
    c = np.array(corr["matrix"], dtype=float)
    np.testing.assert_allclose(np.diag(c), 1.0, atol=1e-12)
    np.testing.assert_allclose(c, c.T, atol=1e-12)


def test_an_interval_that_reaches_its_bound_is_not_identifiable() -> None:
    # the friction's folds spread over 0 (its bound and "off"): not identifiable
    rows = [(0.50, 0.004, 2e-3), (0.52, 0.0, 2.2e-3), (0.49, 0.010, 1.8e-3), (0.51, 0.001, 2.1e-3), (0.48, 0.006, 1.9e-3)]
    full = dict(FULL, **{"coulomb_friction.torque_Nm": 0.004})
    iv = cd.Jackknife.of(_fo(**full), _folds(rows), SPACE).intervals(SPACE)
    assert iv["coulomb_friction.torque_Nm"]["identifiable"] is False
    assert iv["base.slowing_torque_Nm"]["identifiable"] is True


def test_a_phase_is_an_angle_on_the_circle_for_the_jackknife() -> None:
    """Fold phases of 3.10, -3.12, 3.12, -3.10 and 3.14 rad around a full fit's 3.13 are
    0.08 rad apart on the circle, not 6.2: the interval is the circle's (width well under
    pi, identifiable, though its centre sits by the range's end); linear, the same five
    estimates would span the whole range. The draws stay on the circle, inside the range."""
    from capper_tune.identify.jackknife import Jackknife

    key = "engagement_periodic_torque.phase_rad"
    base = {"slowing_torque_Nm": 0.6, "engagement_offset_deg": 0.0}
    sp = camp.space_for(["engagement_periodic_torque"])
    others = {"engagement_periodic_torque.amplitude_Nm": 0.08, "engagement_periodic_torque.harmonic_per_rev": 4.0,
              "engagement_periodic_torque.mean_Nm": 0.07}
    full = _fo(**base, **others, **{key: 3.13})
    phases = [3.10, -3.12, 3.12, -3.10, 3.14]
    folds = [_fo(**base, **others, **{key: p}) for p in phases]
    jk = Jackknife.of(full, folds, sp)  # type: ignore[arg-type]
    iv = jk.intervals(sp)[key]
    unwrapped = np.array([3.10, 2 * math.pi - 3.12, 3.12, 2 * math.pi - 3.10, 3.14])
    sd = math.sqrt(4 / 5 * np.sum((unwrapped - unwrapped.mean()) ** 2))
    q = float(student.ppf(0.975, 4))
    assert iv["lo95"] == pytest.approx(3.13 - q * sd) and iv["hi95"] == pytest.approx(3.13 + q * sd)
    assert iv["identifiable"]
    draws = jk.draw(full.shared, sp, 500, np.random.default_rng(0))
    ph = np.array([d[key] for d in draws])
    assert ph.min() >= sp[key][0] and ph.max() <= sp[key][1]
    assert (ph < 0).any() and (ph > 3.0).any()  # both ends of the range: round the circle
    assert abs(np.angle(np.mean(np.exp(1j * ph))) - 3.13) < 0.05


def test_jackknife_draws_have_its_moments_and_stay_in_bounds() -> None:
    jk = cd.Jackknife.of(_fo(**FULL), _folds(ROWS), SPACE)
    rng = np.random.default_rng(0)
    n = 4000
    d = jk.draw(FULL, SPACE, n, rng)
    x = np.array([[p["slowing_torque_Nm"], p["coulomb_friction.torque_Nm"], math.log(p["top_load_friction.mu_r_m"])] for p in d])
    se = np.sqrt(np.diag(jk.cov) / n)
    assert np.all(np.abs(x.mean(0) - jk.center) < 4 * se)
    np.testing.assert_allclose(np.cov(x.T, bias=True), jk.cov, rtol=0.15, atol=1e-12)
    for p in d:
        for k, (lo, hi, _) in SPACE.items():
            assert lo <= p[k] <= hi


def test_space_and_split() -> None:
    sp = camp.space_for(["coulomb_friction"])
    assert set(sp) == {"slowing_torque_Nm", "engagement_offset_deg", "coulomb_friction.torque_Nm"}
    assert sp["coulomb_friction.torque_Nm"][:2] == (0.0, 0.5)
    base, eff = camp.split_params({"slowing_torque_Nm": 0.5, "coulomb_friction.torque_Nm": 0.08}, {"viscous_friction": {"b_Nms_per_rad": 1e-3}})
    assert base == {"slowing_torque_Nm": 0.5}
    assert eff == {"coulomb_friction": {"torque_Nm": 0.08}, "viscous_friction": {"b_Nms_per_rad": 1e-3}}
    with pytest.raises(InputError) as e:
        camp.space_for(["no_such_effect"])
    assert e.value.key == "--candidates"
    with pytest.raises(InputError) as e:
        cd._candidates(["coulomb_friction", "bogus"])
    assert "bogus" in str(e.value) and e.value.key == "--candidates"


def test_warm_points_put_new_parameters_inside_their_range() -> None:
    sp = camp.space_for(["coulomb_friction"])
    pts = cd._warm_points({"slowing_torque_Nm": 0.6, "engagement_offset_deg": 3.0}, sp)
    assert [p["coulomb_friction.torque_Nm"] for p in pts] == pytest.approx([0.05, 0.175, 0.325])
    assert all(p["slowing_torque_Nm"] == 0.6 and p["engagement_offset_deg"] == 3.0 for p in pts)


def test_rescore_takes_each_candidate_against_the_best_model_point_known() -> None:
    """Two candidates whose searches, with their effect taken out, score the model at 990
    and 1010 against its own fit's 1000: both are scored against 990, so the first one's
    10 (its search moved the model's parameters) is not counted as its effect's. Where no
    such point beats the model's fit, the Delta BIC stays as it was."""
    from capper_tune.identify.screening import rescore

    kappa, n_obs = 2.0, 100
    def cand(name: str, value: float) -> tuple[float, list[str], SimpleNamespace, dict]:
        p = len(camp.space_for([name])) - len(camp.SHARED_PARAMS)
        d = (value - 1000.0) / kappa + p * math.log(n_obs)
        return (d, [name], SimpleNamespace(profile=SimpleNamespace(value=value), name=name), {"delta_bic": d})

    scr = [cand("coulomb_friction", 970.0), cand("axial_load", 960.0)]
    without = {"coulomb_friction": 990.0, "axial_load": 1010.0}
    ref = rescore(scr, 1000.0, kappa, n_obs, lambda fo: without[fo.name])
    assert ref == 990.0
    assert scr[0][0] == pytest.approx((970.0 - 990.0) / kappa + 1 * math.log(n_obs))
    assert scr[1][0] == pytest.approx((960.0 - 990.0) / kappa + 2 * math.log(n_obs))
    assert all(row["delta_bic"] == d for d, _g, _f, row in scr)
    assert [row["model_value_without"] for *_, row in scr] == [990.0, 1010.0]
    scr2 = [cand("coulomb_friction", 970.0)]
    before = scr2[0][0]
    assert rescore(scr2, 1000.0, kappa, n_obs, lambda fo: 1005.0) == 1000.0
    assert scr2[0][0] == before


def test_final_model_takes_the_best_point_of_its_form_the_last_round_found() -> None:
    """Two candidates' searches, their effects taken out, score the model at 95 and 80
    against its own fit's 120: the final model is the second's point, the model's keys
    only (the candidate's own parameter dropped), re-profiled; the record names it."""
    import dataclasses

    @dataclasses.dataclass
    class Fo:  # the fields of FitOutcome that _best_point reads and replaces
        shared: dict
        profile: SimpleNamespace

    full = Fo({"slowing_torque_Nm": 0.70, "engagement_offset_deg": 20.0}, SimpleNamespace(value=120.0))
    a = Fo({"slowing_torque_Nm": 0.66, "engagement_offset_deg": 18.0, "viscous_friction.b_Nms_per_rad": 1e-4}, SimpleNamespace(value=90.0))
    b = Fo({"slowing_torque_Nm": 0.61, "engagement_offset_deg": 15.0, "coulomb_friction.torque_Nm": 0.01}, SimpleNamespace(value=70.0))
    screened = [(-3.0, ["viscous_friction"], a, {"model_value_without": 95.0}),
                (-9.0, ["coulomb_friction"], b, {"model_value_without": 80.0})]
    seen = []

    def profile(fo: Fo, cen: list[float]) -> SimpleNamespace:
        seen.append((dict(fo.shared), list(cen)))
        return SimpleNamespace(value=80.0)

    point, info = cd._best_point(full, screened, {"slowing_torque_Nm": (0.2, 1.2), "engagement_offset_deg": (-30.0, 30.0)}, 1,
                                 profile, [1.0, 1.1], lambda *_: None)
    assert point.shared == {"slowing_torque_Nm": 0.61, "engagement_offset_deg": 15.0}
    assert seen == [(point.shared, [1.0, 1.1])] and point.profile.value == 80.0
    assert info == {"round": 2, "search": "coulomb_friction", "value": 80.0, "fit_value": 120.0, "group": ["coulomb_friction"], "fit": b}
    assert full.shared["slowing_torque_Nm"] == 0.70  # the model's own fit is not changed in place


def test_final_model_takes_a_folds_optimum_that_scores_better_on_all_the_tests() -> None:
    """The model's own point scores 30 on all the tests (re-profiled on the model's grids),
    fold 1's optimum 40 and fold 2's -5: the final model is fold 2's point, re-profiled,
    and the record names it. Where no fold's optimum is better, nothing moves."""
    import dataclasses

    @dataclasses.dataclass
    class Fo:  # the fields of FitOutcome that best_of_folds reads and replaces
        shared: dict
        profile: SimpleNamespace

    full = Fo({"slowing_torque_Nm": 0.70, "engagement_offset_deg": 20.0}, SimpleNamespace(value=111.0))
    folds = [Fo({"slowing_torque_Nm": 0.68, "engagement_offset_deg": 14.0}, SimpleNamespace(value=-8.0)),
             Fo({"slowing_torque_Nm": 0.71, "engagement_offset_deg": 13.0}, SimpleNamespace(value=-22.0))]
    scores = {0.70: 30.0, 0.68: 40.0, 0.71: -5.0}
    seen = []

    def profile(fo: Fo, cen: list[float]) -> SimpleNamespace:
        seen.append((dict(fo.shared), list(cen)))
        return SimpleNamespace(value=scores[fo.shared["slowing_torque_Nm"]], mean=1.5)

    point, info = cd.best_of_folds(full, folds, profile, [1.0, 1.1], lambda *_: None)
    assert point.shared == folds[1].shared and point.shared is not folds[1].shared
    assert point.profile.value == -5.0
    assert info == {"round": None, "search": "fold 2's optimum", "value": -5.0, "fit_value": 30.0}
    assert [sh for sh, _c in seen] == [full.shared, folds[0].shared, folds[1].shared]
    assert all(c == [1.0, 1.1] for _sh, c in seen)
    assert full.shared["slowing_torque_Nm"] == 0.70  # the model's own fit is not changed in place
    scores[0.71] = 31.0
    assert cd.best_of_folds(full, folds, profile, [1.0, 1.1], lambda *_: None) is None


def test_folds_take_the_best_point_of_their_own_search_and_predict_again(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two folds; the candidate's fold searches, its effect taken out, score fold 1's own
    objective better (5 against 10) and fold 2's worse (30 against 20): fold 1 takes that
    point (the model's keys only) and its held-out test is predicted again from it at its
    alpha_mean; fold 2 keeps its fit and its prediction. The objective and the runs are
    stubs with those values; the rule is what is tested."""
    import dataclasses

    @dataclasses.dataclass
    class Fo:
        shared: dict
        profile: SimpleNamespace
        cases: list
        settings: dict
        jackknife_shared: dict | None = None

    cases = [SimpleNamespace(test=1), SimpleNamespace(test=2)]
    off = {"engagement_offset_deg": 10.0}
    own = [Fo({"slowing_torque_Nm": 0.70, **off}, SimpleNamespace(value=10.0, mean=1.0), [cases[1]], {}),
           Fo({"slowing_torque_Nm": 0.72, **off}, SimpleNamespace(value=20.0, mean=1.1), [cases[0]], {})]
    cand = [Fo({"slowing_torque_Nm": 0.60, **off, "coulomb_friction.torque_Nm": 0.01}, SimpleNamespace(value=4.0), [cases[1]], {}),
            Fo({"slowing_torque_Nm": 0.90, **off, "coulomb_friction.torque_Nm": 0.02}, SimpleNamespace(value=25.0), [cases[0]], {})]
    values = {0.70: 10.0, 0.60: 5.0, 0.72: 20.0, 0.90: 30.0}

    class CF:  # the fold objective: a value per slowing torque
        def __init__(self, *_a: object, **_k: object) -> None:
            pass

        def profile(self, shared: dict) -> SimpleNamespace:
            return SimpleNamespace(value=values[shared["slowing_torque_Nm"]], mean=0.9, sd=0.05)

    monkeypatch.setattr(camp, "CampaignFit", CF)
    monkeypatch.setattr(cd, "_with_settings", lambda held, _s: held)
    monkeypatch.setattr(cd, "_full_runs", lambda held, changes, _f: [c["slowing_torque_Nm"] for c in changes])
    monkeypatch.setattr(cd, "_dmetrics", lambda _c, r: {"slowing": r})
    s = object.__new__(cd._Search)
    s.cases, s.fold_of, s.prior_cv, s.fidelity, s.mean_prior, s.log = cases, {1: 0, 2: 1}, 0.1, "averaged", None, lambda *_: None
    s.cv = lambda *_a, **_k: (None, None, cand)
    s.heldout = lambda pred: sum(p["after"]["slowing"] for p in pred.values())
    pred = {1: {"after": {"slowing": 0.70}}, 2: {"after": {"slowing": 0.72}}}
    rows = [{"fold": 1}, {"fold": 2}]
    full_g = SimpleNamespace(profile=SimpleNamespace(alpha=[1.0, 1.1]))
    p2, rows2, fits2, h = s.fold_best_points([], ["coulomb_friction"], full_g, own, pred, rows, 1.0, 1.42)
    assert fits2[0].shared == {"slowing_torque_Nm": 0.60, **off} and fits2[0].profile.value == 5.0
    assert fits2[1] is own[1] and rows2[1] == {"fold": 2}
    assert p2[1]["after"] == {"slowing": 0.60} and p2[2] == pred[2] and p2[2] is not pred[2]
    assert rows2[0]["best_point_of"] == "coulomb_friction" and rows2[0]["alpha_mean"] == 0.9
    assert h == pytest.approx(0.60 + 0.72)
    assert own[0].shared == {"slowing_torque_Nm": 0.70, **off} and pred[1]["after"] == {"slowing": 0.70}  # nothing changed in place


def test_a_fold_whose_search_failed_takes_the_better_point_for_the_jackknife(monkeypatch: pytest.MonkeyPatch) -> None:
    """Three folds of a one-parameter candidate (coulomb_friction): on every fold's own
    objective, V(T_c) = 100 (T_c - 0.08)^2 / 0.01^2 (a fake of the profile). Folds 1 and
    3 found 0.080 and 0.081; fold 2 stopped at 0.02 (V = 3600 against 0 at fold 1's
    optimum: a search failure). Fold 2's jackknife estimate becomes fold 1's optimum, its
    own optimum stays; folds 1 and 3 (1.0 apart, within the margin of 2 ln(5 n)) keep
    theirs, and the jackknife's spread is the data's. At a dispersion of 1000 the margin
    is 1000 times wider and nothing is mended; nor where two folds of three lose."""
    from capper_tune.identify.jackknife import Jackknife

    class FakeFit:
        def __init__(self, cases, *a, **k) -> None:
            pass

        def profile(self, shared):
            return SimpleNamespace(value=100.0 * (shared["coulomb_friction.torque_Nm"] - 0.08) ** 2 / 0.01**2)

    monkeypatch.setattr(camp, "CampaignFit", FakeFit)
    cases = [SimpleNamespace(test=t) for t in range(1, 7)]
    s = SimpleNamespace(cases=cases, fold_of={c.test: (c.test - 1) % 3 for c in cases}, prior_cv=0.1, fidelity="averaged",
                        mean_prior=None, n_obs=30, log=lambda *a: None)
    tc = [0.080, 0.02, 0.081]
    fits = [camp.FitOutcome({"slowing_torque_Nm": 0.6, "engagement_offset_deg": 0.0, "coulomb_friction.torque_Nm": v}, None, None, {}, [], [])
            for v in tc]  # type: ignore[arg-type]
    per_fold: list[dict] = [{} for _ in fits]
    cd._Search._mend_failed_folds(s, fits, per_fold, ["coulomb_friction"], {c.test: 1.0 for c in cases})  # type: ignore[arg-type]
    assert fits[1].shared["coulomb_friction.torque_Nm"] == 0.02
    assert fits[1].jackknife_shared is not None and fits[1].jackknife_shared["coulomb_friction.torque_Nm"] == 0.080
    assert per_fold[1]["jackknife_point"]["fold"] == 1
    assert fits[0].jackknife_shared is None and fits[2].jackknife_shared is None
    assert "jackknife_point" not in per_fold[0] and "jackknife_point" not in per_fold[2]
    sp = camp.space_for(["coulomb_friction"])
    jk = Jackknife.of(fits[0], fits, sp)
    j = jk.names.index("coulomb_friction.torque_Nm")
    th = np.array([0.080, 0.080, 0.081])
    assert jk.cov[j, j] == pytest.approx(2 / 3 * np.sum((th - th.mean()) ** 2))

    def run(tcs: list[float], kappa: float = 1.0) -> list:
        fs = [camp.FitOutcome({"slowing_torque_Nm": 0.6, "engagement_offset_deg": 0.0, "coulomb_friction.torque_Nm": v}, None, None, {}, [], [])
              for v in tcs]  # type: ignore[arg-type]
        cd._Search._mend_failed_folds(s, fs, [{} for _ in fs], ["coulomb_friction"], {c.test: 1.0 for c in cases}, kappa)  # type: ignore[arg-type]
        return [f.jackknife_shared for f in fs]

    # the margin scales with the model's dispersion: at kappa 1000 a gap of 3600 is noise
    assert run(tc, kappa=1000.0) == [None, None, None]
    # two folds of three lose to fold 1: not a minority, every fold keeps its own optimum
    assert run([0.080, 0.02, 0.03]) == [None, None, None]


def test_traced_point_comes_with_its_slowing_torque_line() -> None:
    """The traced start point of a candidate (a dry friction on two bundled tests) and the
    same point at SLOWING_LINE times the model's slowing torque and at the recipe's,
    clipped into the range: four points that differ in the slowing torque only."""
    from capper_tune.io.campaign import load_lab

    lab = load_lab(LAB)
    cases, _, cv = cd.campaign_cases(lab, [6, 16], progress=False, log=lambda *_: None, need=2, what="x")
    s = cd._Search(lab, cases, 2, cv, None, "t", 0, "averaged", False, None, lambda *_: None)
    shared = {"slowing_torque_Nm": 0.5, "engagement_offset_deg": 0.0}
    full = SimpleNamespace(cases=camp._with_settings(cases, camp.campaign_settings(lab, cases)), shared=shared,
                           profile=SimpleNamespace(alpha=np.array([1.0, 1.0])))
    sp = camp.space_for(["coulomb_friction"])
    pts = s.traced_point(full, ["coulomb_friction"], sp)  # type: ignore[arg-type]
    recipe = float(np.median([c.config.recipe.slowing_torque_Nm for c in cases]))
    assert [p["slowing_torque_Nm"] for p in pts] == pytest.approx([0.5, *(0.5 * f for f in cd.SLOWING_LINE), recipe])
    assert len(pts) == 1 + cd.SLOWING_TRIALS
    for p in pts[1:]:
        assert {k: v for k, v in p.items() if k != "slowing_torque_Nm"} == {k: v for k, v in pts[0].items() if k != "slowing_torque_Nm"}
    assert 0.0 < pts[0]["coulomb_friction.torque_Nm"] <= sp["coulomb_friction.torque_Nm"][1]
    lo, hi = sp["slowing_torque_Nm"][:2]
    full.shared = {"slowing_torque_Nm": hi, "engagement_offset_deg": 0.0}
    assert max(p["slowing_torque_Nm"] for p in s.traced_point(full, ["coulomb_friction"], sp)) == hi  # type: ignore[arg-type]


def test_line_search_finds_a_slowing_torque_valley_narrower_than_the_traced_line() -> None:
    """The slowing torque alone, searched from the traced point over the line's bracket
    widened by LINE_WIDEN: on an objective whose valley (at 0.557 Nm, half-width 0.03)
    lies between the traced line's points (0.43 x 0.9, x 1, x 1.1 and the recipe's 0.6,
    where it scores far worse than its minimum), the search lands within its tolerance of
    the valley, in at most LINE_TRIALS trials, with every other parameter held at the
    start and every evaluation a trial of the study."""
    import optuna
    from capper_tune.identify.screening import LINE_WIDEN, line_start

    t0 = 0.4257
    traced = [{"slowing_torque_Nm": v, "engagement_offset_deg": 2.7, "e.amp": 0.097} for v in (t0, 0.9 * t0, 1.1 * t0, 0.6)]
    start, bracket = line_start(traced)
    assert start is traced[0]
    assert bracket == pytest.approx((0.9 * t0 * (1 - LINE_WIDEN), 0.6 * (1 + LINE_WIDEN)))
    assert line_start([]) == (None, None)

    def value(p: dict) -> float:
        return 1e3 * (1.0 - math.exp(-(((p["slowing_torque_Nm"] - 0.557) / 0.03) ** 2))) + 10.0 * abs(p["engagement_offset_deg"] - 2.7)

    assert min(value(p) for p in traced) > 800.0  # the line's own points all miss the valley (its minimum is 0)
    dims = [("slowing_torque_Nm", 0.2, 1.6, False), ("engagement_offset_deg", -30.0, 30.0, False), ("e.amp", 0.0, 0.3, False)]
    study = optuna.create_study()

    def objective(trial: optuna.Trial) -> float:
        return value({k: trial.suggest_float(k, lo, hi) for k, lo, hi, _ in dims})

    camp._line_search(study, objective, 100, None, dims, start, bracket)
    assert 3 <= len(study.trials) <= camp.LINE_TRIALS
    assert study.best_params["slowing_torque_Nm"] == pytest.approx(0.557, abs=camp.LINE_XATOL_NM)
    assert all(t.params["engagement_offset_deg"] == 2.7 and t.params["e.amp"] == 0.097 for t in study.trials)
    # the study's budget caps it too
    capped = optuna.create_study()
    camp._line_search(capped, objective, 2, None, dims, start, bracket)
    assert len(capped.trials) == 2


def test_off_point_is_the_model_with_the_new_effect_off() -> None:
    sp = camp.space_for(["axial_load", "top_load_friction", "slowing_latency", "torque_constant_scale"])
    best = {"slowing_torque_Nm": 0.6, "engagement_offset_deg": 3.0, "axial_load.stiffness_N_per_m": 2e4, "axial_load.preload_N": 50.0}
    (p,) = cd._off_point(best, sp)
    assert {k: p[k] for k in best} == best
    # off inside the range: exactly off; off outside it (mu_r = 0 on a log range): its bound
    assert p["slowing_latency.delay_s"] == 0.0 and p["slowing_latency.filter_s"] == 0.0
    assert p["torque_constant_scale.scale"] == 1.0
    assert p["top_load_friction.mu_r_m"] == sp["top_load_friction.mu_r_m"][0]
    assert cd._off_point(best, camp.space_for(["axial_load"])) == []


@pytest.mark.parametrize("effect", ["slowing_latency", "viscous_friction"])
def test_a_candidate_with_its_off_point_is_never_worse_than_the_model(effect: str, tmp_path: Path) -> None:
    """The screening's nesting: a candidate's fit evaluates the model's own optimum (the new
    effect off) after its search, so its value is at most the model's on the same alpha
    grids, and at the off point it is the model's exactly. (Without that point the
    lab's slowing_latency scored Delta BIC +183 against the model it extends.)"""
    from capper_tune.io.campaign import load_lab

    lab = load_lab(LAB)
    cases, _, prior_cv = cd.campaign_cases(lab, [2, 6, 12, 16], progress=False, log=lambda *_: None, need=3, what="the test")
    st = f"sqlite:///{tmp_path / 's.db'}"
    base = camp.fit_campaign(lab, cases, trials=4, prior_cv=prior_cv, storage=st, study_name="base", progress=False, vert=True)
    centers = list(base.profile.alpha)
    model_value = camp.CampaignFit(base.cases, prior_cv, "averaged", centers=centers, vert=True).profile(base.shared).value
    sp = camp.space_for([effect])
    warm, off = cd._warm_points(base.shared, sp), cd._off_point(base.shared, sp)
    fo = camp.fit_campaign(lab, cases, trials=len(warm) + 1, prior_cv=prior_cv, storage=st, study_name=effect, progress=False,
                           space=sp, warm=warm, centers=centers, explore=0, settings=base.settings, vert=True, last=off)
    assert len(fo.study.trials) == len(warm) + 1
    final = fo.study.trials[-1]
    assert final.params == {k: v for k, v in off[0].items() if k in sp}
    assert final.value == model_value
    assert fo.profile.value <= model_value
    # resumed, the study evaluates nothing again
    again = camp.fit_campaign(lab, cases, trials=len(warm) + 1, prior_cv=prior_cv, storage=st, study_name=effect, progress=False,
                              space=sp, warm=warm, centers=centers, explore=0, settings=base.settings, vert=True, last=off)
    assert len(again.study.trials) == len(warm) + 1 and again.shared == fo.shared


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["diagnose", "--test", "6", "--tests", "1-20"], "--tests"),
        (["diagnose", "--folds", "3"], "--folds"),
        (["diagnose", "--candidates", "coulomb_friction"], "--candidates"),
        (["diagnose", "--tester-prior"], "--tester-prior"),
        (["diagnose", "--tests", "1-99"], "--tests"),
        (["diagnose", "--tests", "1-20", "--candidates", "coulomb_friction,warp_drive"], "--candidates"),
        (["diagnose", "--tests", "1-20", "--folds", "1"], "--folds"),
        (["diagnose", "--interval-draws", "8"], "--interval-draws"),
        (["diagnose", "--tests", "1-20", "--interval-draws", "2"], "--interval-draws"),
    ],
)
def test_cli_errors_exit_2_naming_the_flag(argv: list[str], flag: str, capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main([*argv, "--data", str(LAB), "--storage", f"sqlite:///{tmp_path / 's.db'}"]) == 2
    err = capsys.readouterr().err
    assert flag in err and "Traceback" not in err


# --------------------------------------------------------------------------------------
# slow: an own-model campaign end to end
# --------------------------------------------------------------------------------------


#: the intervals' parameter draws per fold in the slow diagnose tests (the intervals
#: are tested on their own in test_predictive.py; the draws change nothing else)
DRAWS = 8


@pytest.mark.slow
def test_planted_dry_friction_is_named_with_its_size(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Eight tests (four per series) of a machine with an extra dry friction of 0.08 Nm
    whenever the spindle turns (the library's coulomb_friction form, made by the
    project's own model). Candidates: the friction and its rival at one speed, a viscous
    drag. The friction is accepted (lower held-out loss, identifiable), its fitted torque
    within 20 % of the planted one and inside its interval; the report has the contract's
    keys, every held-out test a 90 % interval and a fold."""
    from capper_tune.identify.campaign_plots import campaign_plots, torque_angle_curves
    from capper_tune.io.campaign import load_lab
    from capper_tune.twin.synthetic import generate_campaign

    monkeypatch.chdir(tmp_path)
    generate_campaign(tmp_path / "c", effect="coulomb_friction", effect_params={"torque_Nm": 0.08}, n_low=4, n_high=4, seed=3)
    lab = load_lab(tmp_path / "c")
    rep = cd.run_campaign_diagnose(lab, "all", candidates=["coulomb_friction", "viscous_friction"], folds=4, rounds=2,
                                   storage=f"sqlite:///{tmp_path / 's.db'}", progress=False, log=lambda *_: None, draws=DRAWS)
    assert rep["accepted"] == ["coulomb_friction"], rep["candidates"]
    got = rep["final_model"]["effects"]["coulomb_friction"]["torque_Nm"]
    assert got == pytest.approx(0.08, rel=0.20)
    u = rep["uncertainty"]["coulomb_friction.torque_Nm"]
    assert u["lo95"] <= got <= u["hi95"] and u["identifiable"]
    assert rep["cv"]["heldout_loss_after"] < rep["cv"]["heldout_loss_before"]
    fm = rep["final_model"]
    assert set(fm) >= {"base", "effects", "population", "samples"}
    assert set(fm["population"]) == {"alpha_mean", "alpha_sd"}
    assert set(fm["samples"]) == {str(t) for t in rep["tests_fitted"]}
    for r in rep["tests"]:
        assert 1 <= r["fold"] <= 4
        assert set(r["before"]) == set(r["after"]) >= {*METRICS, "vert_torque_rms_Nm"}
        for k in ("final_wrap_angle_deg", "closure_time_ms"):
            lo, hi = r["interval90"][k]
            assert lo is not None and lo <= hi
            assert k in r["measured"]
    assert set(rep["cv"]) >= {"folds", "heldout_loss_before", "heldout_loss_after"}
    # the free spin: the base model lacks the planted friction there, as a constant (no
    # drag: the campaign is the project's own model); the final model lacks far less
    fs = rep["free_spin"]
    assert fs["base"]["coulomb_Nm"]["value"] == pytest.approx(0.08, rel=0.10)
    assert fs["base"]["viscous_Nms_per_rad"]["lo95"] <= 0.0 <= fs["base"]["viscous_Nms_per_rad"]["hi95"]
    assert abs(fs["final"]["coulomb_Nm"]["value"]) < 0.25 * fs["base"]["coulomb_Nm"]["value"]
    assert fs["base"]["reading"].startswith("the twin lacks a dry friction of +0.0")
    from capper_tune.report_html import write_html
    from capper_tune.summary import campaign_doc

    doc = campaign_doc(rep)
    page = doc.markdown()
    assert page.startswith("# campaign diagnose on tests all") and "**coulomb_friction**" in page
    assert "free spin before contact" in page and fs["base"]["reading"] in page
    html = write_html(tmp_path / "report.html", doc).read_text()
    assert "free spin before contact" in html and "coulomb_friction" in html
    # the torque-angle picture: its curves are the runs behind the report's figures
    paths = campaign_plots(rep, tmp_path / "plots", lab)
    assert [p.name for p in paths] == ["predictions.png", "alphas.png", "torque_angle.png"]
    for cv, row in zip(torque_angle_curves(rep, lab), rep["tests"], strict=True):
        assert cv.test == row["test"]
        assert cv.rms("heldout") == pytest.approx(row["after"]["torque_angle_rms_Nm"], rel=1e-12)
        assert cv.rms("fitted") == pytest.approx(row["fitted"]["torque_angle_rms_Nm"], rel=1e-12)
    for side in ("before", "after"):  # the intervals' draws: weighted, a discrepancy per output
        d = rep["interval_draws"][side]
        assert [f["fold"] for f in d] == [1, 2, 3, 4]
        assert all(f["draws"] == DRAWS and 1.0 <= f["effective_sample_size"] <= f["draws"] and set(f["discrepancy_sd"]) == {"final_wrap_angle_deg", "closure_time_ms"}
                   and min(f["discrepancy_sd"].values()) >= 0.0 for f in d)


def test_fast_vertical_rms_equals_the_diagnose_residual() -> None:
    """The campaign loss's vertical term (numpy) is the single-test diagnose's residual RMS,
    on lab test 6 with an axial load that moves it (and without)."""
    from capper_tune.identify.cases import prepare_cases
    from capper_tune.identify.diagnose.scoring import vert_torque_rms
    from capper_tune.io.campaign import load_lab
    from capper_tune.twin.sim import simulate_batch

    lab = load_lab(LAB)
    (case,) = prepare_cases(lab, [6])
    eff = {"top_load_friction": {"stiffness_N_per_m": 2e4, "preload_N": 60.0, "mu_r_m": 1e-3}}
    runs = simulate_batch([case.config, case.config.replace(effects=eff)])
    meas = camp._measured(case)
    got = [camp.fast_vert_rms(meas, r) for r in runs]
    want = [vert_torque_rms(case, r) for r in runs]
    assert got == pytest.approx(want, rel=1e-12)
    assert abs(want[1] - want[0]) > 0.01  # the axial load shows on the channel
    assert camp.vert_term(0.03) == pytest.approx(1.0) and camp.vert_term(float("nan")) == 1e4


def test_free_spin_term_sees_a_friction_whenever_turning() -> None:
    """At steady speed before contact a dry friction T_c adds T_c to the drive's torque
    (J domega/dt = 0 there): the free-spin error moves by T_c; a friction only while the
    thread is engaged does not move it (the window ends before contact)."""
    from capper_tune.identify.cases import prepare_cases
    from capper_tune.io.campaign import load_lab
    from capper_tune.twin.effects import EFFECTS
    from capper_tune.twin.sim import simulate_batch

    lab = load_lab(LAB)
    cases = prepare_cases(lab, [6, 16])
    for case in cases:
        meas = camp._measured(case)
        lo, hi = meas.fs_window
        assert hi - lo > 0.05 and hi < case.measured[1].t_contact_s
        cfgs = [case.config, case.config.replace(effects={"coulomb_friction": {"torque_Nm": 0.08}})]
        if "engaged_friction" in EFFECTS:
            cfgs.append(case.config.replace(effects={"engaged_friction": {"torque_Nm": 0.08}}))
        e = [camp.fast_free_spin_error(meas, r) for r in simulate_batch(cfgs)]
        assert e[1] - e[0] == pytest.approx(0.08, abs=2e-3)
        if len(e) > 2:
            assert e[2] == pytest.approx(e[0], abs=1e-9)
    assert camp.spin_term(0.01) == pytest.approx(1.0)


def test_tester_prior_is_off_by_default_and_on_with_its_flag() -> None:
    """Without ``--tester-prior`` the search has no prior on the mean, no nominal start point
    and the default budget (the off point's trial and the traced point's slowing-torque line, its
    multiples and the recipe's, on top of the trials of before); with it, the prior N(1, (cv/sqrt(n))^2)
    of the bundled lab's five tester curves and two more trials per candidate."""
    from capper_tune.io.campaign import load_lab

    lab = load_lab(LAB)
    cases, _, cv = cd.campaign_cases(lab, [6, 16, 7], progress=False, log=lambda *_: None, need=3, what="x")
    off = cd._Search(lab, cases, 3, cv, None, "t", 0, "averaged", False, None, print)
    on = cd._Search(lab, cases, 3, cv, None, "t", 0, "averaged", False, None, print, tester_prior=True)
    sp = camp.space_for(["coulomb_friction"])
    assert off.mean_prior is None and off._budget(sp) == cd.TRIALS_BASE + cd.OFF_TRIALS + cd.SLOWING_TRIALS + cd.TRIALS_PER_DIM
    assert on.mean_prior == pytest.approx((1.0, cv / 5**0.5))
    assert on._budget(sp) == off._budget(sp) + cd.TESTER_PRIOR_TRIALS
    assert on.key != off.key
