"""Tests of onset detection and of the characteristic-torque fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from capper_tune.errors import InputError
from capper_tune.io.campaign import load_lab
from capper_tune.io.onset import detect_onset, noise_sigma
from capper_tune.io.tester import TesterCurve
from capper_tune.twin.characteristic import Characteristic, alpha_spread, fit_characteristic

STEP = math.radians(0.5)  # the tester's angle step
SIGMA = 0.004  # the tester's noise level [Nm] (measured on the bundled files)


def _curve(kind: str, theta0: float, rng: np.random.Generator, n: int = 800) -> tuple:
    a = np.arange(n) * STEP
    u = np.clip(a - theta0, 0.0, None)
    if kind == "step":  # like the tester: a jump at engagement, then a slow rise
        y = np.where(a >= theta0, 0.1 + 0.02 * u, 0.0)
    elif kind == "ramp":
        y = 0.5 * u
    elif kind == "quad":  # zero initial slope: the hardest case
        y = 0.3 * u**2
    elif kind == "lag":  # a drive's torque answering a load step (first-order, 3 deg)
        y = 0.3 * (1.0 - np.exp(-u / math.radians(3.0)))
    else:
        raise ValueError(kind)
    return a, y + rng.normal(0.0, SIGMA, n)


def _threshold_latency(a: np.ndarray, y: np.ndarray, theta0: float) -> float:
    return float(a[np.nonzero(y > 8 * SIGMA)[0][0]] - theta0)


def test_noise_sigma() -> None:
    rng = np.random.default_rng(1)
    y = np.linspace(0, 5, 5000) + rng.normal(0, 0.01, 5000)
    assert noise_sigma(y) == pytest.approx(0.01, rel=0.05)


def test_onset_step_within_half_sample() -> None:
    # A jump between two samples is only known to lie in that interval: without noise the
    # estimate is its middle (error <= half a step, 0.25 deg); the noise on the samples
    # next to the jump moves it by about sigma/jump steps (0.02 deg): bound 0.25 + 3 x 0.02.
    rng = np.random.default_rng(11)
    errs = []
    for _ in range(40):
        th0 = rng.uniform(math.radians(20), math.radians(80))
        a, y = _curve("step", th0, rng)
        errs.append(detect_onset(a, y) - th0)
    errs_deg = np.degrees(errs)
    assert np.abs(errs_deg).max() <= 0.25 + 3 * (SIGMA / 0.1) * 0.5
    assert abs(errs_deg.mean()) < 0.06


@pytest.mark.parametrize("kind", ["ramp", "lag", "quad"])
def test_onset_without_threshold_latency(kind: str) -> None:
    # Over 40 noisy curves the mean error (the bias) must be a small fraction of what a
    # threshold at 8 sigma lags by (ramp: 3.8 deg, lag: 0.6 deg, quad: 18 deg). Per-curve
    # bounds: the Monte-Carlo spread is 0.28 deg (ramp), 0.10 deg (lag) and 1.7 deg (quad,
    # where the first degrees of rise are buried in noise); the bounds are ~6 of those.
    rng = np.random.default_rng({"ramp": 21, "lag": 22, "quad": 23}[kind])
    errs, lats = [], []
    for _ in range(40):
        th0 = rng.uniform(math.radians(20), math.radians(80))
        a, y = _curve(kind, th0, rng)
        errs.append(detect_onset(a, y) - th0)
        lats.append(_threshold_latency(a, y, th0))
    e, lat = np.degrees(errs), np.degrees(np.mean(lats))
    bound = {"ramp": 2.0, "lag": 0.6, "quad": 10.0}[kind]
    assert np.abs(e).max() < bound
    assert abs(e.mean()) < 0.15 * lat
    assert abs(e.mean()) < {"ramp": 0.15, "lag": 0.1, "quad": 2.5}[kind]


def test_onset_errors() -> None:
    rng = np.random.default_rng(5)
    a = np.arange(500) * STEP
    with pytest.raises(InputError, match="never rises above the noise"):
        detect_onset(a, rng.normal(0, SIGMA, 500))
    with pytest.raises(InputError, match="too few"):
        detect_onset(a[:5], a[:5])
    with pytest.raises(InputError, match="same length"):
        detect_onset(a, a[:-1])
    with pytest.raises(InputError, match="finite"):
        detect_onset(a, np.where(a > 1, np.nan, 0.0))
    # a single spike is not an onset
    y = rng.normal(0, SIGMA, 500)
    y[200] = 1.0
    with pytest.raises(InputError):
        detect_onset(a, y)


def _true_f(theta: np.ndarray) -> np.ndarray:
    return 0.3 * theta - 0.04 * theta**2 + 0.004 * theta**3  # increasing, f(0) = 0


def _synthetic_curves(alphas: dict[str, float], seed: int) -> list[TesterCurve]:
    rng = np.random.default_rng(seed)
    out = []
    for name, al in alphas.items():
        onset = rng.uniform(math.radians(25), math.radians(60))
        end = onset + rng.uniform(9.6, 10.2)
        a = np.arange(0.0, end, STEP)
        u = a - onset
        y = np.where(u >= 0, al * _true_f(np.clip(u, 0, None)), 0.0) + rng.normal(0, SIGMA, len(a))
        out.append(TesterCurve(sample=name, meta={}, angle_rad=a, torque_Nm=y))
    return out


def test_fit_recovers_alphas_and_shape() -> None:
    alphas = {"A": 0.92, "B": 1.05, "C": 1.10, "D": 0.95, "E": 0.98}  # mean 1
    curves = _synthetic_curves(alphas, seed=3)
    ch = fit_characteristic(curves)
    assert ch.degree == 3  # the CV picks the true degree (smallest within 2 % of the best)
    assert set(ch.cv_rmse_by_degree) == set(range(1, 11))
    assert np.mean(list(ch.alphas.values())) == pytest.approx(1.0, abs=1e-12)
    for k, v in alphas.items():
        assert ch.alphas[k] == pytest.approx(v, abs=0.005)
    assert ch.alpha_std == pytest.approx(np.std(list(alphas.values()), ddof=1), abs=0.003)
    th = np.linspace(0, ch.theta_max_rad, 200)
    np.testing.assert_allclose(ch.evaluate(th), _true_f(th), atol=0.01)
    assert ch.rmse_Nm < 1.5 * SIGMA
    assert ch.theta_max_rad == pytest.approx(
        min(c.angle_rad[-1] - c.onset_rad for c in curves), abs=1e-12
    )


def test_fit_single_curve_and_errors() -> None:
    (c,) = _synthetic_curves({"A": 1.0}, seed=9)
    ch = fit_characteristic([c], degrees=range(1, 6))
    assert ch.alphas == {"A": pytest.approx(1.0)}
    assert ch.alpha_std == 0.0
    assert 3 <= ch.degree <= 5
    with pytest.raises(InputError):
        fit_characteristic([])
    with pytest.raises(InputError, match="duplicate"):
        fit_characteristic([c, c])
    with pytest.raises(InputError, match="degrees"):
        fit_characteristic([c], degrees=[0])


def test_evaluate_extrapolation() -> None:
    # slope at theta_max negative (1 - 2 * 0.1 * 8 = -0.6): past the range it stays flat
    ch = Characteristic(
        coeffs=(1.0, -0.1),
        degree=2,
        theta_max_rad=8.0,
        alphas={"A": 1.0},
        alpha_std=0.0,
        cv_rmse_by_degree={2: 0.0},
    )
    assert ch.slope_at_max == pytest.approx(-0.6)
    th = np.linspace(-2, 20, 2201)
    f = ch.evaluate(th)
    assert np.all(f[th < 0] == 0.0)
    assert ch.evaluate(0.0) == 0.0
    assert np.all(np.diff(f[th >= 8.0]) >= -1e-12)
    assert ch.evaluate(20.0) == pytest.approx(8.0 - 6.4)
    # an increasing one continues along its tangent
    ch2 = Characteristic((0.5, 0.1), 2, 5.0, {"A": 1.0}, 0.0, {2: 0.0})
    assert ch2.evaluate(7.0) == pytest.approx(0.5 * 5 + 0.1 * 25 + (0.5 + 2 * 0.1 * 5) * 2)
    # continuity at theta_max
    eps = 1e-9
    assert ch2.evaluate(5.0 + eps) == pytest.approx(ch2.evaluate(5.0 - eps), abs=1e-7)
    with pytest.raises(InputError):
        Characteristic((1.0,), 2, 5.0, {}, 0.0, {})


def test_real_tester_data() -> None:
    lab = load_lab()
    ch = fit_characteristic(lab.tester)
    assert len(ch.alphas) == 5
    assert np.mean(list(ch.alphas.values())) == pytest.approx(1.0, abs=1e-12)
    assert all(0.8 < a < 1.2 for a in ch.alphas.values())
    assert 0 < ch.alpha_std < 0.1
    assert 1 <= ch.degree <= 10
    # the common range: every curve runs ~570 deg past its onset (to 2.6 Nm)
    assert math.radians(540) < ch.theta_max_rad < math.radians(600)
    th = np.linspace(0, ch.theta_max_rad, 500)
    f = ch.evaluate(th)
    assert np.isfinite(f).all()
    # the fit reaches the end torque of the curves (~2.6 Nm) and its error is small
    assert ch.value_at_max == pytest.approx(2.6, abs=0.2)
    assert ch.rmse_Nm < 0.05
    for name, c in lab.tester.items():
        assert ch.onsets_rad[name] == c.onset_rad
    s = alpha_spread(ch)
    assert s["n"] == 5 and s["mean"] == pytest.approx(1.0)
    assert s["min"] <= 1.0 <= s["max"]
    assert s["per_sample"] == ch.alphas
    assert ch.as_dict()["degree"] == ch.degree
