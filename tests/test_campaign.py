"""The campaign fit (``capper-tune fit --tests SPEC``) and the alignment of a machine whose
drag trips the slowing right at engagement.

Fast: the SPEC parser and its exit-2 errors naming ``--tests``; the population estimate
(EM over per-test loss curves) on curves with a known population.

Slow (a synthetic campaign each, made by the project's own model):
- a viscous drag strong enough that the slowing fires within half a head revolution of
  contact, which the alignment used to refuse ("too little data at head speed around
  contact"): every test is aligned now, its engagement where it was planted;
- a small null campaign with a wide spread of alpha, fitted with few trials and two
  folds: the per-sample alphas track the planted ones, and each held-out test is
  predicted from its fold's population (never its own alpha) by a fold that did not see it.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from capper_tune.cli import main
from capper_tune.errors import InputError
from capper_tune.identify import campaign as camp
from capper_tune.identify import campaign_run as camp_run
from capper_tune.identify.align import align_lab, align_trace
from capper_tune.identify.testspec import parse_tests, spec_label
from capper_tune.io.campaign import load_lab

TESTS = list(range(1, 21))


# --------------------------------------------------------------------------------------
# the SPEC parser
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "want"),
    [
        ("1-20", TESTS),
        ("all", TESTS),
        ("ALL", TESTS),
        ("1-5,11-15", [1, 2, 3, 4, 5, 11, 12, 13, 14, 15]),
        (" 7 , 3,9-10 ", [3, 7, 9, 10]),
        ("6", [6]),
    ],
)
def test_spec_parses(spec: str, want: list[int]) -> None:
    assert parse_tests(spec, TESTS) == want


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("", "empty"),
        ("5-3", "empty range"),
        ("1,1", "twice"),
        ("1-3,2", "twice"),
        ("x", "cannot read"),
        ("1-", "cannot read"),
        ("1--3", "cannot read"),
        ("21", "not in the campaign"),
        ("0-2", "not in the campaign"),
    ],
)
def test_spec_errors_name_the_key(spec: str, words: str) -> None:
    with pytest.raises(InputError) as e:
        parse_tests(spec, TESTS)
    assert e.value.key == "--tests"
    assert words in str(e.value)


def test_spec_label() -> None:
    assert spec_label("1-5,11-15") == "1-5_11-15"
    assert spec_label("all") == "all"


@pytest.mark.parametrize(
    "argv",
    [
        ["fit", "--tests", "5-3"],
        ["fit", "--tests", "1-99"],
        ["fit", "--test", "6", "--tests", "1-20"],
        ["fit", "--tests", "1-20", "--folds", "1"],
    ],
)
def test_cli_tests_errors_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("--tests" in err or "--folds" in err)


class _Stop(Exception):
    pass


@pytest.mark.parametrize("run", ["fit", "diagnose"])
def test_default_folds_are_one_per_test_below_five_tests(run: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--tests 1-3`` without ``--folds``: three folds, one test each (a default of five
    would refuse a small campaign); ``--folds 4`` on three tests is still refused."""
    from capper_tune.identify import campaign_diagnose as cd

    got: list[int] = []

    def spy(cases, k):  # type: ignore[no-untyped-def]
        got.append(k)
        raise _Stop

    mod = camp_run if run == "fit" else cd
    monkeypatch.setattr(mod, "assign_folds", spy)
    fn = camp_run.run_campaign if run == "fit" else cd.run_campaign_diagnose
    lines: list[str] = []
    with pytest.raises(_Stop):
        fn(load_lab(), "1-3", progress=False, log=lines.append)
    assert got == [3]
    assert any("3 folds, one test each" in s for s in lines), lines
    with pytest.raises(InputError) as e:
        fn(load_lab(), "1-3", folds=4, progress=False, log=lines.append)
    assert e.value.key == "--folds"
    assert camp_run.resolve_folds(None, 20, lines.append) == camp.DEFAULT_FOLDS


def test_cli_folds_without_tests_exit_2(capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "--folds", "3"]) == 2
    assert "--folds" in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# the population estimate
# --------------------------------------------------------------------------------------


