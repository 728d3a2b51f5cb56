"""The executable spec of the core's time loop, in plain Python.

:func:`simulate_reference` integrates one run exactly as ``run()`` in
``rust/src/model/time_loop.rs`` does, step by step and in the same order of floating-point
operations, so that it agrees with the Rust core sample by sample (bit for bit, as long
as both use the same libm for sin, cos and exp; the speed-sensor disturbance's sine is
the core's polynomial one, :func:`~capper_tune.twin.reference_sine.disturbance_sin`). It is written for reading, not for speed:
a Python loop over the steps, one small class per block of the model.

Per step (``k >= 1``, ``t = k dt``):

1. vertical reference y_ref(Omega t) from the cam spline, P position loop on electrical
   angle, speed PI with clamp and anti-windup -> i_q,ref (vertical);
2. rotational reference generator: rotation start, contact, slowing trigger on the
   filtered drive torque estimate (and its optional delay), rate limit; the measured speed
   with its disturbance; speed PI -> i_q,ref (rotational);
3. current loops of both axes: ``switching``, per-phase hysteresis of a two-level
   inverter with Park of the leg voltages and the exact-exponential dq step; or
   ``averaged``, a first-order lag;
4. torques (eq. 3.17), the drive torque estimate and its filters;
5. resistant torque: alpha f(theta_wrap), the effects, the no-load torque until slowing,
   clamped at zero; the axial force of the preloaded head-cap compliance;
6. mechanics (semi-implicit Euler); the resistive load holds the head instead of
   reversing it;
7. output rows: instantaneous states, and channel means over the output interval.

Only the run dict's contents are used (``Config.to_core(fidelity)``); the result has the
columns of ``capper_tune._core.OUTPUT_NAMES``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from capper_tune.twin.reference_sine import disturbance_sin
from capper_tune.twin.reference_tables import (
    CamProfile,
    Characteristic,
    _clamp,
    _fmax,
    _round,
)

__all__ = ["OUTPUT_NAMES", "ReferenceDiverged", "simulate_reference"]

TAU = 2.0 * math.pi
SQRT3_2 = 0.8660254037844386  # sqrt(3)/2, as in transforms.rs

#: The output channels, as ``capper_tune._core.OUTPUT_NAMES``.
OUTPUT_NAMES = (
    "time_s",
    "height_m",
    "height_ref_m",
    "vert_speed_m_s",
    "head_angle_rad",
    "head_speed_rad_s",
    "head_speed_meas_rad_s",
    "wrap_angle_rad",
    "rot_torque_Nm",
    "rot_shaft_torque_Nm",
    "vert_torque_Nm",
    "load_torque_Nm",
    "iq_ref_rot_A",
    "iq_ref_vert_A",
    "iq_rot_A",
    "iq_vert_A",
    "rot_speed_ref_rad_s",
    "axial_force_N",
    "id_rot_A",
)


class ReferenceDiverged(ArithmeticError):
    """The reference run produced NaN, inf or a runaway value (as ``CoreError::Diverged``)."""

    def __init__(self, t: float, signal: str, value: float) -> None:
        super().__init__(f"diverged at t = {t:.6f} s in signal '{signal}' (value {value})")
        self.t, self.signal, self.value = t, signal, value


# --- Rust float semantics ---------------------------------------------------------------


class PiController:
    """Speed PI: electrical speed error [rad/s] -> i_q reference [A], clamped at +-limit;
    the integrator stops while the output is saturated in the error's direction."""

    def __init__(self, kp: float, ki: float, limit: float) -> None:
        self.kp, self.ki, self.limit, self.integ = kp, ki, limit, 0.0

    def update(self, err: float, dt: float) -> float:
        u = self.kp * err + self.integ
        sat_hi = u >= self.limit and err > 0.0
        sat_lo = u <= -self.limit and err < 0.0
        if not (sat_hi or sat_lo):
            self.integ = _clamp(self.integ + self.ki * err * dt, -self.limit, self.limit)
        return _clamp(self.kp * err + self.integ, -self.limit, self.limit)


