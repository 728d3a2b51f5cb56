"""The fit recovers the truth of a synthetic campaign made by the project's own model.

Null case (no effect): alpha_nominal 1.15 and a true slowing torque of 0.68 Nm while the
machine's set value in tests.csv is 0.6 Nm. The fit identifies the alpha of the reference
test's own sample (alpha_nominal x its lot factor), relative to the campaign's own
characteristic f (the one ``config_for_test`` fits to its tester files, which is also the f
the runs were simulated with). Tolerances: alpha within 2 %, slowing torque within 0.02 Nm.

``test_fit_recovers_alpha_and_slowing_torque`` runs the whole pipeline (alignment,
measured settings, study). ``test_fit_with_the_true_engagement_recovers_the_truth`` runs
the same study with the alignment's engagement angle replaced by the true one: it isolates
the fit (model, metrics, loss, sampler) from the engagement detection. The final wrap
angle moves one for one with the engagement angle (the load is alpha f(wrap - engagement))
and by about -0.37 deg per +1 % of alpha, so an engagement error of e deg biases the
fitted alpha by about +2.7 e %: the 2 % tolerance needs the engagement to within ~0.7 deg.

The fit also fits one engagement-detector offset (a nuisance common to all tests), which
removes that bias, and it runs the product's default number of trials (a Sobol stage, then
CMA-ES): with 60 trials it could stop in another basin of the loss.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import capper_tune.identify.cases as cases_mod
import capper_tune.identify.fit as fit_mod
import pytest
from capper_tune.identify.align import align_trace
from capper_tune.identify.drive import measured_settings
from capper_tune.identify.fit import run_fit
from capper_tune.io.campaign import Lab, load_lab
from capper_tune.twin.synthetic.campaign import TRUE_MODEL_SETTINGS, generate_campaign

ALPHA_NOMINAL = 1.15
T_SLOW_TRUE = 0.68
T_SLOW_SET = 0.6
TRIALS = fit_mod.DEFAULT_TRIALS


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> tuple[Lab, dict]:
    d = tmp_path_factory.mktemp("fit_syn")
    truth = generate_campaign(
        d,
        seed=0,
        n_low=6,
        n_high=0,
        alpha_nominal=ALPHA_NOMINAL,
        slowing_torque_Nm=T_SLOW_SET,
        true_slowing_torque_Nm=T_SLOW_TRUE,
    )
    return load_lab(d), truth


def _check(fitted: dict, truth: dict) -> None:
    alpha6 = truth["tests"]["6"]["alpha"]
    assert alpha6 == pytest.approx(ALPHA_NOMINAL * truth["tests"]["6"]["lot_factor"])
    a_err = fitted["alpha"] / alpha6 - 1.0
    t_err = fitted["slowing_torque_Nm"] - T_SLOW_TRUE
    msg = (
        f"fitted alpha {fitted['alpha']:.4f} vs true {alpha6:.4f} ({a_err:+.2%}), "
        f"slowing torque {fitted['slowing_torque_Nm']:.4f} vs true {T_SLOW_TRUE} "
        f"({t_err:+.4f} Nm)"
    )
    assert abs(a_err) <= 0.02, msg
    assert abs(t_err) <= 0.02, msg


def test_campaign_plan_states_the_set_slowing_torque(campaign: tuple[Lab, dict]) -> None:
    lab, truth = campaign
    assert lab.row(6).slowing_torque_Nm == T_SLOW_SET
    assert truth["slowing_torque_true_Nm"] == T_SLOW_TRUE


def test_measured_settings_recover_the_reference_ramp(campaign: tuple[Lab, dict]) -> None:
    lab, _ = campaign
    al = align_trace(lab.trace(6), lab.row(6), lab.machine, lab.cam(6))
    s = measured_settings(lab.trace(6), al)
    want = TRUE_MODEL_SETTINGS["rot_ref_ramp_rpm_per_s"]
    assert s["rot_ref_ramp_rpm_per_s"] == pytest.approx(want, rel=1e-3)


def test_fit_recovers_alpha_and_slowing_torque(campaign: tuple[Lab, dict], tmp_path: Path) -> None:
    lab, truth = campaign
    fr = run_fit(
        lab, 6, trials=TRIALS, storage=f"sqlite:///{tmp_path}/s.db", study_name="t", seed=0,
        progress=False,
    )  # fmt: skip
    eng = fr.reference.config.cap.engagement_angle_deg
    true_eng = truth["tests"]["6"]["engagement_angle_deg"]
    try:
        _check(fr.fitted, truth)
    except AssertionError as e:
        raise AssertionError(
            f"{e}; engagement angle used {eng:.2f} deg vs true {true_eng:.2f} deg"
        ) from None


def test_fit_with_the_true_engagement_recovers_the_truth(
    campaign: tuple[Lab, dict], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    lab, truth = campaign

    def oracle(lab: Lab, test: int):  # type: ignore[no-untyped-def]
        row = lab.plan.row(test)
        al = align_trace(lab.trace(test), row, lab.machine, lab.cams[row.cam_sheet])
        eng = math.radians(truth["tests"][str(test)]["engagement_angle_deg"])
        return dataclasses.replace(al, engagement_angle_rad=eng)

    monkeypatch.setattr(cases_mod, "_alignment", oracle)
    # with the true engagement there is no detector bias to fit: fit alpha and the slowing
    # torque alone, as the seed does
    monkeypatch.setattr(
        fit_mod, "FIT_PARAMS", {k: v for k, v in fit_mod.FIT_PARAMS.items() if k != "engagement_offset_deg"}
    )
    fr = run_fit(
        lab, 6, trials=TRIALS, storage=f"sqlite:///{tmp_path}/s.db", study_name="t", seed=0,
        progress=False,
    )  # fmt: skip
    assert fr.reference.config.cap.engagement_angle_deg == pytest.approx(
        truth["tests"]["6"]["engagement_angle_deg"]
    )
    _check(fr.fitted, truth)