def _curves(rng: np.random.Generator, n: int, mean: float, sd: float, s: float) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """n samples alpha_i ~ N(mean, sd); each test's loss (-2 log-likelihood) is
    (alpha - a_i)^2 / s^2 with its data estimate a_i ~ N(alpha_i, s), on a grid."""
    true = rng.normal(mean, sd, n)
    a = true + rng.normal(0.0, s, n)
    grid = np.linspace(mean - 0.4, mean + 0.4, 81)
    return true, [grid] * n, [(grid - ai) ** 2 / s**2 for ai in a]


def test_population_em_recovers_mean_and_spread() -> None:
    """With n = 1000, a spread of 0.05 and a per-test data sd of 0.03, the ML estimate's
    sampling sd is about 0.05 / sqrt(2n) x (1 + 0.03^2/0.05^2) = 0.0015 for the spread and
    sqrt((0.05^2 + 0.03^2) / n) = 0.0018 for the mean; the tolerances are 3 of those. The
    sd of the shrunken per-test alphas (0.043) would fail the spread's tolerance: the EM
    must add each alpha's posterior variance."""
    rng = np.random.default_rng(7)
    true, grids, losses = _curves(rng, 1000, 1.1, 0.05, 0.03)
    mean, sd, alpha, var, _ = camp.population_em(grids, losses, prior_sd=0.05)
    assert mean == pytest.approx(1.1, abs=3 * 0.0018)
    assert sd == pytest.approx(0.05, abs=3 * 0.0015)
    # the posterior alphas are shrunk towards the mean by sd^2 / (sd^2 + s^2) = 0.74
    slope = np.polyfit(true, alpha, 1)[0]
    assert 0.6 < slope < 0.85
    assert np.allclose(var, 1.0 / (1.0 / 0.03**2 + 1.0 / sd**2), rtol=1e-3)


def test_local_mins_are_the_least_squares_parabola_of_each_row() -> None:
    """The E step's vertex on all tests at once (Newton's form) against numpy's
    least-squares parabola (``np.polyfit``, degree 2, through the same three points) and
    its vertex, row by row; ragged rows (padding ignored), a minimum at an edge, a
    failed run's 3e4 among the three, and a curve bending down all take the lowest
    point with no curvature."""
    rng = np.random.default_rng(5)
    rows = []
    for _ in range(400):
        x = np.sort(rng.uniform(0.5, 3.0, int(rng.integers(1, 12))))
        c = rng.uniform(0.4, 3.1)
        y = rng.uniform(-50, 200) * (x - c) ** 2 + rng.normal(size=len(x)) * rng.uniform(0, 3)
        if rng.uniform() < 0.1:
            y[int(rng.integers(len(y)))] = 3e4
        rows.append((x, y))
    n = np.array([len(x) for x, _ in rows])
    xs = np.zeros((len(rows), n.max()))
    ys = np.full((len(rows), n.max()), -1e9)  # padding lower than any point: must be ignored
    for i, (x, y) in enumerate(rows):
        xs[i, : n[i]], ys[i, : n[i]] = x, y
    a, m, c2 = camp._local_mins(xs, ys, n)
    kinds = set()
    for i, (x, y) in enumerate(rows):
        k = int(np.argmin(y))
        want = (float(x[k]), float(y[k]), 0.0)
        if 0 < k < len(x) - 1 and max(y[k - 1 : k + 2]) < 1e3:
            q2, q1, q0 = np.polyfit(x[k - 1 : k + 2], y[k - 1 : k + 2], 2)
            if q2 > 0:
                x0 = float(np.clip(-q1 / (2 * q2), x[k - 1], x[k + 1]))
                want = (x0, float(np.polyval([q2, q1, q0], x0)), float(q2))
        kinds.add(want[2] > 0)
        scale = max(1.0, abs(want[1]))
        assert a[i] == pytest.approx(want[0], rel=1e-9, abs=1e-12)
        assert m[i] == pytest.approx(want[1], abs=1e-9 * scale)
        assert c2[i] == pytest.approx(want[2], rel=1e-9, abs=1e-12)
    assert kinds == {True, False}
    one = camp._local_min(rows[0][0], rows[0][1])
    assert one == (float(a[0]), float(m[0]), float(c2[0]))