# --- PMSM and current loops (pmsm.rs, transforms.rs, model.rs) ---------------------------


class Pmsm:
    """Electrical data of one PMSM (eq. 3.13, 3.17) and its exact-exponential dq step."""

    def __init__(self, pole_pairs: float, r: float, l_d: float, l_q: float, lam: float, dt: float) -> None:
        self.pole_pairs, self.r, self.l_d, self.l_q, self.lam = pole_pairs, r, l_d, l_q, lam
        self.e_d = math.exp(-r * dt / l_d)
        self.e_q = math.exp(-r * dt / l_q)
        self.inv_r = 1.0 / r

    def k_t(self) -> float:
        return 1.5 * self.pole_pairs * self.lam

    def torque(self, i_q: float, i_d: float) -> float:
        """T = 1.5 P [lambda + (L_d - L_q) i_d] i_q [Nm]."""
        return 1.5 * self.pole_pairs * (self.lam + (self.l_d - self.l_q) * i_d) * i_q

    def step(self, i_q: float, i_d: float, v_q: float, v_d: float, omega_e: float) -> tuple[float, float]:
        """Voltages and speed coupling held over the step; the R-L part exactly."""
        iq_ss = (v_q - omega_e * (self.l_d * i_d + self.lam)) * self.inv_r
        id_ss = (v_d + omega_e * self.l_q * i_q) * self.inv_r
        return iq_ss + (i_q - iq_ss) * self.e_q, id_ss + (i_d - id_ss) * self.e_d


def _phase_trig(c: float, s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """cos, sin of theta_e, theta_e - 2 pi/3, theta_e + 2 pi/3 from (cos, sin) theta_e."""
    cb = -0.5 * c + SQRT3_2 * s
    cc = -0.5 * c - SQRT3_2 * s
    sb = -0.5 * s - SQRT3_2 * c
    sc = -0.5 * s + SQRT3_2 * c
    return (c, cb, cc), (s, sb, sc)


def _rotate_small(c: float, s: float, delta: float) -> tuple[float, float]:
    """Rotate the unit phasor by a small angle with a 4th-order series (no sin/cos)."""
    d2 = delta * delta
    cd = 1.0 - d2 * (0.5 - d2 / 24.0)
    sd = delta * (1.0 - d2 / 6.0)
    return c * cd - s * sd, s * cd + c * sd


class HysteresisAxis:
    """Two-level inverter under per-phase hysteresis (band/2 per phase, i_d* = 0)."""

    def __init__(self, motor: Pmsm, band: float, v_dc: float, i_q0: float) -> None:
        self.m = motor
        self.half_band = 0.5 * band
        self.v_scale = (2.0 / 3.0) * 0.5 * v_dc  # Park of the legs +-V_dc/2
        self.c, self.s = 1.0, 0.0
        self.theta_e_last = math.nan
        self.legs = [1.0, -1.0, -1.0]
        self.i_q, self.i_d = i_q0, 0.0
        self.toggles = 0
        self.k = 0

    def step(self, iq_ref: float, theta_m: float, omega_m: float) -> tuple[float, float]:
        theta_e = self.m.pole_pairs * theta_m
        self.k = (self.k + 1) & 0xFFFFFFFF
        delta = theta_e - self.theta_e_last
        # Exact sin/cos every 4096 steps and on a jump (the first step); a small rotation
        # of the phasor otherwise.
        if self.k & 4095 == 0 or not (abs(delta) < 0.05):
            self.s, self.c = math.sin(theta_e), math.cos(theta_e)
        else:
            self.c, self.s = _rotate_small(self.c, self.s, delta)
        self.theta_e_last = theta_e
        cs, ss = _phase_trig(self.c, self.s)
        v_q = 0.0
        v_d = 0.0
        for x in range(3):
            i_x = self.i_q * cs[x] + self.i_d * ss[x]
            err = iq_ref * cs[x] - i_x
            if err > self.half_band:
                leg = 1.0
            elif err < -self.half_band:
                leg = -1.0
            else:
                leg = self.legs[x]
            if leg != self.legs[x]:
                self.toggles += 1
                self.legs[x] = leg
            v_q += leg * cs[x]
            v_d += leg * ss[x]
        self.i_q, self.i_d = self.m.step(
            self.i_q, self.i_d, v_q * self.v_scale, v_d * self.v_scale, self.m.pole_pairs * omega_m
        )
        return self.i_q, self.i_d


class LagAxis:
    """Ideal current loop of the averaged fidelity: first-order lag, i_d = 0."""

    def __init__(self, a: float, i_q0: float) -> None:
        self.a, self.i_q = a, i_q0

    def step(self, iq_ref: float, theta_m: float, omega_m: float) -> tuple[float, float]:
        self.i_q += (iq_ref - self.i_q) * self.a
        return self.i_q, 0.0


def _lag_coeff(dt: float, tau: float) -> float:
    return 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)


