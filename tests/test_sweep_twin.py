"""``capper-tune sweep --twin REPORT.json``: the twin of a campaign report (``fit --tests`` /
``diagnose --tests``), its Monte Carlo draws of alpha from the fitted population, bad
reports refused with exit 2 naming the file and the key, and a small sweep end to end."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path

import capper_tune as ct
import numpy as np
import pandas as pd
import pytest
from capper_tune import sweep as sw
from capper_tune.cli import main
from capper_tune.errors import InputError
from capper_tune.sweep.twin import make_twin
from capper_tune.twin.config import config_for_test

SETTINGS = {"speed_dist_amp_rpm": 11.5, "speed_dist_per_rev": 2.0, "speed_dist_phase_rad": 0.25,
            "rot_ref_ramp_rpm_per_s": 28000.0, "stall_release_s": 0.115, "rot_kp": 0.0178, "rot_ki": 1.12}
REPORT = {
    "kind": "diagnose-tests",
    "tests_spec": "1-3,11-13",
    "tests_fitted": [1, 2, 3, 11, 12, 13],
    "accepted": ["viscous_friction"],
    "final_model": {
        "base": {"slowing_torque_Nm": 0.72, "engagement_offset_deg": 14.5},
        "effects": {"viscous_friction": {"b_Nms_per_rad": 0.004}},
        "population": {"alpha_mean": 1.8, "alpha_sd": 0.12},
        "samples": {"1": {"alpha": 1.7}, "2": {"alpha": 1.9}},
    },
    "uncertainty": {"base.slowing_torque_Nm": {"value": 0.72, "lo95": 0.70, "hi95": 0.74, "identifiable": True},
                    "viscous_friction.b_Nms_per_rad": {"value": 0.004, "lo95": 0.003, "hi95": 0.005, "identifiable": True}},
    "measured_settings": SETTINGS,
}
SPEC_WITH_DIAGNOSE = """
name = "tw"
[twin]
test = 6
diagnose_report = "some/diagnose.json"
[sampling]
recipes = 8
samples = 4
batch_runs = 16
[params]
head_speed_rpm = { low = 250.0, high = 450.0 }
closure_speed_rpm = { low = 40.0, high = 100.0 }
slowing_torque_Nm = { low = 0.4, high = 0.9 }
"""
QUIET = {"log": lambda s: None}


@pytest.fixture(scope="module")
def lab():
    return ct.load_lab()


@pytest.fixture(autouse=True)
def no_fit_study(monkeypatch):
    """A campaign twin needs no fit study: looking one up or running it fails the test."""
    from capper_tune.identify import fit
    from capper_tune.sweep import run

    def refuse(*a, **k):
        raise AssertionError("a fit study looked up or run for a campaign twin")

    monkeypatch.setattr(fit, "run_fit", refuse)
    monkeypatch.setattr(run, "fitted_twin", refuse)


def write_report(tmp: Path, rep: dict | str, name: str = "report.json") -> Path:
    p = tmp / name
    p.write_text(rep if isinstance(rep, str) else json.dumps(rep))
    return p


# --- the twin ---------------------------------------------------------------------------


def test_campaign_twin_has_the_reports_values(tmp_path, lab):
    p = write_report(tmp_path, REPORT)
    before = p.read_bytes()
    tw = sw.campaign_twin(lab, 6, p, **QUIET)
    c = tw.config
    assert c.cap.alpha == 1.8  # alpha_mean
    assert c.cap.engagement_offset_deg == 14.5
    assert c.recipe.slowing_torque_Nm == 0.72  # the model's threshold, shared by the campaign
    set_value = lab.plan.row(6).slowing_torque_Nm
    assert tw.set_slowing_torque_Nm == set_value
    assert tw.slowing_scale == pytest.approx(0.72 / set_value, rel=1e-15)
    assert tw.reference_recipe()["slowing_torque_Nm"] == set_value
    assert c.effects == {"viscous_friction": {"b_Nms_per_rad": 0.004}} and tw.effects == c.effects
    for k, v in SETTINGS.items():
        assert getattr(c.model, k) == v, k
    assert tw.population == {"alpha_mean": 1.8, "alpha_sd": 0.12}
    assert tw.alpha_std_rel == pytest.approx(0.12 / 1.8)
    assert tw.base == {"slowing_torque_Nm": 0.72, "engagement_offset_deg": 14.5, "alpha": 1.8}
    # exactly the nominal config of test 6 with those values: the core's run dict agrees
    want = config_for_test(lab, 6).replace(**SETTINGS).replace(effects=REPORT["final_model"]["effects"], slowing_torque_Nm=0.72,
                                                              engagement_offset_deg=14.5, alpha=1.8)
    got_core, want_core = c.to_core(), want.to_core()
    assert got_core["params"] == want_core["params"] and got_core["params"]["viscous_b"] == 0.004
    d = tw.describe()
    assert str(p) in d["source"] and "1-3,11-13" in d["source"] and "diagnose-tests" in d["source"]
    assert d["alpha_draws"]["from"] == "campaign population" and d["population"] == tw.population
    assert d["campaign"]["tests_fitted"] == REPORT["tests_fitted"]
    assert d["campaign"]["uncertainty"] == REPORT["uncertainty"]
    assert p.read_bytes() == before  # only read


def test_campaign_twin_without_effects_or_samples(tmp_path, lab):
    rep = copy.deepcopy(REPORT)
    del rep["final_model"]["effects"], rep["final_model"]["samples"], rep["uncertainty"]
    tw = sw.campaign_twin(lab, 6, write_report(tmp_path, rep), **QUIET)
    assert tw.config.effects == {} and "effects: none" in tw.source


def test_reference_test_outside_the_campaign_is_noted(tmp_path, lab):
    notes: list[str] = []
    sw.campaign_twin(lab, 6, write_report(tmp_path, REPORT), log=notes.append)
    assert any("reference test 6 is not among the campaign's fitted tests" in n for n in notes)
    notes.clear()
    sw.campaign_twin(lab, 2, write_report(tmp_path, REPORT), log=notes.append)
    assert notes == []


# --- the draws --------------------------------------------------------------------------


def test_alpha_draws_follow_the_population(tmp_path, lab):
    tw = sw.campaign_twin(lab, 6, write_report(tmp_path, REPORT), **QUIET)
    m = 4000
    s = sw.SweepSpec(params=(sw.ParamRange("head_speed_rpm", 200.0, 400.0),), samples=m, seed=1)
    a = sw.draws(s, tw)["alpha"].to_numpy()
    # 4 standard errors: of the mean sd/sqrt(m) = 0.0019, of the sd about sd/sqrt(2m) = 0.0013
    # (alpha_mean is 15 sd above 0, so the truncation changes neither)
    mean, sd = 1.8, 0.12
    assert abs(a.mean() - mean) < 4 * sd / math.sqrt(m)
    assert abs(a.std(ddof=1) - sd) < 4 * sd / math.sqrt(2 * m)
    assert sw.draws(s, tw).equals(sw.draws(s, tw))  # seeded
    # spread.alpha_std_scale scales the population's sd too
    a2 = sw.draws(dataclasses.replace(s, alpha_std_scale=2.0), tw)["alpha"].to_numpy()
    assert abs(a2.std(ddof=1) - 2 * sd) < 4 * 2 * sd / math.sqrt(2 * m)
    assert tw.alpha_draws(2.0)["sd"] == pytest.approx(0.24)


def test_alpha_draws_are_truncated_to_positive(tmp_path, lab):
    rep = copy.deepcopy(REPORT)
    rep["final_model"]["population"] = {"alpha_mean": 0.5, "alpha_sd": 1.0}  # a third of N below 0
    tw = sw.campaign_twin(lab, 6, write_report(tmp_path, rep), **QUIET)
    rng = np.random.default_rng(5)
    a = tw.draw_alpha(rng, 20000)
    assert (a > 0).all()
    # the mean of N(0.5, 1) truncated at 0: mu + sd phi(a) / (1 - Phi(a)), a = -0.5
    from scipy.stats import norm

    want = 0.5 + norm.pdf(-0.5) / norm.sf(-0.5)
    assert abs(a.mean() - want) < 4 * a.std() / math.sqrt(len(a))


def test_tester_spread_twin_draws_unchanged(lab):
    """A twin without a population draws as before (clipped normal, the same numbers)."""
    tw = make_twin(lab, 6, {"slowing_torque_Nm": 0.6, "alpha": 1.2})
    assert tw.population is None and tw.draw_key() == ()
    s = sw.SweepSpec(params=(sw.ParamRange("head_speed_rpm", 200.0, 400.0),), samples=50, seed=4)
    rng = np.random.default_rng([4, 20])
    sd = tw.alpha_std_rel * tw.alpha
    want = np.maximum(tw.alpha + sd * rng.standard_normal(50), 1e-3 * tw.alpha)
    assert np.array_equal(sw.draws(s, tw)["alpha"].to_numpy(), want)
    assert tw.alpha_draws()["from"] == "tester spread"


# --- bad reports ------------------------------------------------------------------------


def _bad(rep: dict, path: tuple[str, ...], value=None, delete: bool = False) -> dict:
    r = copy.deepcopy(rep)
    d = r
    for k in path[:-1]:
        d = d[k]
    if delete:
        del d[path[-1]]
    else:
        d[path[-1]] = value
    return r


DIAGNOSE_SINGLE = {"reference_test": 6, "final_model": {"base": {"slowing_torque_Nm": 0.55, "alpha": 1.07}, "effects": {}}}
BAD = [
    ("missing", None, "--twin", "cannot read"),
    ("not-json", "{nope", "--twin", "not JSON"),
    ("a-list", "[1, 2]", "--twin", "expected a JSON object"),
    ("single-test", DIAGNOSE_SINGLE, "final_model.population", "not a campaign report"),
    ("no-final-model", _bad(REPORT, ("final_model",), delete=True), "final_model", "missing"),
    ("population-a-list", _bad(REPORT, ("final_model", "population"), [1.8, 0.1]), "final_model.population", "expected an object"),
    ("alpha-mean-text", _bad(REPORT, ("final_model", "population", "alpha_mean"), "1.8"), "final_model.population.alpha_mean", "expected a number"),
    ("alpha-mean-zero", _bad(REPORT, ("final_model", "population", "alpha_mean"), 0.0), "final_model.population.alpha_mean", "must be > 0"),
    ("alpha-sd-negative", _bad(REPORT, ("final_model", "population", "alpha_sd"), -0.1), "final_model.population.alpha_sd", "must be >= 0"),
    ("no-slowing", _bad(REPORT, ("final_model", "base", "slowing_torque_Nm"), delete=True), "final_model.base.slowing_torque_Nm", "missing"),
    ("offset-null", _bad(REPORT, ("final_model", "base", "engagement_offset_deg"), None), "final_model.base.engagement_offset_deg", "expected a number"),
    ("base-unknown", _bad(REPORT, ("final_model", "base", "latency_s"), 0.1), "final_model.base.latency_s", "unknown config field"),
    ("unknown-effect", _bad(REPORT, ("final_model", "effects", "axial_loadx"), {"k": 1.0}), "final_model.effects.axial_loadx", "unknown effect"),
    ("effect-param-text", _bad(REPORT, ("final_model", "effects", "viscous_friction", "b_Nms_per_rad"), "x"),
     "final_model.effects.viscous_friction.b_Nms_per_rad", "expected a number"),
    ("effects-a-list", _bad(REPORT, ("final_model", "effects"), ["viscous_friction"]), "final_model.effects", "expected an object"),
    ("no-settings", _bad(REPORT, ("measured_settings",), delete=True), "measured_settings", "missing"),
    ("setting-unknown", _bad(REPORT, ("measured_settings", "rot_kq"), 1.0), "measured_settings.rot_kq", "unknown config field"),
    ("setting-invalid", _bad(REPORT, ("measured_settings", "rot_kp"), -1.0), "measured_settings.rot_kp", "must be > 0"),
    ("tests-fitted-text", _bad(REPORT, ("tests_fitted",), "1-3"), "tests_fitted", "expected a non-empty list"),
    ("sample-alpha-text", _bad(REPORT, ("final_model", "samples", "1", "alpha"), "a"), "final_model.samples.1.alpha", "expected a number"),
    ("uncertainty-entry", _bad(REPORT, ("uncertainty", "base.slowing_torque_Nm"), 0.7), "uncertainty.base.slowing_torque_Nm", "expected an object"),
]


@pytest.mark.parametrize(("case", "content", "key", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_report_names_file_and_key(tmp_path, lab, case, content, key, message):
    p = tmp_path / f"{case}.json"
    if content is not None:
        write_report(tmp_path, content, p.name)
    before = p.read_bytes() if p.exists() else None
    with pytest.raises(InputError) as ei:
        sw.campaign_twin(lab, 6, p, **QUIET)
    e = ei.value
    assert Path(e.path) == p and e.key == key and message in e.message, str(e)
    assert (p.read_bytes() if p.exists() else None) == before


CLI_BAD = [b for b in BAD if b[0] in ("missing", "not-json", "single-test", "unknown-effect", "setting-unknown")]


@pytest.mark.parametrize(("case", "content", "key", "message"), CLI_BAD, ids=[b[0] for b in CLI_BAD])
def test_bad_report_exits_2_without_traceback(tmp_path, monkeypatch, capsys, case, content, key, message):
    monkeypatch.chdir(tmp_path)
    p = tmp_path / f"{case}.json"
    if content is not None:
        write_report(tmp_path, content, p.name)
    before = p.read_bytes() if p.exists() else None
    code = main(["sweep", "--twin", str(p), "--runs", "2", "--samples", "2", "--storage", str(tmp_path / "s.journal")])
    err = capsys.readouterr().err
    assert code == 2
    assert str(p) in err and f"key {key!r}" in err and message in err, err
    assert "Traceback" not in err
    assert (p.read_bytes() if p.exists() else None) == before
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_sweep_outputs_may_not_overwrite_the_report(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    p = write_report(tmp_path, REPORT)
    before = p.read_bytes()
    code = main(["sweep", "--twin", str(p), "--runs", "2", "--samples", "2", "--storage", str(tmp_path / "s.journal"),
                 "--report", str(p)])
    assert code == 2 and "--report" in capsys.readouterr().err
    assert p.read_bytes() == before


# --- end to end -------------------------------------------------------------------------


def test_sweep_on_a_campaign_twin_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    p = write_report(tmp_path, REPORT)
    before = p.read_bytes()
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC_WITH_DIAGNOSE)  # its diagnose report does not exist: --twin wins, it is not read
    code = main(["sweep", "--spec", str(spec), "--twin", str(p), "--storage", str(tmp_path / "s.journal"),
                 "--artifacts", str(tmp_path / "art")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert f"twin: --twin {p} (campaign report)" in out and "twin.diagnose_report = 'some/diagnose.json' is not used" in out
    assert "alpha draws: N(1.8, 0.12), the fitted population" in out
    d = tmp_path / "out" / "sweep-tw"
    rep = json.loads((d / "report.json").read_text())
    assert str(p) in rep["twin"]["source"] and rep["twin"]["campaign"]["report"] == str(p)
    assert rep["draws"]["alpha"]["from"] == "campaign population" and rep["draws"]["alpha"]["sd"] == 0.12
    assert rep["draws"]["alpha_sd"] == pytest.approx(0.12)
    assert rep["twin"]["alpha"] == 1.8 and rep["twin"]["slowing_torque_model_Nm"] == 0.72
    frame = pd.read_parquet(d / "runs.parquet")
    assert len(frame) == 8 * 4
    scale = rep["twin"]["slowing_torque_model_Nm"] / rep["twin"]["slowing_torque_set_Nm"]
    assert (frame["slowing_torque_model_Nm"] == frame["slowing_torque_Nm"] * scale).all()
    assert frame.groupby("sample")["alpha"].nunique().eq(1).all()  # common random numbers
    assert (d / "plots" / "pareto.png").exists()
    html = (d / "report.html").read_text()
    assert "campaign report" in html and "campaign population" in html
    assert p.read_bytes() == before
    # the twin is in the checkpoint key: another population is another sweep
    rep2 = _bad(REPORT, ("final_model", "population", "alpha_sd"), 0.2)
    p2 = write_report(tmp_path, rep2, "report2.json")
    code = main(["sweep", "--spec", str(spec), "--twin", str(p2), "--storage", str(tmp_path / "s.journal"),
                 "--artifacts", str(tmp_path / "art"), "--study", "tw2"])
    assert code == 0
    assert len(list((d / "runs.parquet.parts").iterdir())) == 2


# --- a real campaign report ---------------------------------------------------------------


@pytest.mark.slow
def test_twin_of_a_real_fit_tests_report(tmp_path, monkeypatch, lab):
    """``fit --tests 1-3,11-13 --trials 3 --folds 2`` (about 20 s), then its twin."""
    monkeypatch.chdir(tmp_path)
    rp = tmp_path / "fit" / "report.json"
    code = main(["fit", "--tests", "1-3,11-13", "--trials", "3", "--folds", "2", "--storage", str(tmp_path / "fit.journal"),
                 "--report", str(rp), "--artifacts", str(tmp_path / "art")])
    assert code == 0
    rep = json.loads(rp.read_text())
    tw = sw.campaign_twin(lab, 6, rp, **QUIET)
    fm = rep["final_model"]
    assert tw.alpha == fm["population"]["alpha_mean"]
    assert tw.config.recipe.slowing_torque_Nm == fm["base"]["slowing_torque_Nm"]
    assert tw.config.cap.engagement_offset_deg == fm["base"]["engagement_offset_deg"]
    for k, v in rep["measured_settings"].items():
        assert getattr(tw.config.model, k) == v
    # the torque-angle picture's curves are the runs behind the report's figures
    assert (tmp_path / "fit" / "plots" / "torque_angle.png").stat().st_size > 0
    from capper_tune.identify.campaign_plots import torque_angle_curves

    curves = torque_angle_curves(rep, lab)
    assert [cv.test for cv in curves] == [r["test"] for r in rep["tests"]]
    for cv, row in zip(curves, rep["tests"], strict=True):
        assert cv.rms("heldout") == pytest.approx(row["after"]["torque_angle_rms_Nm"], rel=1e-12)
        assert cv.rms("fitted") == pytest.approx(row["fitted"]["torque_angle_rms_Nm"], rel=1e-12)
    s = sw.SweepSpec(params=(sw.ParamRange("head_speed_rpm", 250.0, 450.0),), recipes=4, samples=3)
    res = sw.run_sweep(s, lab, twin=tw, storage=str(tmp_path / "sw.journal"), out=tmp_path / "sw" / "runs.parquet",
                       progress=False, log=lambda s: None)
    assert len(res.frame) == 12 and res.frame["error"].isna().all()
    with pytest.raises(InputError) as ei:  # fit --test's report is a single-test one
        sw.campaign_twin(lab, 6, write_report(tmp_path, DIAGNOSE_SINGLE, "single.json"), **QUIET)
    assert ei.value.key == "final_model.population"