def test_population_prior_is_weak() -> None:
    """A tester prior four times off the true spread (0.2 against 0.05), 2 pseudo-tests
    against 1000: it adds 2 x 0.2^2 / 1002 = 8e-5 to sd^2 (0.0025), 0.0008 to sd; the
    tolerance is the test above's plus that."""
    rng = np.random.default_rng(8)
    _, grids, losses = _curves(rng, 1000, 1.0, 0.05, 0.03)
    _, sd, _, _, _ = camp.population_em(grids, losses, prior_sd=0.2)
    assert sd == pytest.approx(0.05, abs=3 * 0.0015 + 0.0008)


def test_population_without_data_falls_back_on_the_prior() -> None:
    """Flat curves (the data do not pin any alpha): the spread is the prior's."""
    grids = [np.linspace(0.5, 1.5, 11)] * 4
    losses = [np.zeros(11)] * 4
    _, sd, _, _, _ = camp.population_em(grids, losses, prior_sd=0.04)
    assert sd == pytest.approx(0.04, rel=0.05)



def test_population_mean_prior_is_the_precision_weighted_mean() -> None:
    """A normal prior N(m0, tau^2) on the mean, quadratic curves (alpha - a_i)^2 / s^2:
    the marginal of a_i is N(mean, sd^2 + s^2), so the EM's fixed point is
    mean = (sum a_i / (sd^2 + s^2) + m0 / tau^2) / (n / (sd^2 + s^2) + 1 / tau^2) at its own
    sd. 20 tests whose data say 1.3, a prior at 1.0: the mean lands between, where the
    formula puts it (1e-5: the EM's tolerance), and ``joint_value`` charges
    (mean - m0)^2 / tau^2 on top of the value without the prior."""
    rng = np.random.default_rng(11)
    s, m0, tau = 0.03, 1.0, 0.02
    _, grids, losses = _curves(rng, 20, 1.3, 0.05, s)
    mean, sd, alpha, _, lmin = camp.population_em(grids, losses, prior_sd=0.05, mean_prior=(m0, tau), iterations=2000)
    # the exact minima a_i of the quadratics (the grid's are within half a step)
    exact = np.array([float(np.polyfit(g, v, 2)[1] / (-2 * np.polyfit(g, v, 2)[0])) for g, v in zip(grids, losses, strict=True)])
    w = 1.0 / (sd**2 + s**2)
    want = (np.sum(exact) * w + m0 / tau**2) / (len(exact) * w + 1.0 / tau**2)
    assert mean == pytest.approx(want, abs=1e-5)
    assert m0 < mean < float(np.mean(exact))
    free = camp.population_em(grids, losses, prior_sd=0.05)[0]
    assert free == pytest.approx(float(np.mean(exact)), abs=1e-4)
    with_prior = camp.joint_value(lmin, alpha, mean, sd, 0.05, mean_prior=(m0, tau))
    without = camp.joint_value(lmin, alpha, mean, sd, 0.05)
    assert with_prior - without == pytest.approx((mean - m0) ** 2 / tau**2, rel=1e-12)