# --- effects (effects.rs) -------------------------------------------------------------------


def _cap_height(y_contact: float, pitch_per_rad: float, theta_wrap: float, theta_eng: float) -> float:
    """The cap height driven by the thread: one pitch per turn after engagement, >= 0."""
    return _fmax(y_contact - pitch_per_rad * _fmax(theta_wrap - theta_eng, 0.0), 0.0)


def _axial_force(p: Mapping[str, float], compression: float, contact: bool) -> float:
    """Axial force of the head on the cap [N] (axial_load): the head spring's
    preload from contact, plus its stiffness times the compression."""
    return p["top_load_preload"] + p["top_load_k"] * compression if contact else 0.0


def _spindle_effects(p: Mapping[str, float], dd: Sequence[float], omega: float, theta_wrap: float,
                     f_theta: float, compression: float, contact: bool, engaged: bool,
                     rotating: bool, f_axial: float) -> float:
    """Extra resistant torque of the effect library [Nm] (before the clamp at zero)."""
    tau = 0.0
    if rotating:
        tau += p["coulomb_T"] + p["viscous_b"] * omega
        if p["stribeck_T"] != 0.0:
            tau += p["stribeck_T"] * math.exp(-omega / p["stribeck_omega"])
    if contact:
        if engaged:  # the axial force loads the engaged thread flanks
            tau += p["top_load_mu_r"] * f_axial
            if p["top_load_mu_c"] != 0.0:  # the compression force's friction alone
                tau += p["top_load_mu_c"] * (p["top_load_k"] * compression)
            if p["engaged_viscous_b"] != 0.0 or p["engaged_coulomb_T"] != 0.0:  # T_e + b_e omega
                tau += p["engaged_coulomb_T"] + p["engaged_viscous_b"] * omega
            if p["thread_weak_s"] != 0.0:  # the cap's torque falls at speed: -s (1 - e^(-w / w_w)) alpha f
                tau += p["thread_weak_s"] * math.expm1(-omega / p["thread_weak_omega"]) * (p["alpha"] * f_theta)
            if p["eng_periodic_amp"] != 0.0 or p["eng_periodic_mean"] != 0.0:  # locked to engagement
                tau += p["eng_periodic_mean"] + p["eng_periodic_amp"] * math.sin(
                    p["eng_periodic_harmonic"] * (theta_wrap - p["theta_eng"]) + p["eng_periodic_phase"])
        if p["periodic_amp"] != 0.0:
            tau += p["periodic_amp"] * math.sin(p["periodic_harmonic"] * theta_wrap + p["periodic_phase"])
        if any(c != 0.0 for c in dd):
            th = theta_wrap
            phi = (omega, 1.0 if omega > 0.0 else 0.0, omega * omega, f_theta, th, math.sin(th),
                   math.cos(th), math.sin(2.0 * th), math.cos(2.0 * th), compression)
            acc = -0.0
            for a, b in zip(phi, dd, strict=False):
                acc += a * b
            tau += acc
    return tau


