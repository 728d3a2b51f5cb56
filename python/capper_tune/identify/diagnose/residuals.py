"""Residual analysis of the current model, the start points traced from the residuals
(:func:`initial_guess`), and the sparse data-driven term (LassoCV).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import lsq_linear

from capper_tune import _core
from capper_tune.identify.cases import Case
from capper_tune.identify.metrics import sim_comparison
from capper_tune.io.campaign import Lab
from capper_tune.twin.config import characteristic_for_lab
from capper_tune.twin.sim import SimResult

# --------------------------------------------------------------------------------------
# residual analysis and the data-driven term
# --------------------------------------------------------------------------------------

#: the harmonics per revolution the residual analysis scores (the periodic effects' range)
HARMONICS = (1, 2, 3, 4, 5, 6)


def _features(case: Case, lab: Lab) -> tuple[pd.DataFrame, np.ndarray]:
    """Measured-signal features (as in ``_core.DATA_DRIVEN_FEATURES``) on the moving part of
    the capping window, and the mask of usable samples (away from the slowing transient)."""
    cm, em = case.measured
    ch = characteristic_for_lab(lab)
    th = np.radians(cm["wrap_deg"].to_numpy())
    om = cm["speed_rpm"].to_numpy() * 2 * math.pi / 60
    eng = math.radians(case.config.cap.engagement_angle_deg)
    pitch = lab.machine.container.thread_pitch_mm * 1e-3 * lab.machine.container.thread_starts
    y = cm["height_mm"].to_numpy() * 1e-3
    zc = np.maximum(case.config.recipe.contact_height_mm * 1e-3 - pitch / (2 * math.pi) * np.maximum(th - eng, 0.0), 0.0)
    feats = pd.DataFrame(
        {
            "omega": om,
            "sign_omega": (om > 0.5).astype(float),
            "omega_sq": om * om,
            "f_theta": ch.evaluate(th - eng),
            "theta_wrap": th,
            "sin_theta": np.sin(th),
            "cos_theta": np.cos(th),
            "sin_2theta": np.sin(2 * th),
            "cos_2theta": np.cos(2 * th),
            "compression": np.maximum(zc - y, 0.0),
        }
    )
    t = cm["t_s"].to_numpy()
    mask = (t >= em.t_contact_s) & (t <= em.t_stop_s - 0.005) & ~((t > em.t_slowing_s - 0.005) & (t < em.t_slowing_s + 0.04))
    return feats, mask


def _torque_residual(case: Case, res: SimResult) -> np.ndarray:
    cm, _ = case.measured
    cs, _ = sim_comparison(res)
    return np.interp(cm["t_s"], cs["t_s"], cs["torque_Nm"]) - cm["torque_Nm"].to_numpy()


def data_driven_coeffs(ref: Case, res: SimResult, lab: Lab) -> tuple[dict[str, float], str]:
    """Sparse regression (LassoCV) of the missing torque (measured - simulated) on measured
    features; returns coefficients in feature units and the equation."""
    from sklearn.linear_model import LassoCV

    feats, mask = _features(ref, lab)
    target = -_torque_residual(ref, res)[mask]
    X = feats[mask].to_numpy()
    mu, sd = X.mean(axis=0), X.std(axis=0)
    sd[sd == 0] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reg = LassoCV(cv=5, random_state=0, max_iter=20000).fit((X - mu) / sd, target)
    coef = reg.coef_ / sd
    intercept = float(reg.intercept_ - np.sum(coef * mu))
    names = list(_core.DATA_DRIVEN_FEATURES)
    out = {n: float(c) for n, c in zip(names, coef, strict=True) if abs(c) > 1e-12}
    # the intercept acts while the cap turns: carry it on sign_omega
    out["sign_omega"] = out.get("sign_omega", 0.0) + intercept
    eq = "tau_dd [Nm] = " + " + ".join(f"{c:.4g}*{n}" for n, c in out.items() if abs(c) > 1e-12)
    return out, eq


def axial_force_estimate(case: Case, res: SimResult, lab: Lab) -> tuple[np.ndarray, np.ndarray]:
    """The axial force the measured vertical torque shows, where the model has none [N]:
    F = (T_v,sim - T_v,meas) / s over the capping window (each relative to its level before
    contact; s = lead / 2 pi [m/rad]), since the axial force loads the screw with s F.
    Returns the force on the measured time axis (0 outside contact..stop) and the mask of
    the window."""
    cm, em = case.measured
    cs, _ = sim_comparison(res)
    s = lab.machine.vertical.mechanics.screw_lead_mm * 1e-3 / (2 * math.pi)
    t = cm["t_s"].to_numpy()
    d = np.interp(t, cs["t_s"], cs["vert_torque_Nm"]) - cm["vert_torque_Nm"].to_numpy()
    pre = (t >= em.t_contact_s - 0.05) & (t < em.t_contact_s)
    win = (t >= em.t_contact_s) & (t <= em.t_stop_s)
    f = np.where(win, (d - (d[pre].mean() if pre.any() else 0.0)) / s, 0.0)
    return f, win


def load_torque_estimate(ref: Case, res: SimResult) -> np.ndarray:
    """The resistant torque on the spindle as the measured trace shows it [Nm]: the drive's
    torque estimate minus the inertia torque, T_load = T_meas - J d^2 theta / dt^2, with J
    the current model's spindle inertia (rotor plus head, times its ``inertia_scale``) and
    theta the drive's angle counter (second derivative by a Savitzky-Golay filter, 9
    samples, cubic; the counter carries no speed-sensor disturbance). Below the speed
    loop's bandwidth the two are equal; above it (a torque ripple at a few times the
    rotation frequency) the motor torque shows the load attenuated and delayed, and the
    load torque does not."""
    from scipy.signal import savgol_filter

    cm, _ = ref.measured
    t = cm["t_s"].to_numpy()
    th = np.radians(cm["wrap_deg"].to_numpy())
    rot = res.config.machine.rotational
    j = (rot.motor.rotor_inertia_kgm2 + rot.mechanics.head_inertia_kgm2) * float(res.config.effects.get("inertia_scale", {}).get("scale", 1.0))
    if len(t) < 9:
        return cm["torque_Nm"].to_numpy()
    acc = savgol_filter(th, 9, 3, deriv=2, delta=float(np.median(np.diff(t))))
    return cm["torque_Nm"].to_numpy() - j * acc


def initial_guess(ref: Case, res: SimResult, lab: Lab, name: str, fixed: Mapping[str, float],
                  alpha_fixed: float | None = None, load_torque: bool = False) -> dict[str, float] | None:
    """A start point for ``name`` traced from the residuals of the current model on the
    reference test, by linear least squares on measured signals (``None`` where the effect
    has no linear signature). The measured torque while the head turns steadily (contact to
    stop, without the slowing transient) is regressed as

        T_meas - T_other = alpha f(theta - theta_eng) + sum_j c_j phi_j

    with T_other what the current model adds to alpha f (the no-load torque before the
    slowing, and the torque of the effects it has already, read off its own run) and phi
    the effect's own signature: omega (viscous), 1 (Coulomb), sin and cos of k theta
    (periodic; for the engagement-locked one of k (theta - theta_eng), and 1 for its mean
    part), each times "engaged" (theta >= theta_eng) for the engaged-only forms, and for
    the top-load friction the engaged axial force F = F0 + k x (the compression friction:
    k x alone). For ``axial_load`` (no
    spindle torque of its own) F0 and k come from a regression of the force in the
    vertical torque (see :func:`axial_force_estimate`) on the compression x of the
    head-cap compliance; ``top_load_friction`` and ``compression_friction`` take them from the current model's
    ``axial_load`` (without one it traces them too, as ``axial_load.*`` keys). Returns the effect's parameters and ``base.alpha``, keyed as the
    candidate study's space.

    ``alpha_fixed``: alpha is not regressed but held at this value (the campaign
    diagnose's second start point: the cap as the tester curves say, every torque beyond
    alpha f the effect's), on the detector's own engagement angle.

    ``load_torque``: regress the load torque the trace shows (:func:`load_torque_estimate`)
    rather than the drive's torque estimate (the campaign diagnose: the speed loop passes
    a ripple at a few times the rotation frequency on to the motor torque attenuated and
    delayed, so the motor torque's regression traces it too small and at the wrong
    phase)."""
    feats, _ = _features(ref, lab)
    cm, em = ref.measured
    t = cm["t_s"].to_numpy()
    om = feats["omega"].to_numpy()
    th = np.radians(cm["wrap_deg"].to_numpy())
    steady = ((t >= em.t_contact_s + 0.005) & (t <= em.t_slowing_s - 0.005)) | ((t >= em.t_slowing_s + 0.04) & (t <= em.t_stop_s - 0.005))
    steady &= om > 0.5
    if steady.sum() < 20:
        return None
    # What the current model adds to alpha f: the no-load torque before the slowing and,
    # when it has effects already, their torque read off its own run (its resistant torque
    # minus alpha f and the no-load torque, where that run's head moves)
    t_nl = lab.machine.rotational.mechanics.no_load_torque_Nm
    other = np.where(t < em.t_slowing_s, t_nl, 0.0)
    if res.config.effects:
        ts = res.si("time_s")
        theta_eng = math.radians(max(res.config.cap.engagement_angle_deg + res.config.cap.engagement_offset_deg, 0.0))
        f_sim = np.where(ts >= res.summary["t_contact_s"], characteristic_for_lab(lab).evaluate(res.si("wrap_angle_rad") - theta_eng), 0.0)
        extra = res.si("load_torque_Nm") - res.config.cap.alpha * f_sim - np.where(ts < res.summary["t_slowing_s"], t_nl, 0.0)
        other = other + np.interp(t, ts, np.where(res.si("head_speed_rad_s") > 0.5, extra, 0.0))
    y = (load_torque_estimate(ref, res) if load_torque else cm["torque_Nm"].to_numpy()) - other
    f = feats["f_theta"].to_numpy()
    engaged = th >= math.radians(ref.config.cap.engagement_angle_deg)
    out: dict[str, float] = {}
    brought: dict[str, float] = {}  # start values of the effects the candidate brings along
    if name == "viscous_friction":
        cols, keys = [om], ["b_Nms_per_rad"]
    elif name == "coulomb_friction":
        cols, keys = [np.ones_like(om)], ["torque_Nm"]
    elif name == "angle_periodic_torque":
        k = float(fixed.get("harmonic_per_rev", 1.0))
        cols, keys = [np.sin(k * th), np.cos(k * th)], ["_sin", "_cos"]
    elif name in ("axial_load", "top_load_friction", "compression_friction"):
        x = feats["compression"].to_numpy()
        ax = res.config.effects.get("axial_load") if name != "axial_load" else None
        if ax:  # the force of the current model's axial load
            f0, kk = float(ax.get("preload_N", 0.0)), float(ax.get("stiffness_N_per_m", 0.0))
        else:
            fv, win = axial_force_estimate(ref, res, lab)
            w = win & (t >= em.t_contact_s + 0.005)
            if w.sum() < 20:
                return None
            (f0, kk), *_ = np.linalg.lstsq(np.column_stack([np.ones(w.sum()), x[w]]), fv[w], rcond=None)
        if name == "axial_load":  # no spindle torque of its own: alpha alone below
            out["preload_N"], out["stiffness_N_per_m"] = float(f0), float(kk)
            cols, keys = [], []
        else:
            force = kk * x if name == "compression_friction" else f0 + kk * x  # beyond the preload, or all of it
            cols, keys = [np.where(engaged, force, 0.0)], ["mu_r_m"]
            if not ax:  # the axial load comes with the friction (diagnose): its start too
                brought = {"axial_load.preload_N": float(f0), "axial_load.stiffness_N_per_m": float(kk)}
    elif name == "thread_speed_weakening":
        # alpha f - c f (1 - e^(-omega / omega_w)), c = alpha s, at the speed omega_w given
        # (fixed["speed_rad_s"], 10 rad/s by default): linear in alpha and c
        w = float(fixed.get("speed_rad_s", 10.0))
        cols, keys = [np.where(engaged, f * -np.expm1(-om / w), 0.0)], ["_c"]
        out["speed_rad_s"] = w
    elif name == "engaged_viscous_friction":
        cols, keys = [np.where(engaged, om, 0.0)], ["b_Nms_per_rad"]
    elif name == "engaged_friction":
        cols, keys = [engaged.astype(float)], ["torque_Nm"]
    elif name == "engagement_periodic_torque":
        k = float(fixed.get("harmonic_per_rev", 1.0))
        u = th - math.radians(ref.config.cap.engagement_angle_deg)
        cols = [np.where(engaged, np.sin(k * u), 0.0), np.where(engaged, np.cos(k * u), 0.0), engaged.astype(float)]
        keys = ["_sin", "_cos", "mean_Nm"]
    else:
        return None
    # alpha and the effect's coefficients are >= 0 (the periodic term's sin and cos are not)
    if alpha_fixed is not None:
        coef = np.array([float(alpha_fixed)])
        if cols:
            lo = [-np.inf if k.startswith("_") else 0.0 for k in keys]
            coef = np.concatenate([coef, lsq_linear(np.column_stack(cols)[steady], (y - alpha_fixed * f)[steady], bounds=(lo, np.inf)).x])
    else:
        A = np.column_stack([f, *cols])[steady]
        lo = [-np.inf if k.startswith("_") else 0.0 for k in ["alpha", *keys]]
        coef = lsq_linear(A, y[steady], bounds=(lo, np.inf)).x
    out["alpha"] = float(coef[0])
    for key, c in zip(keys, coef[1:], strict=True):
        out[key] = float(c)
    if name == "thread_speed_weakening":  # c = alpha s takes torque away: -c in the regression
        c = -out.pop("_c")
        out["weakening"] = float(np.clip(c / out["alpha"], 0.0, 0.9)) if out["alpha"] > 0 else 0.0
    if name in ("angle_periodic_torque", "engagement_periodic_torque"):
        a, b = out.pop("_sin"), out.pop("_cos")
        out["amplitude_Nm"], out["phase_rad"] = math.hypot(a, b), math.atan2(b, a)
    guess = {f"{name}.{k}": v for k, v in out.items() if k != "alpha"}
    guess.update(brought)
    guess["base.alpha"] = out["alpha"]
    return guess


def residual_analysis(cases: Sequence[Case], results: Sequence[SimResult | Exception], lab: Lab) -> dict[str, Any]:
    """Correlations of the torque residual with candidate regressors, pooled over tests."""
    rows: dict[str, list[np.ndarray]] = {}
    resid: list[np.ndarray] = []
    s = lab.machine.vertical.mechanics.screw_lead_mm * 1e-3 / (2 * math.pi)
    for c, r in zip(cases, results, strict=True):
        if isinstance(r, Exception):
            continue
        feats, mask = _features(c, lab)
        cm, em = c.measured
        cs, _ = sim_comparison(r)
        t = cm["t_s"].to_numpy()
        tq = _torque_residual(c, r)[mask]
        vres = np.interp(t, cs["t_s"], cs["vert_torque_Nm"]) - cm["vert_torque_Nm"].to_numpy()
        om = feats["omega"].to_numpy()
        acc = np.gradient(pd.Series(om).rolling(15, center=True, min_periods=1).mean().to_numpy(), t)
        reg = {
            "speed": om,
            "sign_speed": feats["sign_omega"].to_numpy(),
            **{f"sin_{k}theta": np.sin(k * np.radians(cm["wrap_deg"].to_numpy())) for k in HARMONICS},
            **{f"cos_{k}theta": np.cos(k * np.radians(cm["wrap_deg"].to_numpy())) for k in HARMONICS},
            "axial_load_from_vertical_torque_N": vres / s,
            "time_since_slowing_s": np.maximum(t - em.t_slowing_s, 0.0),
            "acceleration": acc,
            "f_theta": feats["f_theta"].to_numpy(),
        }
        for k, v in reg.items():
            rows.setdefault(k, []).append(v[mask])
        resid.append(tq)
    y = np.concatenate(resid) if resid else np.zeros(0)
    corr = {}
    for k, vs in rows.items():
        x = np.concatenate(vs)
        corr[k] = float(np.corrcoef(x, y)[0, 1]) if len(y) > 2 and np.std(x) > 0 and np.std(y) > 0 else 0.0
    harm = {k: math.hypot(corr[f"sin_{k}theta"], corr[f"cos_{k}theta"]) for k in HARMONICS}
    return {"torque_residual_correlation": corr, "periodic_strength_by_harmonic": harm, "torque_residual_rms_Nm": float(np.sqrt(np.mean(y * y))) if len(y) else float("nan")}