# --------------------------------------------------------------------------------------
# a drag that trips the slowing at engagement
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def viscous(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    from capper_tune.twin.synthetic import generate_campaign

    d = tmp_path_factory.mktemp("visc")
    truth = generate_campaign(d, effect="viscous_friction", effect_params={"b_Nms_per_rad": 0.008}, n_low=0, n_high=4, seed=1)
    return d, truth


@pytest.mark.slow
def test_drag_at_engagement_is_aligned(viscous: tuple[Path, dict]) -> None:
    """At 500 rpm a drag of 0.008 Nm s/rad (0.42 Nm) trips the 0.6 Nm slowing right at
    engagement. Every test is aligned, at least one with its slowing within half a
    revolution (60 ms) of contact (the case the alignment used to refuse), and each
    engagement within 4 deg of the planted one. The tolerance: the detector comes about
    2.2 deg late at 500 rpm with the lab's soft speed loop (the align module's docstring),
    and with the slowing 20-30 ms after the engagement there is less rise to fit."""
    d, truth = viscous
    lab = load_lab(d)
    al = align_lab(lab)
    assert all(not isinstance(a, Exception) for a in al.values()), al
    gaps = [a.t_slowing_s - a.t_contact_s for a in al.values()]
    assert min(gaps) < 0.5 * 60.0 / 500.0
    for n, a in al.items():
        assert math.degrees(a.engagement_angle_rad) == pytest.approx(truth["tests"][str(n)]["engagement_angle_deg"], abs=4.0)
        assert a.moved_after_switch_off_deg == 0.0


@pytest.mark.slow
def test_motion_after_switch_off_is_not_the_closure(viscous: tuple[Path, dict]) -> None:
    """A head that turns on by 30 deg after the drive switched the spindle off (made by
    adding a ramp to a trace's angle counter after the switch-off): the stop and the final
    angle are those before the switch-off, and the motion is recorded."""
    d, _ = viscous
    lab = load_lab(d)
    tr = lab.trace(1)
    row = lab.plan.row(1)
    al0 = align_trace(tr, row, lab.machine, lab.cams[row.cam_sheet])
    f = tr.frame.copy()
    t = f["time_s"].to_numpy()
    r = f["ref_rot_speed_rad_s"].to_numpy()
    i_off = int(np.nonzero((t > al0.t_stop_s) & (np.abs(r) <= 1e-9))[0][0])
    ang = f["rot_angle_rad"].to_numpy().copy()
    ramp = np.clip((t - t[i_off]) / 0.03, 0.0, 1.0) * math.radians(30.0)
    ang[i_off:] += ramp[i_off:]
    f["rot_angle_rad"] = ang
    al1 = align_trace(dataclasses.replace(tr, frame=f), row, lab.machine, lab.cams[row.cam_sheet])
    assert al1.final_wrap_angle_rad == pytest.approx(al0.final_wrap_angle_rad, abs=1e-9)
    assert al1.t_stop_s == pytest.approx(al0.t_stop_s, abs=1e-9)
    assert al1.moved_after_switch_off_deg == pytest.approx(30.0, abs=0.5)


# --------------------------------------------------------------------------------------
# the campaign fit on a synthetic campaign
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_campaign_fit_tracks_planted_alphas(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Six tests (three per series) whose samples spread by 10 % in alpha (the generator's
    lot spread widened from 3 %, so the per-sample differences are larger than the loss
    can resolve: 1 % of alpha moves the final angle by about 0.37 deg, against the loss's
    2 deg scale).

    - fast_loss_metrics equals case_metrics (to 1e-12) on the campaign's runs;
    - the fitted alpha_i correlate with the planted ones, r >= 0.7: the posterior shrinks
      each alpha by about sd^2 / (sd^2 + s^2) ~ 0.8 with s ~ 0.06 the loss's own pin, so
      r ~ 0.9 is expected, and 0.7 leaves room for six samples;
    - each fold is fitted without its own tests, and its held-out tests are predicted at
      its population's alpha_mean, never at their own alpha.
    """
    import capper_tune.twin.synthetic.campaign as gen
    from capper_tune.identify.cases import case_metrics, prepare_cases
    from capper_tune.twin.sim import simulate_batch

    monkeypatch.setattr(gen, "LOT_SPREAD", 0.10)
    truth = gen.generate_campaign(tmp_path / "c", n_low=3, n_high=3, seed=5, alpha_nominal=1.0)
    lab = load_lab(tmp_path / "c")

    cases = prepare_cases(lab)
    res = simulate_batch([c.config.replace(alpha=1.05) for c in cases])
    for c, r in zip(cases, res, strict=True):
        ref = case_metrics(c, r)
        fast = camp.fast_loss_metrics(camp._measured(c), r)
        for k, v in fast.items():
            assert v == pytest.approx(ref[k], abs=1e-12)

    fits: list[list[int]] = []
    preds: list[tuple[list[int], float]] = []
    orig_fit, orig_pred = camp_run.fit_campaign, camp_run.predict_heldout

    def spy_fit(lab_, cs, **kw):  # type: ignore[no-untyped-def]
        fits.append([c.test for c in cs])
        return orig_fit(lab_, cs, **kw)

    def spy_pred(cs, shared, mean, sd, fidelity):  # type: ignore[no-untyped-def]
        preds.append(([c.test for c in cs], mean))
        return orig_pred(cs, shared, mean, sd, fidelity)

    monkeypatch.setattr(camp_run, "fit_campaign", spy_fit)
    monkeypatch.setattr(camp_run, "predict_heldout", spy_pred)
    rep = camp_run.run_campaign(lab, "all", trials=14, folds=2, storage=str(tmp_path / "s.journal"), progress=False, log=lambda *_: None)

    got = np.array([rep["final_model"]["samples"][str(n)]["alpha"] for n in range(1, 7)])
    want = np.array([truth["tests"][str(n)]["alpha"] for n in range(1, 7)])
    assert np.corrcoef(got, want)[0, 1] >= 0.7, (got, want)

    assert fits[0] == list(range(1, 7))  # the full fit, then one per fold
    per_fold = rep["cv"]["per_fold"]
    assert len(fits) == 3 and len(preds) == 2
    for f, train, (held, mean) in zip(per_fold, fits[1:], preds, strict=True):
        assert sorted(held) == sorted(f["held_out"])
        assert not set(held) & set(train) and sorted(set(held) | set(train)) == list(range(1, 7))
        assert mean == pytest.approx(f["alpha_mean"])
        for n in held:
            row = next(r for r in rep["tests"] if r["test"] == n)
            assert row["fold"] == f["fold"]
            lo, hi = row["interval90"]["final_wrap_angle_deg"]
            assert lo < hi
    # held-out predictions are not the in-sample fit with the sample's own alpha
    assert any(abs(r["after"]["final_angle_error_deg"] - r["fitted"]["final_angle_error_deg"]) > 1e-6 for r in rep["tests"])
    for key in ("population", "samples"):
        assert key in rep["final_model"]
    for k in ("base.slowing_torque_Nm", "base.engagement_offset_deg"):
        u = rep["uncertainty"][k]
        assert u["lo95"] <= u["value"] <= u["hi95"] and isinstance(u["identifiable"], bool)
    assert set(rep["cv"]) >= {"folds", "heldout_loss_before", "heldout_loss_after"}


@pytest.mark.slow
def test_unalignable_test_is_left_out_with_its_reason(lab_copy: Path) -> None:
    """A trace cut off before the slowing (its reference never slows down) cannot be
    aligned: with ``left_out`` the campaign keeps its other tests and names the reason;
    without it, the InputError names the trace file, as before."""
    from capper_tune.identify.cases import prepare_cases

    p = lab_copy / "runs" / "test_05.csv"
    lines = p.read_text(encoding="utf-8").splitlines(keepends=True)
    head = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    p.write_text("".join(head + body[: len(body) * 2 // 5]), encoding="utf-8")
    left: dict[int, str] = {}
    cases = prepare_cases(load_lab(lab_copy), [4, 5, 6], left_out=left)
    assert [c.test for c in cases] == [4, 6]
    assert list(left) == [5] and "test_05.csv" in left[5]
    with pytest.raises(InputError) as e:
        prepare_cases(load_lab(lab_copy), [5])
    assert "test_05.csv" in str(e.value)


class _Bimodal(camp.CampaignFit):
    """A campaign fit whose tests' loss curves are given in closed form (no core runs):
    a shallow basin at 2.35 (where the centres are) and a deeper one at ``deep``."""

    deep: float = 1.05

    def __post_init__(self) -> None:
        self.meas = []

    def losses(self, shared, points):  # type: ignore[override]
        return [[min(10.0 + 200.0 * (a - 2.35) ** 2, 200.0 * (a - self.deep) ** 2) for a in al] for al in points]


@pytest.mark.parametrize("deep", [1.05, 1.22])
def test_profile_local_reaches_the_tester_basin_only_with_its_grid(deep: float) -> None:
    """Centres at 2.35 in a shallow basin, the deeper one at 1.05: the centres' grid alone
    (+-15 %, extended only past its edges) stays in the shallow basin; with the tester's
    prior on the mean the second grid around 1.0 finds the deeper one, and its edge facing
    the gap is extended (the minimum at 1.05 is refined by the parabola through its
    neighbours, within 0.01). At 1.22 the deeper minimum lies past the second grid's
    upper edge (1.15), in the gap: found only by extending that edge."""
    cases = [None] * 4
    _Bimodal.deep = deep
    alone = _Bimodal(cases, 0.03, centers=[2.35] * 4).profile_local({})  # type: ignore[arg-type]
    assert np.allclose(alone.alpha, 2.35, atol=0.02)
    both = _Bimodal(cases, 0.03, centers=[2.35] * 4, mean_prior=(1.0, 0.5)).profile_local({})  # type: ignore[arg-type]
    assert np.allclose(both.alpha, deep, atol=0.01)
    assert both.value < alone.value


# --------------------------------------------------------------------------------------
# a search's trials reach the storage whole, in one write
# --------------------------------------------------------------------------------------


def test_a_new_search_reaches_the_storage_whole_in_one_write(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A new campaign search runs in an in-memory study, and its trials go to the storage in
    one write at its end (``trial_rows.store_trials``):

    - the stored study holds exactly the trials the search made (numbers, parameters,
      values and user attributes), and a second call evaluates nothing again;
    - interrupted in the middle, the storage holds no trial of it, and the search run
      again whole gives the uninterrupted search's optimum (its trials do not depend on
      the trials a lost run made);
    - a search found part-done in the storage (an older run's) goes on there."""
    import optuna

    lab = load_lab()
    cases, _, prior_cv = camp_run.campaign_cases(lab, [2, 6, 12, 16], progress=False, log=lambda *_: None, need=3, what="the test")
    st = f"sqlite:///{tmp_path / 's.db'}"
    kw = dict(trials=5, prior_cv=prior_cv, storage=st, progress=False, vert=True)
    written: list[list[optuna.trial.FrozenTrial]] = []
    orig_store = camp.store_trials

    def spy_store(study, trials):  # type: ignore[no-untyped-def]
        written.append(list(trials))
        return orig_store(study, trials)

    monkeypatch.setattr(camp, "store_trials", spy_store)
    a = camp.fit_campaign(lab, cases, study_name="a", **kw)
    assert len(written) == 1 and len(written[0]) == 5
    stored = optuna.load_study(study_name="a", storage=st).get_trials(deepcopy=False)
    assert [t.number for t in stored] == list(range(5))
    for s, w in zip(stored, written[0], strict=True):
        assert (s.params, s.value, s.user_attrs, s.state) == (w.params, w.value, w.user_attrs, w.state)
        assert {"alpha_mean", "alpha_sd", "runs", "worker_pid"} <= set(s.user_attrs)
    assert a.shared == {k: v for k, v in min(stored, key=lambda t: t.value).params.items()}

    calls = {"n": 0}
    orig_profile = camp.CampaignFit.profile

    def counting(self, shared):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls.get("stop") and calls["n"] == calls["stop"]:
            raise KeyboardInterrupt
        return orig_profile(self, shared)

    monkeypatch.setattr(camp.CampaignFit, "profile", counting)
    again = camp.fit_campaign(lab, cases, study_name="a", **kw)
    assert calls["n"] == 1 and again.shared == a.shared and len(written) == 1  # the best point's profile alone

    calls.update(n=0, stop=3)
    with pytest.raises(KeyboardInterrupt):
        camp.fit_campaign(lab, cases, study_name="b", **kw)
    assert optuna.load_study(study_name="b", storage=st).get_trials(deepcopy=False) == []
    calls.update(n=0, stop=0)
    b = camp.fit_campaign(lab, cases, study_name="b", **kw)
    assert b.shared == a.shared and [t.value for t in b.study.get_trials()] == [t.value for t in stored]

    # part-done in the storage: the search goes on there, trial by trial
    c_study = optuna.create_study(study_name="c", storage=st)
    c_study.add_trial(stored[0])
    n_written = len(written)
    c = camp.fit_campaign(lab, cases, study_name="c", **kw)
    assert len(written) == n_written and len(c.study.get_trials()) == 5