_DEFAULTS = {
    "gravity": 9.81, "band": 0.1, "current_tau": 1.0e-4, "vert_kpp": 1100.0,
    "torque_filter": 1.0e-3, "rot_ref_ramp": 0.0, "out_dt": 1.0e-3, "alpha": 1.0,
    "theta_eng": 0.0, "speed_dist_amp": 0.0, "speed_dist_freq": 0.0,
    "speed_dist_per_rev": 0.0, "speed_dist_phase": 0.0, "top_load_k": 0.0,
    "top_load_mu_r": 0.0, "top_load_mu_c": 0.0, "top_load_preload": 0.0, "viscous_b": 0.0, "coulomb_T": 0.0, "stribeck_T": 0.0, "stribeck_omega": 1.0, "periodic_amp": 0.0,
    "periodic_harmonic": 1.0, "periodic_phase": 0.0, "slowing_delay": 0.0,
    "slowing_filter": 0.0, "kt_scale": 1.0, "inertia_scale": 1.0, "engaged_viscous_b": 0.0,
    "engaged_coulomb_T": 0.0, "thread_weak_s": 0.0, "thread_weak_omega": 1.0, "eng_periodic_amp": 0.0, "eng_periodic_harmonic": 1.0,
    "eng_periodic_phase": 0.0, "eng_periodic_mean": 0.0,
}  # fmt: skip


# --- the time loop (model.rs: run) --------------------------------------------------------


