"""The pieces of diagnose's scoring: the typical held-out loss, the evidence, the search
space's unit-cube map."""

from __future__ import annotations

import math

import pytest
from capper_tune.identify.diagnose.scoring import DIAG_SCALES, diag_loss, evidence_of, heldout_loss
from capper_tune.identify.diagnose.search import _from_unit, _popsize, _to_unit


def _metrics(scale: float) -> dict[str, float]:
    """Every diagnose term at ``scale`` times its resolution: loss = 5 scale^2."""
    return {k: scale * s for k, s in DIAG_SCALES.items()}


def test_diag_loss_is_the_sum_of_squared_scaled_terms():
    assert diag_loss(_metrics(1.0)) == pytest.approx(len(DIAG_SCALES))
    assert diag_loss(_metrics(2.0)) == pytest.approx(4 * len(DIAG_SCALES))
    m = _metrics(0.0)
    m["final_angle_error_deg"] = float("nan")  # a metric that could not be formed
    assert diag_loss(m) >= 1e4


def test_heldout_loss_is_the_geometric_mean_of_one_plus_loss():
    ms = [_metrics(1.0), _metrics(3.0)]  # losses 5 and 45
    assert heldout_loss(ms) == pytest.approx(math.sqrt(6 * 46) - 1)
    # equal losses: the typical loss is that loss
    assert heldout_loss([_metrics(2.0)] * 7) == pytest.approx(diag_loss(_metrics(2.0)))


def test_one_test_far_off_does_not_decide():
    good = [_metrics(1.0)] * 18
    far = _metrics(1000.0)  # a regime flip: loss 5e6
    h_cur = heldout_loss([_metrics(2.0)] * 19)  # 20 on every test
    h_cand = heldout_loss([*good, far])  # 5 on 18 tests, one far off
    # the arithmetic mean would call this candidate vastly worse; per-test ratios do not
    assert sum(diag_loss(m) for m in [*good, far]) / 19 > 1e5
    assert evidence_of(h_cand, h_cur) > 0.25


def test_evidence_is_zero_for_the_same_model_and_bounded_by_one():
    assert evidence_of(12.0, 12.0) == 0.0
    assert evidence_of(0.0, 9.0) == pytest.approx(0.9)
    assert evidence_of(30.0, 9.0) < 0.0
    assert evidence_of(0.0, 1e12) < 1.0


@pytest.mark.parametrize("lo,hi,log", [(0.2, 1.6, False), (5e3, 5e5, True), (-30.0, 30.0, False)])
def test_unit_cube_map_round_trips_and_clips(lo, hi, log):
    for u in (0.0, 0.13, 0.5, 0.999, 1.0):
        v = _from_unit(u, lo, hi, log)
        assert lo <= v <= hi
        assert _to_unit(v, lo, hi, log) == pytest.approx(u, abs=1e-12)
    assert _from_unit(-0.5, lo, hi, log) == pytest.approx(lo)
    assert _from_unit(1.5, lo, hi, log) == pytest.approx(hi)
    if log:  # the geometric middle
        assert _from_unit(0.5, lo, hi, log) == pytest.approx(math.sqrt(lo * hi))


def test_population_is_even_and_grows_with_dimension():
    sizes = [_popsize(d) for d in range(1, 10)]
    assert all(n % 2 == 0 for n in sizes)
    assert sizes == sorted(sizes) and sizes[0] >= 4


def test_a_pair_must_beat_its_brought_effect_alone():
    """top_load_friction tried with axial_load clears the bars against the round's null and,
    to be accepted, also against axial_load tried alone (the numbers of the planted top
    load, seed 3, pass; a pair no better than the load alone does not)."""
    from capper_tune.identify.diagnose.run import _adds_to_brought
    from capper_tune.identify.diagnose.scoring import CandidateResult, Model

    def r(name, h, dbic, brought=()):
        return CandidateResult(name, Model({}), 0.0, h, 0.0, dbic, brought=brought)

    alone = r("axial_load", 142.9, 6093.0)
    pair = r("top_load_friction", 1.81, -6198.0, ("axial_load",))
    assert _adds_to_brought(pair, [alone, pair])
    assert _adds_to_brought(alone, [alone, pair])
    assert _adds_to_brought(pair, [pair])  # nothing alone to compare with
    same = r("top_load_friction", 1.75, -400.0, ("axial_load",))
    assert not _adds_to_brought(same, [r("axial_load", 1.80, -390.0), same])  # evidence 0.02
    worse_bic = r("top_load_friction", 1.0, -400.0, ("axial_load",))
    assert not _adds_to_brought(worse_bic, [r("axial_load", 1.80, -395.0), worse_bic])  # dBIC -5
