"""The campaign diagnose's line searches from a fit's optimum (``identify/polish.py``), on
objectives whose minimum is known: a valley along the engagement offset with a narrow,
moving valley in the slowing torque, as the lab's objective has (module docstring)."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import pytest
from capper_tune.identify import polish as pol


class Valley:
    """value = 1e4 (st - 0.71 - 0.001 off)^2 + 0.5 (off - 4)^2 - 55: the minimum at offset 4
    deg and slowing torque 0.714 Nm; alpha_mean falls with the offset."""

    def __init__(self) -> None:
        self.calls: list[dict[str, float]] = []

    def profile(self, p: dict[str, float]) -> SimpleNamespace:
        self.calls.append(dict(p))
        off, st = p["engagement_offset_deg"], p["slowing_torque_Nm"]
        v = 1e4 * (st - 0.71 - 0.001 * off) ** 2 + 0.5 * (off - 4.0) ** 2 - 55.0
        return SimpleNamespace(value=v, mean=1.0 + 0.03 * off, sd=0.05, alpha=[1.0])


def test_line_searches_walk_the_offset_valley_and_its_slowing_torque() -> None:
    """From offset 13 deg and 0.706 Nm (value -7.7, the lab's stuck point in form), the
    grid finds the offset's basin, Brent its bottom, then the slowing torque's line the
    narrow valley: within 0.3 deg and 4 mNm of the minimum, every other parameter held."""
    cf = Valley()
    start = {"slowing_torque_Nm": 0.706, "engagement_offset_deg": 13.0, "axial_load.preload_N": 40.0}
    point, pf, at_start, n = pol.polish(cf, start)  # type: ignore[arg-type]
    assert at_start.value == pytest.approx(1e4 * (0.706 - 0.723) ** 2 + 0.5 * 81 - 55)
    assert point["engagement_offset_deg"] == pytest.approx(4.0, abs=0.3)
    assert point["slowing_torque_Nm"] == pytest.approx(0.714, abs=0.004)
    assert point["axial_load.preload_N"] == 40.0
    assert pf.value < -54.9 and pf.value == cf.profile(point).value
    assert n == len(cf.calls) - 2  # the start and the check above are not counted
    per_offset = pol.GRID_SLOWING_TRIALS + 2  # Brent may evaluate once more than its maxiter
    assert n <= pol.OFFSET_GRID * per_offset + pol.MAX_CYCLES * (pol.REFINE_TRIALS + 8 + 2)
    assert start["engagement_offset_deg"] == 13.0  # not changed in place


def test_effect_parameters_take_their_lines_and_the_cycle_repeats() -> None:
    """A preload (linear, range 0-300 N) whose best value, 52 N, moves the offset's
    optimum (off* = 4 + 0.1 (F0 - 40)): the first cycle's offset line is off by 1.2 deg
    after the preload's line, so a second cycle runs, and both end within tolerance; a
    log parameter (stiffness) walks within its factor."""

    class Coupled(Valley):
        def profile(self, p: dict[str, float]) -> SimpleNamespace:
            base = super().profile(p)
            f0, k = p["axial_load.preload_N"], p["axial_load.stiffness_N_per_m"]
            off_star = 4.0 + 0.1 * (f0 - 40.0)
            v = base.value - 0.5 * (p["engagement_offset_deg"] - 4.0) ** 2 + 0.5 * (p["engagement_offset_deg"] - off_star) ** 2
            return SimpleNamespace(value=v + 0.02 * (f0 - 52.0) ** 2 + 30.0 * (math.log(k / 3.0e4)) ** 2, mean=base.mean, sd=0.05, alpha=[1.0])

    space = {"slowing_torque_Nm": (0.2, 1.6, False), "engagement_offset_deg": (-30.0, 30.0, False),
             "axial_load.stiffness_N_per_m": (5e3, 5e5, True), "axial_load.preload_N": (0.0, 300.0, False)}
    start = {"slowing_torque_Nm": 0.706, "engagement_offset_deg": 13.0, "axial_load.stiffness_N_per_m": 4.0e4, "axial_load.preload_N": 40.0}
    point, pf, _s, _n = pol.polish(Coupled(), start, space)  # type: ignore[arg-type]
    assert point["axial_load.preload_N"] == pytest.approx(52.0, abs=1.0)
    assert point["engagement_offset_deg"] == pytest.approx(4.0 + 0.1 * (point["axial_load.preload_N"] - 40.0), abs=0.4)
    assert point["axial_load.stiffness_N_per_m"] == pytest.approx(3.0e4, rel=0.02)
    assert pf.value < -54.5


def test_the_grid_follows_the_slowing_torques_moving_valley() -> None:
    """The lab's fold 1 in form: the slowing torque's narrow valley moves by 4 mNm a degree
    of offset, so with the slowing torque held at the start's 0.68 Nm every grid offset far
    from the start's 17 deg scores worse than it. The slowing torque's line at each grid
    offset finds the basin anyway (the grid point at 0 deg). The lines that follow hold one
    parameter each, so along this diagonal valley they end short of its bottom at 4 deg:
    within one third of a grid step, and within 5 of the minimum's value."""

    class Moving(Valley):
        def profile(self, p: dict[str, float]) -> SimpleNamespace:
            off, st = p["engagement_offset_deg"], p["slowing_torque_Nm"]
            v = 1e5 * (st - 0.68 - 0.004 * (off - 17.0)) ** 2 + 0.5 * (off - 4.0) ** 2 - 55.0
            return SimpleNamespace(value=v, mean=1.0, sd=0.05, alpha=[1.0])

    cf = Moving()
    start = {"slowing_torque_Nm": 0.68, "engagement_offset_deg": 17.0}
    assert min(cf.profile({**start, "engagement_offset_deg": x}).value for x in (-30, -20, -10, 0, 10, 20, 30)) > cf.profile(start).value
    point, pf, _s, _n = pol.polish(cf, start)  # type: ignore[arg-type]
    assert point["engagement_offset_deg"] == pytest.approx(4.0, abs=10.0 / 3.0)
    assert point["slowing_torque_Nm"] == pytest.approx(0.68 + 0.004 * (point["engagement_offset_deg"] - 17.0), abs=0.002)
    assert pf.value < -50.0


class TwoBasins(Valley):
    """The lab's fold 1 in form (README, "Where the held-out torque-angle RMS goes"): a deep
    basin at offset 0 deg and mu_r 2.2 mm, a shallow one at 17 deg, and mu_r's optimum
    falling with the offset, mu*(off) = 2.2 mm exp(-off / 40). Held at the start's mu_r,
    every grid offset scores worse than the start; with mu_r's line there, offset 0 wins."""

    MU0 = 2.2e-3

    def profile(self, p: dict[str, float]) -> SimpleNamespace:
        self.calls.append(dict(p))
        off, st, mu = p["engagement_offset_deg"], p["slowing_torque_Nm"], p["top_load_friction.mu_r_m"]
        wells = -70.0 * math.exp(-(off**2) / 50.0) - 10.0 * math.exp(-((off - 17.0) ** 2) / 32.0)
        v = 1e4 * (st - 0.71 - 0.001 * off) ** 2 + wells + 500.0 * math.log(mu / (self.MU0 * math.exp(-off / 40.0))) ** 2
        return SimpleNamespace(value=v, mean=1.0 + 0.05 * off, sd=0.05, alpha=[1.0])


_TWO_SPACE = {"slowing_torque_Nm": (0.2, 1.6, False), "engagement_offset_deg": (-30.0, 30.0, False),
              "top_load_friction.mu_r_m": (1e-5, 1e-2, True)}


def test_the_grid_takes_the_effect_lines_at_each_offset() -> None:
    """From the shallow basin (offset 17 deg, mu_r at its optimum there, value about -10),
    the effect lines at the grid's offsets reach the deep basin: offset within 1 deg of 0,
    mu_r within 3 % of 2.2 mm, value below -69."""
    cf = TwoBasins()
    start = {"slowing_torque_Nm": 0.727, "engagement_offset_deg": 17.0, "top_load_friction.mu_r_m": TwoBasins.MU0 * math.exp(-17.0 / 40.0)}
    v0 = cf.profile(start).value
    held = [cf.profile({**start, "engagement_offset_deg": float(x), "slowing_torque_Nm": 0.71 + 0.001 * x}).value for x in range(-30, 31, 10)]
    assert min(held) > v0 > -11.0  # the grid alone cannot see the deep basin
    point, pf, _s, _n = pol.polish(cf, start, _TWO_SPACE)  # type: ignore[arg-type]
    assert point["engagement_offset_deg"] == pytest.approx(0.0, abs=1.0)
    assert point["top_load_friction.mu_r_m"] == pytest.approx(TwoBasins.MU0, rel=0.03)
    assert pf.value < -69.0


def test_without_the_grids_effect_lines_the_search_stays_in_the_shallow_basin(monkeypatch: pytest.MonkeyPatch) -> None:
    """The same start with GRID_EFFECT_TRIALS = 0 (the line searches before session 25)
    ends in the shallow basin: what the test above guards against."""
    monkeypatch.setattr(pol, "GRID_EFFECT_TRIALS", 0)
    start = {"slowing_torque_Nm": 0.727, "engagement_offset_deg": 17.0, "top_load_friction.mu_r_m": TwoBasins.MU0 * math.exp(-17.0 / 40.0)}
    point, pf, _s, _n = pol.polish(TwoBasins(), start, _TWO_SPACE)  # type: ignore[arg-type]
    assert point["engagement_offset_deg"] > 8.0 and pf.value > -20.0


def test_a_point_at_the_minimum_stays() -> None:
    cf = Valley()
    start = {"slowing_torque_Nm": 0.714, "engagement_offset_deg": 4.0}
    point, pf, at_start, _n = pol.polish(cf, start)  # type: ignore[arg-type]
    assert point == start and pf is at_start


def test_only_folds_with_a_better_point_predict_again() -> None:
    """Fold 1 starts off the minimum and moves: its held-out test is predicted again from
    the new point at its alpha_mean, its row records the move and loses the jackknife's
    borrowed point; fold 2 starts at the minimum and keeps its prediction and row."""

    @dataclasses.dataclass
    class Fo:  # the fields of FitOutcome that polish_folds reads and replaces
        shared: dict
        profile: SimpleNamespace
        jackknife_shared: dict | None = None

    fits = [Fo({"slowing_torque_Nm": 0.706, "engagement_offset_deg": 13.0}, SimpleNamespace(value=0.0), {"x": 1.0}),
            Fo({"slowing_torque_Nm": 0.714, "engagement_offset_deg": 4.0}, SimpleNamespace(value=-55.0))]
    cases = [SimpleNamespace(test=1), SimpleNamespace(test=2)]
    fold_of = {1: 0, 2: 1}
    pred = {1: {"after": {"m": 1.0}}, 2: {"after": {"m": 2.0}}}
    rows = [{"fold": 1, "held_out": [1], **fits[0].shared, "alpha_mean": 1.4, "alpha_sd": 0.1, "settings": {"a": 1.0},
             "jackknife_point": {"fold": 2}},
            {"fold": 2, "held_out": [2], **fits[1].shared, "alpha_mean": 1.1, "alpha_sd": 0.1}]
    row2 = rows[1]
    calls = []

    def predict(held, fo, point, mean):  # type: ignore[no-untyped-def]
        calls.append(([c.test for c in held], dict(point), mean))
        return [{"m": -1.0}]

    new, n = pol.polish_folds(fits, cases, fold_of, lambda fo: Valley(), predict, pred, rows, lambda *_: None)  # type: ignore[arg-type]
    assert n > 0 and len(calls) == 1
    (held, point, mean), = calls
    assert held == [1] and point == new[0].shared and mean == pytest.approx(1.0 + 0.03 * point["engagement_offset_deg"])
    assert pred == {1: {"after": {"m": -1.0}}, 2: {"after": {"m": 2.0}}}
    assert new[0].jackknife_shared is None and new[1] is fits[1]
    assert rows[0]["polished"]["to"] < rows[0]["polished"]["from"] and "jackknife_point" not in rows[0]
    assert rows[0]["settings"] == {"a": 1.0} and rows[0]["engagement_offset_deg"] == point["engagement_offset_deg"]
    assert rows[1] is row2


def test_the_final_model_starts_from_its_point_and_the_best_fold_optimum() -> None:
    """The final model's line searches start from its own point and, where one scores
    lower on the objective on all the tests, from the best of the folds' optima; its own
    point's profile is returned for the comparison."""
    cf = Valley()
    own = {"slowing_torque_Nm": 0.706, "engagement_offset_deg": 13.0}
    near = {"slowing_torque_Nm": 0.714, "engagement_offset_deg": 4.5}
    far = {"slowing_torque_Nm": 0.69, "engagement_offset_deg": 20.0}
    starts, own_pf = pol.final_starts(cf, own, [far, near])  # type: ignore[arg-type]
    assert [p for _, p in starts] == [own, near] and starts[1][0].startswith("fold 2's optimum")
    assert own_pf.value == cf.profile(own).value
    starts, _pf = pol.final_starts(cf, near, [far, own])  # type: ignore[arg-type]
    assert [p for _, p in starts] == [near]  # no fold's optimum scores better: its own point alone
    assert [p for _, p in pol.final_starts(cf, own, [])[0]] == [own]


def test_the_accepted_model_is_polished_before_the_next_round(monkeypatch: pytest.MonkeyPatch) -> None:
    """``polish_full``: the accepted model's fit on all the tests, stuck in the shallow
    basin, leaves it for the deep one before the next round screens from it (its profile
    the objective's at the new point); a fit already at the minimum comes back as it is."""

    @dataclasses.dataclass
    class Fo:  # the fields of FitOutcome that polish_full reads and replaces
        shared: dict
        profile: SimpleNamespace
        cases: list

    cf = TwoBasins()
    monkeypatch.setattr(pol, "CampaignFit", lambda *a, **k: cf)
    s = SimpleNamespace(prior_cv=0.1, fidelity="averaged", mean_prior=None, progress=False, log=lambda *_: None)
    model = ["axial_load", "top_load_friction"]
    start = {"slowing_torque_Nm": 0.727, "engagement_offset_deg": 17.0, "top_load_friction.mu_r_m": TwoBasins.MU0 * math.exp(-17.0 / 40.0),
             "axial_load.stiffness_N_per_m": 4e4, "axial_load.preload_N": 50.0}
    full = Fo(dict(start), cf.profile(start), [])
    new = pol.polish_full(s, model, full)  # type: ignore[arg-type]
    assert new.shared["engagement_offset_deg"] == pytest.approx(0.0, abs=1.0)
    assert new.shared["top_load_friction.mu_r_m"] == pytest.approx(TwoBasins.MU0, rel=0.03)
    assert new.profile.value < -69.0 and new.profile.value == cf.profile(new.shared).value
    assert full.shared == start  # the round's own fit is not changed in place
    again = pol.polish_full(s, model, new)  # type: ignore[arg-type]
    assert again.profile.value <= new.profile.value and new.profile.value - again.profile.value < pol.CYCLE_GAIN
    # where the line searches find nothing better, the round's own fit stays, the same object
    monkeypatch.setattr(pol, "polish", lambda cf, first, space, tick: (dict(first), cf.profile(first), cf.profile(first), 1))
    assert pol.polish_full(s, model, new) is new  # type: ignore[arg-type]