def simulate_reference(run: Mapping[str, Any], t_end: float, fidelity: str = "switching",
                       extra_torque: Callable[..., float] | None = None) -> np.ndarray:
    """Integrate one run in plain Python; rows as the core's output table.

    Parameters
    ----------
    run : the run dict of ``Config.to_core(fidelity)``: ``params`` (SI, core names),
        ``cam_angle``, ``cam_height``, ``poly``, ``dd_coeffs``
    t_end : end time [s]; replaces ``params["t_end"]``
    fidelity : "switching" (the spec) or "averaged"
    extra_torque : a foreign torque form, ``extra_torque(omega, theta_wrap, theta_eng,
        f_axial, contact, engaged, rotating) -> float`` [Nm], added to the effect
        library's spindle torque (before the clamp at zero); None adds nothing

    Returns
    -------
    (n_rows, 19) float64 array, columns :data:`OUTPUT_NAMES`, SI units.
    """
    p = dict(_DEFAULTS)
    p.update({k: float(v) for k, v in run["params"].items()})
    p["t_end"] = float(t_end)
    dd = [0.0] * 10
    for i, c in enumerate(np.asarray(run.get("dd_coeffs", []), dtype=np.float64)):
        dd[i] = float(c)
    cam = CamProfile(np.asarray(run["cam_angle"], dtype=np.float64), np.asarray(run["cam_height"], dtype=np.float64))
    charac = Characteristic(np.asarray(run["poly"], dtype=np.float64), p["poly_theta_max"])

    dt = p["dt"]
    m_rot = Pmsm(p["rot_pole_pairs"], p["rot_R"], p["rot_Ld"], p["rot_Lq"], p["rot_lambda"], dt)
    m_vert = Pmsm(p["vert_pole_pairs"], p["vert_R"], p["vert_Ld"], p["vert_Lq"], p["vert_lambda"], dt)
    s_screw = p["vert_lead"] / TAU  # [m/rad]
    kt_v = m_vert.k_t()
    g_hold = p["vert_mass"] * p["gravity"] * s_screw / kt_v  # i_q holding the weight [A]

    if fidelity == "switching":
        l_min = min(p["rot_Ld"], p["rot_Lq"], p["vert_Ld"], p["vert_Lq"])
        if dt > 1.0e-6 + 1e-15 or p["V_dc"] * dt / l_min > 0.5 * p["band"]:
            raise ValueError("dt too coarse for the switching fidelity")
        axes = (HysteresisAxis(m_rot, p["band"], p["V_dc"], 0.0),
                HysteresisAxis(m_vert, p["band"], p["V_dc"], g_hold))  # fmt: skip
    elif fidelity == "averaged":
        a = 1.0 - math.exp(-dt / p["current_tau"])
        axes = (LagAxis(a, 0.0), LagAxis(a, g_hold))
    else:
        raise ValueError(f"unknown fidelity {fidelity!r}")

    n_steps = _round(p["t_end"] / dt)
    out_every = max(_round(p["out_dt"] / dt), 1)
    n_rows = n_steps // out_every + 1
    rows = np.empty((n_rows, len(OUTPUT_NAMES)))

    j_vert = p["vert_J_motor"] + p["vert_mass"] * s_screw * s_screw
    j_rot = (p["rot_J_motor"] + p["rot_J_head"]) * p["inertia_scale"]
    dt_j_vert = dt / j_vert
    dt_j_rot = dt / j_rot
    weight = p["vert_mass"] * p["gravity"]
    pitch_per_rad = p["thread_pitch"] / TAU
    inv_s_screw = 1.0 / s_screw
    P_r, P_v = m_rot.pole_pairs, m_vert.pole_pairs
    kpp_v = p["vert_kpp"] * P_v
    phi_contact = cam.first_down_crossing(p["y_contact"])
    if phi_contact is None:
        raise ValueError("y_contact: the cam never descends to the contact height")
    t_contact = phi_contact / p["cam_speed"]

    pi_rot = PiController(p["rot_kp"], p["rot_ki"], p["rot_I_lim"])
    pi_vert = PiController(p["vert_kp"], p["vert_ki"], p["vert_I_lim"])
    pi_vert.integ = _clamp(g_hold, -p["vert_I_lim"], p["vert_I_lim"])

    th_v = cam.height(0.0) / s_screw  # vertical motor angle [rad]
    om_v = 0.0
    th_r = 0.0  # head angle [rad]
    om_r = 0.0
    th_at_contact = 0.0
    contact = triggered = slowed = released = False
    release_steps = max(math.ceil(p["stall_release"] / dt), 1) if p.get("stall_release", 0.0) > 0.0 else None
    held_from: int | None = None
    t_trigger = math.nan
    om_ref = 0.0
    tq_f1 = tq_f2 = 0.0  # drive torque estimate, filtered; after the slowing filter
    b1 = _lag_coeff(dt, p["torque_filter"])
    b2 = _lag_coeff(dt, p["slowing_filter"])
    ramp_step = p["rot_ref_ramp"] * dt if p["rot_ref_ramp"] > 0.0 else math.inf
    dist_on = p["speed_dist_amp"] != 0.0
    iq_v = g_hold
    acc = [0.0] * 10
    i_runaway = 50.0 * max(p["rot_I_lim"], p["vert_I_lim"])
    om_runaway = 100.0 * p["omega_head"] + 1000.0

    def disturbance(t: float) -> float:
        return p["speed_dist_amp"] * disturbance_sin(
            TAU * p["speed_dist_freq"] * t + p["speed_dist_per_rev"] * th_r + p["speed_dist_phase"]
        )

    t = 0.0
    until_out = out_every
    row_i = 0
    for k in range(n_steps + 1):
        if k > 0:
            t = k * dt
            # 1. vertical reference and cascade P -> PI
            y_ref = cam.height(p["cam_speed"] * t)
            om_e_ref_v = kpp_v * (y_ref * inv_s_screw - th_v)
            iq_ref_v = pi_vert.update(om_e_ref_v - P_v * om_v, dt)

            # 2. rotational reference generator and speed PI
            rotating = t >= p["t_rot_start"]
            if not contact and t >= t_contact:
                contact = True
                th_at_contact = th_r
            if contact and not triggered and tq_f2 >= p["T_slow"]:
                triggered = True
                t_trigger = t
            if triggered and not slowed and t >= t_trigger + p["slowing_delay"]:
                slowed = True
            target = 0.0 if not rotating or released else (p["omega_closure"] if slowed else p["omega_head"])
            om_ref += _clamp(target - om_ref, -ramp_step, ramp_step)
            om_meas = om_r + disturbance(t) if dist_on else om_r
            iq_ref_r = pi_rot.update(P_r * (om_ref - om_meas), dt)
            if released:  # the spindle drive is off after the stall
                pi_rot.integ = 0.0
                iq_ref_r = 0.0

            # 3. current loops
            iq_r, id_r = axes[0].step(iq_ref_r, th_r, om_r)
            iq_v, id_v = axes[1].step(iq_ref_v, th_v, om_v)

            # 4. torques and the drive's torque estimate (filtered for the slowing logic)
            t_shaft = p["kt_scale"] * m_rot.torque(iq_r, id_r)
            t_vert = m_vert.torque(iq_v, id_v)
            tq_est = p["rot_Kt_nominal"] * iq_r
            tq_f1 += (tq_est - tq_f1) * b1
            tq_f2 += (tq_f1 - tq_f2) * b2

            # 5. resistant torque and the head-cap compliance
            y = s_screw * th_v
            theta_wrap = th_r - th_at_contact if contact else 0.0
            f_theta = charac.eval(theta_wrap - p["theta_eng"]) if contact else 0.0
            compression = _fmax(_cap_height(p["y_contact"], pitch_per_rad, theta_wrap, p["theta_eng"]) - y, 0.0)
            f_ax = _axial_force(p, compression, contact)
            engaged = contact and theta_wrap >= p["theta_eng"]
            tau_res = p["alpha"] * f_theta + _spindle_effects(
                p, dd, om_r, theta_wrap, f_theta, compression, contact, engaged, rotating, f_ax
            )
            if extra_torque is not None:
                tau_res += extra_torque(om_r, theta_wrap, p["theta_eng"], f_ax, contact, engaged, rotating)
            if rotating and not slowed:
                tau_res += p["rot_T_noload"]
            tau_res = _fmax(tau_res, 0.0)

            # 6. mechanics, semi-implicit Euler; the resistive load holds the head
            om_v += dt_j_vert * (t_vert + s_screw * (f_ax - weight))
            th_v += dt * om_v
            om_new = om_r + dt_j_rot * (t_shaft - tau_res)
            if om_new < 0.0:
                om_new = 0.0
                load = _clamp(t_shaft, 0.0, tau_res)
            else:
                load = tau_res
            om_r = om_new
            th_r += dt * om_r
            # drive switch-off once the head has been held stalled for stall_release
            if slowed and not released and release_steps is not None:
                if om_r == 0.0:
                    if held_from is None:
                        held_from = k
                    elif k - held_from >= release_steps:
                        released = True
                        om_ref = 0.0
                else:
                    held_from = None

            vals = (tq_est, t_shaft, kt_v * iq_v, load, iq_ref_r, iq_ref_v, iq_r, iq_v, f_ax, id_r)
            for i, v in enumerate(vals):
                acc[i] += v
            until_out -= 1
            if until_out != 0:
                continue
            until_out = out_every

        # 7. output row: states now, means of the channels over the interval
        n = 1.0 if k == 0 else float(out_every)
        if k == 0:
            acc = [0.0, 0.0, kt_v * iq_v, 0.0, 0.0, g_hold, 0.0, iq_v, 0.0, 0.0]
        row = (
            t,
            s_screw * th_v,
            cam.height(p["cam_speed"] * t),
            s_screw * om_v,
            th_r,
            om_r,
            om_r + (disturbance(t) if dist_on else 0.0),
            th_r - th_at_contact if contact else 0.0,
            acc[0] / n, acc[1] / n, acc[2] / n, acc[3] / n, acc[4] / n, acc[5] / n,
            acc[6] / n, acc[7] / n,
            om_ref,
            acc[8] / n, acc[9] / n,
        )  # fmt: skip
        _check_row(row, t, om_runaway, i_runaway)
        rows[row_i] = row
        row_i += 1
        acc = [0.0] * 10
    return rows


def _check_row(row: Sequence[float], t: float, om_max: float, i_max: float) -> None:
    for j, v in enumerate(row):
        if not math.isfinite(v):
            raise ReferenceDiverged(t, OUTPUT_NAMES[j], v)
    for j, lim in ((5, om_max), (14, i_max), (15, i_max), (1, 10.0)):
        if abs(row[j]) > lim:
            raise ReferenceDiverged(t, OUTPUT_NAMES[j], row[j])
