//! A closed-form or invariant test for every effect of the library (and the model terms
//! they build on), through the public API only.
//!
//! Two kinds of check, per effect:
//! - the law itself, step by step: with `out_dt = dt` every output row is one step, the
//!   channel "means" are that step's values, and step k reads the states of row k - 1.
//!   The resistant torque `load_torque_Nm` and the axial force `axial_force_N` of row k
//!   must then be the design's formula (DESIGN.md, "The model" and the effect
//!   vocabulary) of the states of row k - 1, written out here from the design, not from
//!   the core. Tolerance: rounding (a few ulps of the largest term, 1e-12 absolute);
//! - a closed form of its consequence on the machine: the steady drive torque, the
//!   spin-up acceleration, the stall torque, the move of an event time. Each tolerance
//!   is derived from the physics next to it.
//!
//! Runs are in the averaged fidelity (dt = 50 us) on the lab data sheet with the
//! synthetic cam of `physics.rs`, unless stated.

mod common;

use capper_core::model::{simulate, Fidelity, RunInputs, SimOutput};
use common::*;

/// The per-step output of one run: each channel as a vector, row k = step k.
struct Steps {
    dt: f64,
    /// Rotation start [s].
    t_rot: f64,
    t: Vec<f64>,
    y: Vec<f64>,
    v_y: Vec<f64>,
    om: Vec<f64>,
    om_meas: Vec<f64>,
    wrap: Vec<f64>,
    t_sh: Vec<f64>,
    t_vert: Vec<f64>,
    load: Vec<f64>,
    iq_ref: Vec<f64>,
    iq: Vec<f64>,
    om_ref: Vec<f64>,
    f_ax: Vec<f64>,
    out: SimOutput,
}

impl Steps {
    fn new(out: SimOutput, dt: f64, t_rot: f64) -> Self {
        let c = |n: &str| col(&out, n);
        Self {
            dt,
            t_rot,
            t: c("time_s"),
            y: c("height_m"),
            v_y: c("vert_speed_m_s"),
            om: c("head_speed_rad_s"),
            om_meas: c("head_speed_meas_rad_s"),
            wrap: c("wrap_angle_rad"),
            t_sh: c("rot_shaft_torque_Nm"),
            t_vert: c("vert_torque_Nm"),
            load: c("load_torque_Nm"),
            iq_ref: c("iq_ref_rot_A"),
            iq: c("iq_rot_A"),
            om_ref: c("rot_speed_ref_rad_s"),
            f_ax: c("axial_force_N"),
            out,
        }
    }

    fn n(&self) -> usize {
        self.t.len()
    }

    /// The first row at or after time `t` [s] (the core's events are `k dt >= t_x`).
    fn row_at(&self, t: f64) -> usize {
        self.t.iter().position(|&x| x >= t).unwrap_or(self.n())
    }
}

const DT: f64 = 5.0e-5;

/// One step per row, averaged fidelity.
fn steps(over: &[(&'static str, f64)], poly: &[f64], dd: &[f64]) -> Steps {
    let mut all = vec![("dt", DT), ("out_dt", DT)];
    all.extend_from_slice(over);
    let mut inp = inputs(params(&all));
    inp.poly = poly.to_vec();
    inp.dd_coeffs = dd.to_vec();
    let out = simulate(&inp, Fidelity::Averaged).expect("simulation runs");
    Steps::new(out, DT, inp.params.t_rot_start)
}

/// Mean of `x` over rows [i0, i1).
fn mean(x: &[f64], i0: usize, i1: usize) -> f64 {
    x[i0..i1].iter().sum::<f64>() / (i1 - i0) as f64
}

/// Height of the cap driven by the thread (design, `axial_load`): the contact height
/// until the thread engages, then one pitch lower per turn, down to the neck ring [m].
fn cap_height(wrap: f64, theta_eng: f64) -> f64 {
    (Y_CONTACT - PITCH / std::f64::consts::TAU * (wrap - theta_eng).max(0.0)).max(0.0)
}

/// Everything a parameter set puts into the resistant torque besides the cap load and
/// the no-load torque, as a function of the states step k reads (row k - 1) [Nm].
type Extra<'a> = &'a dyn Fn(&Steps, usize) -> f64;

/// The law of the resistant torque, checked on every step that is not a hold (head
/// speed > 0 after the step; on a hold the applied load is the motor torque instead):
/// tau = max(0, alpha f(wrap - theta_eng) [contact] + T_nl [rotating, not slowed]
///           + extra).
/// Returns the number of steps checked and the largest |extra| seen.
fn check_load_law(
    s: &Steps,
    alpha: f64,
    theta_eng: f64,
    poly: &[f64],
    theta_max: f64,
    extra: Extra,
) -> (usize, f64) {
    let sm = &s.out.summary;
    let (t_contact, t_slowing) = (sm.t_contact_s, sm.t_slowing_s);
    let (mut checked, mut worst, mut big) = (0, 0.0f64, 0.0f64);
    for k in 1..s.n() {
        if s.om[k] <= 0.0 {
            continue;
        }
        let contact = s.t[k] >= t_contact;
        let rotating = s.t[k] >= s.t_rot;
        let slowed = s.t[k] >= t_slowing; // false while t_slowing is NaN
        let cap = if contact {
            alpha * charac(poly, theta_max, s.wrap[k - 1] - theta_eng)
        } else {
            0.0
        };
        let nl = if rotating && !slowed { ROT_T_NL } else { 0.0 };
        let x = extra(s, k);
        let expect = (cap + nl + x).max(0.0);
        let err = (s.load[k] - expect).abs();
        if err > worst {
            worst = err;
        }
        assert!(
            err <= 1e-12 * (1.0 + expect.abs()),
            "step {k} (t = {:.5} s): load {} vs the law {expect} (extra {x})",
            s.t[k],
            s.load[k]
        );
        big = big.max(x.abs());
        checked += 1;
    }
    eprintln!("law checked on {checked} steps, worst {worst:.2e} Nm, largest extra {big:.4} Nm");
    (checked, big)
}

/// The drive torque at steady speed before contact, over rotation start + 0.2 s to
/// contact - 5 ms. "Steady" is the speed PI's proportional droop below 300 rpm: its
/// integral gain was not raised with the proportional one (seed), so its time constant
/// K_ps / K_is is 12 s and the droop stays for the cycle.
struct Steady {
    /// Mean drive (shaft) torque [Nm].
    t: f64,
    /// Mean head speed [rad/s].
    om: f64,
    /// Largest minus smallest head speed in the window [rad/s].
    om_spread: f64,
    /// J |omega_end - omega_start| / window: by the momentum balance, the mean drive
    /// torque minus the mean resistant torque [Nm] (small, not zero: the droop is still
    /// settling).
    j_drift: f64,
}

fn steady_torque(s: &Steps) -> Steady {
    let i0 = s.row_at(T_ROT_START + 0.2);
    let i1 = s.row_at(s.out.summary.t_contact_s - 0.005);
    steady_over(s, i0, i1)
}

/// [`Steady`] over the rows [i0, i1).
fn steady_over(s: &Steps, i0: usize, i1: usize) -> Steady {
    assert!(i1 > i0 + 1000, "a window of at least 50 ms");
    let w = &s.om[i0 - 1..i1];
    let om_spread =
        w.iter().cloned().fold(f64::MIN, f64::max) - w.iter().cloned().fold(f64::MAX, f64::min);
    let j_drift = rot_inertia() * (s.om[i1 - 1] - s.om[i0 - 1]).abs() / (s.t[i1 - 1] - s.t[i0 - 1]);
    Steady {
        t: mean(&s.t_sh, i0, i1),
        om: mean(&s.om, i0, i1),
        om_spread,
        j_drift,
    }
}

/// The error budget of a steady torque difference against a closed form at the mean
/// speed: the two runs' J domega/dt (measured, see [`Steady::j_drift`]) and the friction
/// slope `slope` [Nm s/rad] times the speed spread in the window, with 10 % margin [Nm].
fn steady_budget(a: &Steady, b: &Steady, slope: f64) -> f64 {
    1.1 * (a.j_drift + b.j_drift + slope * a.om_spread.max(b.om_spread)) + 1e-12
}

// ---------------------------------------------------------------------------------------
// Mechanics: inertia_scale, and the momentum balance every effect acts through
// ---------------------------------------------------------------------------------------

/// Semi-implicit Euler on both axes, step by step: omega_k - omega_{k-1} =
/// dt (T_k - tau_k) / (J inertia_scale) on the spindle (on every step that is not a hold),
/// and omega_v,k - omega_v,k-1 = dt (T_v,k - s (m g - F_k)) / J_v on the screw, with the
/// axial force F pushing the head up. With every effect on at once. Tolerance: rounding
/// of the speed update, 1e-12 rad/s (the speeds are below 40 rad/s: 1e-14 ulp), 1e-9
/// rad/s on the screw (its speed is recovered as v / s).
#[test]
fn momentum_balance_per_step_with_inertia_scale() {
    for scale in [1.0, 1.7] {
        let s = steps(
            &[
                ("inertia_scale", scale),
                ("viscous_b", 1e-3),
                ("coulomb_T", 0.02),
                ("top_load_k", 2000.0),
                ("top_load_preload", 10.0),
                ("top_load_mu_r", 0.004),
                ("periodic_amp", 0.01),
                ("engaged_viscous_b", 5e-4),
                ("engaged_coulomb_T", 0.01),
                ("eng_periodic_amp", 0.01),
                ("eng_periodic_mean", 0.005),
                ("theta_eng", 0.5),
            ],
            &LAB_POLY,
            &[],
        );
        let j = rot_inertia() * scale;
        let (jv, sc) = (vert_inertia(), screw());
        let (mut n_rot, mut worst_rot, mut worst_v) = (0, 0.0f64, 0.0f64);
        for k in 1..s.n() {
            if s.om[k] > 0.0 {
                let expect = s.om[k - 1] + DT * (s.t_sh[k] - s.load[k]) / j;
                worst_rot = worst_rot.max((s.om[k] - expect).abs());
                n_rot += 1;
            }
            let (w0, w1) = (s.v_y[k - 1] / sc, s.v_y[k] / sc);
            let expect = w0 + DT * (s.t_vert[k] - sc * (VERT_MASS * GRAVITY - s.f_ax[k])) / jv;
            worst_v = worst_v.max((w1 - expect).abs());
        }
        eprintln!("inertia_scale {scale}: {n_rot} steps, worst {worst_rot:.2e} rad/s, screw {worst_v:.2e} rad/s");
        assert!(n_rot > 10_000, "the head turns for over 0.5 s");
        assert!(worst_rot < 1e-12, "spindle momentum off by {worst_rot}");
        assert!(worst_v < 1e-9, "screw momentum off by {worst_v}");
        // The force did load the screw (it is not zero throughout).
        assert!(s.f_ax.iter().cloned().fold(0.0, f64::max) > 10.0);
    }
}

/// Spin-up at the current limit: after rotation start the speed PI saturates at I_lim
/// (its proportional part alone asks 1.5 A per rad/s of error), i_q follows within
/// exp(-20) after 20 current-loop time constants, and the head accelerates at exactly
/// a = (kt_scale K_t I_lim - T_nl) / (J inertia_scale): semi-implicit Euler is exact for
/// a constant torque. So a changes by 1/inertia_scale, and the torque-constant scale
/// multiplies the motor's part. Tolerance 1e-7 relative: the i_q lag residual I_lim
/// exp(-20) = 4e-9 relative, and rounding.
#[test]
fn spin_up_acceleration_is_kt_ilim_over_j() {
    const OMEGA_SPIN: f64 = 200.0;
    let mut a_nominal = f64::NAN;
    for (inertia_scale, kt_scale) in [(1.0, 1.0), (0.5, 1.0), (2.5, 1.0), (1.0, 0.8), (2.0, 1.2)] {
        // A head speed of 200 rad/s: the spin-up at the limit lasts over 100 steps for
        // every inertia below.
        let s = steps(
            &[
                ("inertia_scale", inertia_scale),
                ("kt_scale", kt_scale),
                ("omega_head", OMEGA_SPIN),
            ],
            &LAB_POLY,
            &[],
        );
        let i0 = s.row_at(T_ROT_START + 20.0 * CURRENT_TAU);
        // Up to the last row still at the limit, well before the speed nears the target.
        let mut i1 = i0;
        while s.iq_ref[i1 + 1] == ROT_I_LIM && s.om[i1 + 1] < 0.8 * OMEGA_SPIN {
            i1 += 1;
        }
        assert!(i1 > i0 + 100, "at least 100 steps at the limit");
        assert!((s.iq[i0] - ROT_I_LIM).abs() < 1e-8 && s.iq[i1] <= ROT_I_LIM);
        let a = (s.om[i1] - s.om[i0]) / (s.t[i1] - s.t[i0]);
        let expect = (kt_scale * ROT_KT * ROT_I_LIM - ROT_T_NL) / (rot_inertia() * inertia_scale);
        eprintln!(
            "inertia x{inertia_scale} K_t x{kt_scale}: a = {a:.3} rad/s^2 vs {expect:.3} ({} steps)",
            i1 - i0
        );
        assert!(rel(a, expect) < 1e-7, "a {a} vs {expect}");
        if inertia_scale == 1.0 && kt_scale == 1.0 {
            a_nominal = a;
        } else if kt_scale == 1.0 {
            assert!(
                rel(a * inertia_scale, a_nominal) < 1e-7,
                "a scales by 1/inertia_scale"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------
// torque_constant_scale
// ---------------------------------------------------------------------------------------

/// A real K_t of kt_scale times the nominal one: the shaft torque is kt_scale times the
/// drive's estimate K_t,nom i_q on every row (the drive does not know), and the stall at
/// the current limit is at kt_scale K_t I_lim - T_nl of cap torque. The stall setup of
/// `physics.rs`: a linear characteristic f = c0 + c1 theta (the stall angle is then
/// analytic), T_slow above the stall so the reference never drops and T_nl stays on, a
/// 2 rad/s reference so the head overshoots the equilibrium by only omega sqrt(J c1) =
/// 0.01 Nm (the 2 % tolerance). The held load is the motor torque at the limit, exactly
/// kt_scale K_t I_lim in the averaged fidelity (1e-9, rounding of the 1 ms means).
#[test]
fn torque_constant_scale_stall() {
    let (c0, c1) = (0.2, 1.0);
    for kt_scale in [0.8, 1.0, 1.15] {
        let over = [
            ("T_slow", 3.0),
            ("omega_head", 2.0),
            ("omega_closure", 0.5),
            ("t_end", 4.0),
            ("poly_theta_max", 100.0),
            ("kt_scale", kt_scale),
        ];
        let mut inp = inputs(params(&over));
        inp.poly = vec![c0, c1];
        let out = simulate(&inp, Fidelity::Averaged).unwrap();
        let s = &out.summary;
        assert_eq!(s.stalled, 1.0);
        assert!(s.t_slowing_s.is_nan(), "the reference must never drop");
        let stall = c0 + c1 * s.final_wrap_angle_rad;
        let expect = kt_scale * ROT_KT * ROT_I_LIM - ROT_T_NL;
        eprintln!(
            "K_t x{kt_scale}: stall {stall:.4} Nm vs {expect:.4}, held {:.6}",
            s.closure_torque_nm
        );
        assert!(
            stall >= expect * (1.0 - 1e-6) && stall < expect * 1.02,
            "stall {stall} vs {expect}"
        );
        assert!(rel(s.closure_torque_nm, kt_scale * ROT_KT * ROT_I_LIM) < 1e-9);
        let est = col(&out, "rot_torque_Nm");
        let sh = col(&out, "rot_shaft_torque_Nm");
        let iq = col(&out, "iq_rot_A");
        for i in 0..out.n_rows {
            assert!(
                (est[i] - ROT_KT * iq[i]).abs() < 1e-12,
                "the estimate is nominal"
            );
            assert!(
                (sh[i] - kt_scale * est[i]).abs() < 1e-12,
                "the shaft torque is scaled"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------
// viscous_friction, coulomb_friction (Stribeck)
// ---------------------------------------------------------------------------------------

/// Viscous friction b omega, from rotation start: the law on every step, and at steady
/// speed before contact the drive torque rises by b omega. Tolerance [`steady_budget`]:
/// at steady speed the drive torque is the resistant torque plus J domega/dt (measured),
/// and the speed varies a little over the window (measured); the budget must stay below
/// 1e-3 of b omega = 0.063 Nm. The speed droops below the reference by the proportional
/// droop dT / (K_t k_p), k_p the proportional gain per mechanical rad/s: 10 % tolerance
/// (the integral adds K_is P t / K_ps P of it, 0.03 over the window).
#[test]
fn viscous_adds_b_omega() {
    let b = 2.0e-3;
    let base = steps(&[], &LAB_POLY, &[]);
    let s = steps(&[("viscous_b", b)], &LAB_POLY, &[]);
    let law = |s: &Steps, k: usize| {
        if s.t[k] >= T_ROT_START {
            b * s.om[k - 1]
        } else {
            0.0
        }
    };
    let (n, big) = check_load_law(&s, 1.0, 0.0, &LAB_POLY, LAB_THETA_MAX, &law);
    assert!(n > 10_000 && big > 0.06);
    let (st0, st1) = (steady_torque(&base), steady_torque(&s));
    let tol = steady_budget(&st0, &st1, b);
    let d_t = st1.t - st0.t;
    eprintln!(
        "viscous: dT {d_t:.7} Nm vs b omega {:.7} Nm, budget {tol:.2e}",
        b * st1.om
    );
    assert!((d_t - b * st1.om).abs() < tol, "dT {d_t}");
    assert!(tol < 1e-3 * b * st1.om, "the budget is small: {tol}");
    assert!(st1.om > 0.99 * OMEGA_HEAD);
    let droop = (st0.om - st1.om) * ROT_KT * gains().0 * ROT_P;
    eprintln!("droop: {droop:.5} Nm of proportional action for dT {d_t:.5} Nm");
    assert!(rel(droop, d_t) < 0.1, "droop {droop}");
    let tol0 = 1.1 * st0.j_drift + 1e-12;
    assert!(
        (st0.t - ROT_T_NL).abs() < tol0,
        "the base run carries T_nl alone: {}",
        st0.t
    );
}

/// Coulomb friction T_c with its Stribeck part T_S exp(-omega / omega_S), from rotation
/// start: the law on every step; at steady 300 rpm before contact the drive torque rises
/// by T_c + T_S exp(-omega / omega_S) at the steady speed (tolerance [`steady_budget`]
/// as for the viscous test, with the Stribeck slope bounded by T_S / omega_S).
#[test]
fn coulomb_stribeck_law_and_steady_torque() {
    let (t_c, t_s, om_s) = (0.05, 0.04, 20.0);
    let base = steps(&[], &LAB_POLY, &[]);
    let st0 = steady_torque(&base);
    for (tc, ts) in [(t_c, 0.0), (t_c, t_s), (0.0, t_s)] {
        let s = steps(
            &[
                ("coulomb_T", tc),
                ("stribeck_T", ts),
                ("stribeck_omega", om_s),
            ],
            &LAB_POLY,
            &[],
        );
        let law = |s: &Steps, k: usize| {
            if s.t[k] >= T_ROT_START {
                tc + ts * (-s.om[k - 1] / om_s).exp()
            } else {
                0.0
            }
        };
        check_load_law(&s, 1.0, 0.0, &LAB_POLY, LAB_THETA_MAX, &law);
        let st1 = steady_torque(&s);
        let expect = tc + ts * (-st1.om / om_s).exp();
        let slope = ts / om_s;
        let tol = steady_budget(&st0, &st1, slope);
        let d_t = st1.t - st0.t;
        eprintln!("coulomb {tc} stribeck {ts}: dT {d_t:.7} vs {expect:.7}, budget {tol:.2e}");
        assert!((d_t - expect).abs() < tol, "dT {d_t} vs {expect}");
        assert!(tol < 1e-3 * expect, "the budget is small: {tol}");
    }
}

/// Breakaway: at rest the Stribeck friction is T_c + T_S, and the head is held (speed
/// exactly 0, load = the motor torque) until the shaft torque exceeds T_nl + T_c + T_S;
/// the first step it moves, it exceeds it. A ramped speed reference (10 rad/s^2) makes the
/// torque rise over many steps. Exact: the hold test is omega_k < 0 of the update.
#[test]
fn stribeck_breakaway_at_rest() {
    for (tc, ts) in [(0.05, 0.0), (0.05, 0.08), (0.0, 0.12)] {
        let s = steps(
            &[
                ("coulomb_T", tc),
                ("stribeck_T", ts),
                ("rot_ref_ramp", 10.0),
            ],
            &LAB_POLY,
            &[],
        );
        let breakaway = ROT_T_NL + tc + ts;
        let k_rot = s.row_at(T_ROT_START);
        let k_move = (k_rot..s.n()).find(|&k| s.om[k] > 0.0).unwrap();
        eprintln!(
            "breakaway {breakaway:.3} Nm after {} steps, torque {:.5} -> {:.5}",
            k_move - k_rot,
            s.t_sh[k_move - 1],
            s.t_sh[k_move]
        );
        assert!(k_move > k_rot + 10, "held for several steps");
        for k in k_rot..k_move {
            assert!(
                s.t_sh[k] <= breakaway,
                "step {k}: {} held above breakaway",
                s.t_sh[k]
            );
            assert_eq!(
                s.load[k],
                s.t_sh[k].max(0.0),
                "a hold applies the motor torque"
            );
        }
        assert!(s.t_sh[k_move] > breakaway);
    }
}

/// The data-driven sign feature is 0 at rest (sign of a speed of 0): a head at rest at
/// contact breaks away at T_nl alone, not at T_nl + c. Rotation starts after contact
/// (t_rot_start 0.6 s, contact at 0.557 s) so the term is on while the head is at rest
/// (the wrap angle, and with it f and every other term but the compression, is 0; only
/// the sign coefficient is set). Exact, as the breakaway above.
#[test]
fn data_driven_sign_is_zero_at_rest() {
    let c = 0.05;
    let mut dd = [0.0; 10];
    dd[1] = c;
    let t_rot = 0.6;
    let s = steps(
        &[("t_rot_start", t_rot), ("rot_ref_ramp", 10.0)],
        &LAB_POLY,
        &dd,
    );
    assert!(s.out.summary.t_contact_s < t_rot);
    let k_rot = s.row_at(t_rot);
    let k_move = (k_rot..s.n()).find(|&k| s.om[k] > 0.0).unwrap();
    eprintln!(
        "dd sign at rest: moves after {} steps at {:.5} Nm",
        k_move - k_rot,
        s.t_sh[k_move]
    );
    assert!(k_move > k_rot + 10, "held for several steps");
    assert!(s.t_sh[k_move - 1] <= ROT_T_NL && s.t_sh[k_move] > ROT_T_NL);
    assert!(s.t_sh[k_move] < ROT_T_NL + 0.1 * c, "no sign term at rest");
    // Once it turns, the term is on: the law, with sign 1.
    let law = |s: &Steps, k: usize| {
        if s.t[k] >= s.out.summary.t_contact_s && s.om[k - 1] > 0.0 {
            c
        } else {
            0.0
        }
    };
    check_load_law(&s, 1.0, 0.0, &LAB_POLY, LAB_THETA_MAX, &law);
}

// ---------------------------------------------------------------------------------------
// angle_periodic_torque
// ---------------------------------------------------------------------------------------

/// A sin(k theta_wrap + phi) after contact. Without a cap load (alpha = 0) and with the
/// slowing torque out of reach, the resistant torque after contact is T_nl + A sin(..)
/// (A < T_nl, so it never clamps): the law on every step, and the drive torque differs
/// from the run without it by A sin(k theta_wrap + phi) at the same wrap angle.
/// Tolerance: the difference is the periodic torque plus J domega/dt of the speed ripple
/// it causes. At k omega = 63 rad/s (10 Hz, far below the 700 Hz proportional speed
/// loop) the ripple is delta omega = A / (K_t k_p) with k_p the proportional gain in A
/// per mechanical rad/s (1.5), so |J domega/dt| = J k omega A / (K_t k_p) = 1.5 % of A;
/// the bound is twice that. (The two runs' wrap angles differ by delta omega / (k omega),
/// 3e-4 rad, 6e-4 of A.)
#[test]
fn periodic_torque_is_a_steady_sine_difference() {
    let (amp, k_h, phase) = (0.03, 2.0, 0.7);
    let over = [("alpha", 0.0), ("T_slow", 10.0)];
    let base = steps(&over, &LAB_POLY, &[]);
    let mut with = over.to_vec();
    with.extend([
        ("periodic_amp", amp),
        ("periodic_harmonic", k_h),
        ("periodic_phase", phase),
    ]);
    let s = steps(&with, &LAB_POLY, &[]);
    let t_contact = s.out.summary.t_contact_s;
    let law = |s: &Steps, k: usize| {
        if s.t[k] >= t_contact {
            amp * (k_h * s.wrap[k - 1] + phase).sin()
        } else {
            0.0
        }
    };
    let (_, big) = check_load_law(&s, 0.0, 0.0, &LAB_POLY, LAB_THETA_MAX, &law);
    assert!(big > 0.99 * amp, "the sine reached its amplitude");
    // Steady difference, from 50 ms after contact (the ripple settled) to the end.
    let i0 = s.row_at(t_contact + 0.05);
    let mut worst = 0.0f64;
    for i in i0..s.n() {
        let d = s.t_sh[i] - base.t_sh[i];
        worst = worst.max((d - amp * (k_h * s.wrap[i - 1] + phase).sin()).abs());
    }
    let k_p = gains().0 * ROT_P;
    let bound = 2.0 * rot_inertia() * k_h * OMEGA_HEAD * amp / (ROT_KT * k_p);
    eprintln!(
        "periodic: worst |dT - A sin| = {worst:.2e} Nm over {} rows, bound {bound:.2e} Nm",
        s.n() - i0
    );
    assert!(worst < bound, "worst {worst}");
}

// ---------------------------------------------------------------------------------------
// axial_load / top_load_friction, the engagement angle
// ---------------------------------------------------------------------------------------

/// F = F0 + k (z_cap - y)+ from contact, with z_cap the thread-driven cap height, on every
/// step (F = 0 before contact); mu_r F on the spindle once the thread is engaged (wrap >=
/// theta_eng); the cap load alpha f(wrap - theta_eng). Then on the screw: the head held
/// at the cam's bottom, the vertical drive holds m g - F, T_v = s (m g - F) (tolerance
/// 1e-6 Nm against s m g = 0.12 Nm: the vertical speed PI's integral time 12 T_wi =
/// 1.2 ms has settled to machine precision a second after the cam's bottom, and J_v
/// domega_v/dt is measured below 1e-9 Nm there).
#[test]
fn top_load_force_on_screw_and_friction_on_spindle() {
    // All four on, then the stiffness alone and the preload alone (each must act by
    // itself: a switch that looked only at the others would drop it).
    for (f0, k_ax, mu_r, theta_eng) in [
        (10.0, 2000.0, 0.004, 0.8),
        (0.0, 2000.0, 0.0, 0.0),
        (10.0, 0.0, 0.0, 0.0),
    ] {
        top_load_case(f0, k_ax, mu_r, theta_eng);
    }
}

/// One case of [`top_load_force_on_screw_and_friction_on_spindle`]: F0 [N], k [N/m],
/// mu_r [m], theta_eng [rad].
fn top_load_case(f0: f64, k_ax: f64, mu_r: f64, theta_eng: f64) {
    let s = steps(
        &[
            ("top_load_preload", f0),
            ("top_load_k", k_ax),
            ("top_load_mu_r", mu_r),
            ("theta_eng", theta_eng),
        ],
        &LAB_POLY,
        &[],
    );
    let t_contact = s.out.summary.t_contact_s;
    let (mut n_contact, mut n_engaged, mut worst) = (0, 0, 0.0f64);
    for k in 1..s.n() {
        let expect = if s.t[k] >= t_contact {
            n_contact += 1;
            f0 + k_ax * (cap_height(s.wrap[k - 1], theta_eng) - s.y[k - 1]).max(0.0)
        } else {
            0.0
        };
        worst = worst.max((s.f_ax[k] - expect).abs());
    }
    assert!(worst < 1e-10, "axial force off the law by {worst} N");
    let force = |s: &Steps, k: usize| {
        if s.t[k] >= t_contact && s.wrap[k - 1] >= theta_eng {
            mu_r * s.f_ax[k]
        } else {
            0.0
        }
    };
    check_load_law(&s, 1.0, theta_eng, &LAB_POLY, LAB_THETA_MAX, &force);
    for k in 1..s.n() {
        if s.t[k] >= t_contact && s.wrap[k - 1] >= theta_eng {
            n_engaged += 1;
        }
    }
    assert!(n_contact > 1000 && n_engaged > 1000);
    assert_eq!(
        n_engaged < n_contact,
        theta_eng > 0.0,
        "engaged after theta_eng only"
    );
    // Static at the end: the head is held at the bottom, the cap pushes it up with F.
    let sc = screw();
    let i0 = s.row_at(1.8);
    let i1 = s.n();
    let f_end = mean(&s.f_ax, i0, i1);
    assert!(
        f_end >= f0 + k_ax * 2.0e-3 && f_end > 0.0,
        "the head compresses the spring at the bottom"
    );
    let tv = mean(&s.t_vert, i0, i1);
    let expect = sc * (VERT_MASS * GRAVITY - f_end);
    eprintln!("screw: T_v {tv:.6} Nm vs s (m g - F) {expect:.6} Nm, F {f_end:.3} N");
    assert!((tv - expect).abs() < 1e-6, "T_v {tv} vs {expect}");
}

/// compression_friction: with the axial load (F0 = 10 N, k = 2000 N/m) and mu_c = 4 mm,
/// the resistant torque obeys the law with mu_c k (z_cap - y)+ added while engaged, the
/// compression that of the axial force's law F0 + k (z_cap - y)+, which the force channel
/// follows; and the preload alone (k = 0) gives no friction.
#[test]
fn compression_friction_is_mu_c_times_the_force_beyond_the_preload() {
    let (f0, k_ax, mu_c, theta_eng) = (10.0, 2000.0, 0.004, 0.8);
    let over = |k: f64, mu: f64| {
        vec![
            ("top_load_preload", f0),
            ("top_load_k", k),
            ("top_load_mu_c", mu),
            ("theta_eng", theta_eng),
        ]
    };
    let s = steps(&over(k_ax, mu_c), &LAB_POLY, &[]);
    let t_contact = s.out.summary.t_contact_s;
    let friction = |s: &Steps, k: usize| {
        if s.t[k] >= t_contact && s.wrap[k - 1] >= theta_eng {
            let x = (cap_height(s.wrap[k - 1], theta_eng) - s.y[k - 1]).max(0.0);
            mu_c * (k_ax * x)
        } else {
            0.0
        }
    };
    let (checked, big) = check_load_law(&s, 1.0, theta_eng, &LAB_POLY, LAB_THETA_MAX, &friction);
    assert!(
        checked > 1000 && big > 1e-3,
        "the friction acts ({big} Nm at most)"
    );
    // the force is the axial load's law, F0 + k (z_cap - y)+ from contact
    let mut worst = 0.0f64;
    for k in 1..s.n() {
        let expect = if s.t[k] >= t_contact {
            f0 + k_ax * (cap_height(s.wrap[k - 1], theta_eng) - s.y[k - 1]).max(0.0)
        } else {
            0.0
        };
        worst = worst.max((s.f_ax[k] - expect).abs());
    }
    assert!(worst < 1e-10, "axial force off the law by {worst} N");
    // the preload alone: no compression force, no friction
    let pre = steps(&over(0.0, mu_c), &LAB_POLY, &[]);
    let (_, big0) = check_load_law(&pre, 1.0, theta_eng, &LAB_POLY, LAB_THETA_MAX, &|_, _| 0.0);
    assert_eq!(big0, 0.0);
}

/// thread_speed_weakening: with s = 0.4 and omega_w = 5 rad/s, the resistant torque
/// obeys the law with -s (1 - exp(-omega / omega_w)) alpha f(wrap - theta_eng) added while
/// the thread is engaged: it only takes torque away, by up to s of the cap's torque at
/// the run-down speed, and at rest (omega = 0) it is zero.
#[test]
fn thread_weakening_takes_s_of_the_cap_torque_at_speed() {
    let (ws, w_w, theta_eng, alpha) = (0.4, 5.0, 0.8, 1.0);
    let s = steps(
        &[
            ("thread_weak_s", ws),
            ("thread_weak_omega", w_w),
            ("theta_eng", theta_eng),
        ],
        &LAB_POLY,
        &[],
    );
    let weak = |s: &Steps, k: usize| {
        if engaged(s, k, theta_eng) {
            let f = charac(&LAB_POLY, LAB_THETA_MAX, s.wrap[k - 1] - theta_eng);
            ws * (-s.om[k - 1] / w_w).exp_m1() * (alpha * f)
        } else {
            0.0
        }
    };
    let (checked, big) = check_load_law(&s, alpha, theta_eng, &LAB_POLY, LAB_THETA_MAX, &weak);
    assert!(
        checked > 1000 && big > 1e-2,
        "the weakening acts ({big} Nm at most)"
    );
    // it takes torque away and never more than s of the cap's torque
    let mut ratio = 0.0f64;
    for k in 1..s.n() {
        let x = weak(&s, k);
        assert!(x <= 0.0);
        if engaged(&s, k, theta_eng) {
            let f = alpha * charac(&LAB_POLY, LAB_THETA_MAX, s.wrap[k - 1] - theta_eng);
            if f > 1e-3 {
                ratio = ratio.max(-x / f);
            }
        }
    }
    // the head runs down at several omega_w: the cap's torque is down by nearly s there
    assert!(
        ratio > 0.9 * ws && ratio < ws,
        "largest fraction taken {ratio}"
    );
}

// ---------------------------------------------------------------------------------------
// engaged_viscous_friction, engaged_friction, engagement_periodic_torque
// ---------------------------------------------------------------------------------------

/// Engagement angle of the engaged-only tests [rad]: the thread engages about 95 ms
/// after contact (0.557 s) at 300 rpm.
const ENG: f64 = 3.0;

/// Whether step k is engaged: in contact and the wrap angle it reads >= theta_eng.
fn engaged(s: &Steps, k: usize, theta_eng: f64) -> bool {
    s.t[k] >= s.out.summary.t_contact_s && s.wrap[k - 1] >= theta_eng
}

/// The first row whose step is engaged.
fn first_engaged(s: &Steps, theta_eng: f64) -> usize {
    (1..s.n())
        .find(|&k| engaged(s, k, theta_eng))
        .expect("the thread engages")
}

/// T_e + b_e omega while the thread is engaged, nothing before: the law on every step
/// with the cap load on (alpha 1, theta_eng 0.8 rad); then without a cap load (alpha 0)
/// and with the slowing torque out of reach the head turns at a steady 300 rpm through
/// the engagement: before it the drive torque is the base run's, bit for bit (the term
/// is not evaluated), after it the drive torque rises by T_e + b_e omega at the steady
/// speed (tolerance [`steady_budget`] over engagement + 50 ms to the end, as for the
/// viscous test before contact).
fn engaged_friction_case(t_e: f64, b_e: f64) {
    let over = [("engaged_coulomb_T", t_e), ("engaged_viscous_b", b_e)];
    let mut with = over.to_vec();
    with.push(("theta_eng", 0.8));
    let s = steps(&with, &LAB_POLY, &[]);
    let law = |s: &Steps, k: usize| {
        if engaged(s, k, 0.8) {
            t_e + b_e * s.om[k - 1]
        } else {
            0.0
        }
    };
    let (n, big) = check_load_law(&s, 1.0, 0.8, &LAB_POLY, LAB_THETA_MAX, &law);
    assert!(n > 10_000 && big >= 0.99 * (t_e + b_e * OMEGA_HEAD));

    let free = [("alpha", 0.0), ("T_slow", 10.0), ("theta_eng", ENG)];
    let base = steps(&free, &LAB_POLY, &[]);
    let mut with = free.to_vec();
    with.extend(over);
    let s = steps(&with, &LAB_POLY, &[]);
    let k_eng = first_engaged(&s, ENG);
    assert!(
        k_eng > s.row_at(s.out.summary.t_contact_s) + 1000,
        "engaged well after contact"
    );
    assert_eq!(
        &s.t_sh[..k_eng],
        &base.t_sh[..k_eng],
        "nothing before the engagement"
    );
    assert_eq!(&s.load[..k_eng], &base.load[..k_eng]);
    assert!(
        s.load[k_eng] > base.load[k_eng] + 0.99 * t_e,
        "on from the engaged step"
    );
    let (i0, i1) = (s.row_at(s.t[k_eng] + 0.05), s.n());
    let (st0, st1) = (steady_over(&base, i0, i1), steady_over(&s, i0, i1));
    let expect = t_e + b_e * st1.om;
    let tol = steady_budget(&st0, &st1, b_e);
    let d_t = st1.t - st0.t;
    eprintln!("engaged T_e {t_e} b_e {b_e}: dT {d_t:.7} vs {expect:.7} Nm, budget {tol:.2e}");
    assert!((d_t - expect).abs() < tol, "dT {d_t} vs {expect}");
    assert!(tol < 1e-3 * expect, "the budget is small: {tol}");
    assert!(st1.om > 0.99 * OMEGA_HEAD);
}

#[test]
fn engaged_viscous_adds_b_e_omega_after_engagement() {
    engaged_friction_case(0.0, 2.0e-3);
}

#[test]
fn engaged_friction_adds_t_e_after_engagement() {
    engaged_friction_case(0.05, 0.0);
    // both at once, each acting by itself
    engaged_friction_case(0.03, 1.0e-3);
}

/// The load torque of one run without a cap load (alpha 0, slowing out of reach) as a
/// function of u = wrap - theta_eng, over the engaged steps: (u, load - T_nl) [rad, Nm].
fn load_vs_u(over: &[(&'static str, f64)], theta_eng: f64) -> Vec<(f64, f64)> {
    let mut all = vec![("alpha", 0.0), ("T_slow", 10.0), ("theta_eng", theta_eng)];
    all.extend_from_slice(over);
    let s = steps(&all, &LAB_POLY, &[]);
    (1..s.n())
        .filter(|&k| engaged(&s, k, theta_eng) && s.om[k] > 0.0)
        .map(|k| (s.wrap[k - 1] - theta_eng, s.load[k] - ROT_T_NL))
        .collect()
}

/// Largest |a(u) - b(u)| over a's points in [u0, u1], b linearly interpolated [Nm].
fn worst_vs_u(a: &[(f64, f64)], b: &[(f64, f64)], u0: f64, u1: f64) -> f64 {
    let mut worst = 0.0f64;
    let mut j = 0;
    for &(u, y) in a.iter().filter(|(u, _)| (u0..=u1).contains(u)) {
        while j + 2 < b.len() && b[j + 1].0 < u {
            j += 1;
        }
        let (ua, ya) = b[j];
        let (ub, yb) = b[j + 1];
        let w = ((u - ua) / (ub - ua)).clamp(0.0, 1.0);
        worst = worst.max((y - (ya + w * (yb - ya))).abs());
    }
    worst
}

/// m + A sin(k (wrap - theta_eng) + phi) while the thread is engaged: the law on every
/// step (cap load on, theta_eng 0.8 rad); the mean part m is its mean over whole periods
/// of the engaged wrap angle (1e-3 of A: the trapezoids' error; measured 1e-6 Nm, 3e-5 A);
/// and its phase is locked to the engagement: two runs with theta_eng 1.0 and 2.5 rad
/// give the same load torque as a function of u = wrap - theta_eng, over u in [0, 30] rad
/// (1e-4 of A: linear interpolation between steps of omega dt = 1.6e-3 rad is off by
/// A (k du)^2 / 8 = 3e-6 A; measured 2e-6 A). The same two runs with the contact-locked
/// `angle_periodic_torque` differ by more than A/2 there: the check can fail.
#[test]
fn engagement_periodic_torque_locked_to_the_engagement() {
    let (amp, k_h, phase, m) = (0.03, 3.0, 0.7, 0.02);
    let over = [
        ("eng_periodic_amp", amp),
        ("eng_periodic_harmonic", k_h),
        ("eng_periodic_phase", phase),
        ("eng_periodic_mean", m),
    ];
    let mut with = over.to_vec();
    with.push(("theta_eng", 0.8));
    let s = steps(&with, &LAB_POLY, &[]);
    let law = |s: &Steps, k: usize| {
        if engaged(s, k, 0.8) {
            m + amp * (k_h * (s.wrap[k - 1] - 0.8) + phase).sin()
        } else {
            0.0
        }
    };
    let (n, big) = check_load_law(&s, 1.0, 0.8, &LAB_POLY, LAB_THETA_MAX, &law);
    assert!(n > 10_000 && big > 0.99 * (m + amp));
    // the mean part alone acts too (amplitude 0)
    let s0 = steps(
        &[("eng_periodic_mean", m), ("theta_eng", 0.8)],
        &LAB_POLY,
        &[],
    );
    let law0 = |s: &Steps, k: usize| if engaged(s, k, 0.8) { m } else { 0.0 };
    check_load_law(&s0, 1.0, 0.8, &LAB_POLY, LAB_THETA_MAX, &law0);

    let a = load_vs_u(&over, 1.0);
    let b = load_vs_u(&over, 2.5);
    // whole periods of the sine in u (the run ends some 40 rad after the engagement)
    let period = std::f64::consts::TAU / k_h;
    let u_end = (a[a.len() - 1].0 / period).floor() * period;
    assert!(u_end > 30.0);
    // the mean over the angle (trapezoids in u; the steps themselves crowd where the head
    // is slower, at the sine's crests)
    let inside: Vec<(f64, f64)> = a.iter().copied().filter(|(u, _)| *u < u_end).collect();
    let area: f64 = inside
        .windows(2)
        .map(|w| 0.5 * (w[0].1 + w[1].1) * (w[1].0 - w[0].0))
        .sum();
    let mean_part = area / (inside[inside.len() - 1].0 - inside[0].0);
    eprintln!("engagement periodic: mean {mean_part:.6} Nm vs m {m}");
    assert!((mean_part - m).abs() < 1e-3 * amp, "mean {mean_part}");
    let worst = worst_vs_u(&a, &b, 0.0, 30.0);
    eprintln!("engagement periodic: worst |T_a(u) - T_b(u)| = {worst:.2e} Nm");
    assert!(worst < 1e-4 * amp, "not locked to the engagement: {worst}");
    let contact_locked = [
        ("periodic_amp", amp),
        ("periodic_harmonic", k_h),
        ("periodic_phase", phase),
    ];
    let ca = load_vs_u(&contact_locked, 1.0);
    let cb = load_vs_u(&contact_locked, 2.5);
    let worst_c = worst_vs_u(&ca, &cb, 0.0, 30.0);
    eprintln!("contact-locked periodic: worst |T_a(u) - T_b(u)| = {worst_c:.3} Nm");
    assert!(
        worst_c > 0.5 * amp,
        "the contact-locked sine moves with theta_eng"
    );
}

// ---------------------------------------------------------------------------------------
// data_driven_term
// ---------------------------------------------------------------------------------------

/// sum_k c_k phi_k after contact, over the ten named features: the law on every step with
/// all ten coefficients on; then two identities that hold whatever the code: a
/// coefficient on f_theta is an increment of alpha, and one on theta_wrap is an increment
/// of the slope of a linear characteristic (theta_eng = 0: f(theta) = c0 + c1 theta on
/// the whole wrap). The identities compare whole runs: the same sums in another order
/// move the final angle by rounding only (1e-9 rad), the trigger and stop events not at
/// all.
#[test]
fn data_driven_term_law_and_identities() {
    let dd = [
        0.002, 0.01, 1e-5, 0.1, 0.005, 0.01, -0.01, 0.008, 0.004, 3.0,
    ];
    let s = steps(&[], &LAB_POLY, &dd);
    let t_contact = s.out.summary.t_contact_s;
    let law = |s: &Steps, k: usize| {
        if s.t[k] < t_contact {
            return 0.0;
        }
        let (om, th) = (s.om[k - 1], s.wrap[k - 1]);
        let phi = [
            om,
            if om > 0.0 { 1.0 } else { 0.0 },
            om * om,
            charac(&LAB_POLY, LAB_THETA_MAX, th),
            th,
            th.sin(),
            th.cos(),
            (2.0 * th).sin(),
            (2.0 * th).cos(),
            (cap_height(th, 0.0) - s.y[k - 1]).max(0.0),
        ];
        phi.iter().zip(dd).map(|(p, c)| p * c).sum()
    };
    let (n, big) = check_load_law(&s, 1.0, 0.0, &LAB_POLY, LAB_THETA_MAX, &law);
    assert!(n > 10_000 && big > 0.05);

    let summary = |over: &[(&'static str, f64)], poly: &[f64], dd: &[f64]| {
        let mut inp: RunInputs = inputs(params(over));
        inp.poly = poly.to_vec();
        inp.dd_coeffs = dd.to_vec();
        simulate(&inp, Fidelity::Averaged).unwrap().summary
    };
    let same = |a: &capper_core::model::Summary, b: &capper_core::model::Summary, what: &str| {
        eprintln!(
            "{what}: final {:.6} / {:.6} rad, t_slowing {} / {}",
            a.final_wrap_angle_rad, b.final_wrap_angle_rad, a.t_slowing_s, b.t_slowing_s
        );
        assert!(
            (a.final_wrap_angle_rad - b.final_wrap_angle_rad).abs() < 1e-9,
            "{what}"
        );
        assert_eq!(a.t_slowing_s, b.t_slowing_s, "{what}");
        assert!(
            (a.closure_torque_nm - b.closure_torque_nm).abs() < 1e-9,
            "{what}"
        );
    };
    let mut c = [0.0; 10];
    c[3] = 0.3;
    same(
        &summary(&[("alpha", 0.9)], &LAB_POLY, &c),
        &summary(&[("alpha", 1.2)], &LAB_POLY, &[]),
        "f_theta coefficient = alpha increment",
    );
    let mut c = [0.0; 10];
    c[4] = 0.05;
    let lin = [0.02, 0.2];
    same(
        &summary(&[("poly_theta_max", 100.0)], &lin, &c),
        &summary(&[("poly_theta_max", 100.0)], &[0.02, 0.25], &[]),
        "theta_wrap coefficient = slope increment",
    );
}

// ---------------------------------------------------------------------------------------
// slowing_latency
// ---------------------------------------------------------------------------------------

/// A pure delay between trigger and speed change: the trigger time is the same bit for
/// bit (nothing before it changes), and t_slowing is the first step at or after the
/// trigger plus the delay: 0 <= t_slowing - t_trigger - delay < dt. The speed reference
/// is the head speed up to the step before t_slowing and the closure speed from it (the
/// seed's steps).
#[test]
fn slowing_delay_moves_t_slowing_by_the_delay() {
    let base = steps(&[], &LAB_POLY, &[]);
    let t_trig = base.out.summary.t_trigger_s;
    assert_eq!(
        base.out.summary.t_slowing_s, t_trig,
        "no delay: slowing at the trigger"
    );
    for delay in [7.3e-3, 20.0e-3, 0.1] {
        let s = steps(&[("slowing_delay", delay)], &LAB_POLY, &[]);
        let sm = &s.out.summary;
        assert_eq!(sm.t_trigger_s.to_bits(), t_trig.to_bits());
        let lag = sm.t_slowing_s - t_trig - delay;
        eprintln!("delay {delay}: t_slowing - t_trigger - delay = {lag:.3e} s");
        assert!((-1e-12..s.dt).contains(&lag), "lag {lag}");
        let k_slow = s.row_at(sm.t_slowing_s);
        assert_eq!(s.t[k_slow], sm.t_slowing_s);
        let k_rot = s.row_at(T_ROT_START);
        assert!(s.om_ref[k_rot..k_slow].iter().all(|&w| w == OMEGA_HEAD));
        assert_eq!(s.om_ref[k_rot - 1], 0.0);
        // (The step down is om_ref + (target - om_ref): the closure speed to an ulp.)
        assert!(s.om_ref[k_slow - 1] == OMEGA_HEAD);
        assert!(s.om_ref[k_slow..]
            .iter()
            .all(|&w| (w - OMEGA_CLOSURE).abs() < 1e-12));
    }
}

// ---------------------------------------------------------------------------------------
// Other model terms with switches: the speed-sensor disturbance, the reference ramp, the
// drive switch-off
// ---------------------------------------------------------------------------------------

/// The measured speed is omega + A sin(2 pi f t + n theta + phi) on every row (exact to
/// rounding, 1e-12 rad/s), and the PI acts on it: the true speed, not the measured one,
/// then carries the disturbance with its sign turned.
#[test]
fn speed_sensor_disturbance_law() {
    let (a, f, n, ph) = (0.3, 37.0, 3.0, 0.4);
    let s = steps(
        &[
            ("speed_dist_amp", a),
            ("speed_dist_freq", f),
            ("speed_dist_per_rev", n),
            ("speed_dist_phase", ph),
        ],
        &LAB_POLY,
        &[],
    );
    let head_angle = col(&s.out, "head_angle_rad");
    let mut worst = 0.0f64;
    for (i, th) in head_angle.iter().enumerate() {
        let d = a * (std::f64::consts::TAU * f * s.t[i] + n * th + ph).sin();
        worst = worst.max((s.om_meas[i] - s.om[i] - d).abs());
    }
    assert!(worst < 1e-12, "measured speed off by {worst}");
    // Before contact at steady speed, the controller holds the *measured* speed at the
    // reference: the true speed's deviation is anti-correlated with the disturbance.
    let i0 = s.row_at(T_ROT_START + 0.2);
    let i1 = s.row_at(s.out.summary.t_contact_s - 0.005);
    let (mut num, mut den) = (0.0, 0.0);
    for i in i0..i1 {
        let d = s.om_meas[i] - s.om[i];
        num += (s.om[i] - OMEGA_HEAD) * d;
        den += d * d;
    }
    assert!(
        num / den < -0.5,
        "regression of the speed error on the disturbance {}",
        num / den
    );
}

/// A rate-limited reference: from rotation start the speed reference climbs by exactly
/// ramp dt per step up to the head speed, and later falls to the closure speed by at most
/// ramp dt per step.
#[test]
fn reference_ramp_limits_the_rate() {
    let ramp = 400.0;
    let s = steps(&[("rot_ref_ramp", ramp)], &LAB_POLY, &[]);
    let k_rot = s.row_at(T_ROT_START);
    assert_eq!(s.om_ref[k_rot - 1], 0.0);
    let mut k = k_rot;
    while OMEGA_HEAD - s.om_ref[k - 1] > ramp * DT {
        let step = s.om_ref[k] - s.om_ref[k - 1];
        assert!((step - ramp * DT).abs() < 1e-12, "step {k}: {step}");
        k += 1;
    }
    // The last, partial step reaches the head speed (to rounding), on time.
    assert!((s.om_ref[k] - OMEGA_HEAD).abs() < 1e-12);
    let climb = s.t[k] - s.t[k_rot - 1];
    assert!((climb - OMEGA_HEAD / ramp).abs() <= DT, "climb {climb}");
    for i in 1..s.n() {
        assert!((s.om_ref[i] - s.om_ref[i - 1]).abs() <= ramp * DT * (1.0 + 1e-12));
    }
    assert!((s.om_ref.last().unwrap() - OMEGA_CLOSURE).abs() < 1e-12);
}

/// The drive switch-off: once the head has been held stalled for `stall_release` after
/// slowing, the current reference and the speed reference are 0, and stay 0.
#[test]
fn stall_release_switches_the_drive_off() {
    let release = 0.05;
    let s = steps(&[("stall_release", release)], &LAB_POLY, &[]);
    let t_stop = s.out.summary.t_stop_s;
    assert!(t_stop.is_finite());
    let k_off = (1..s.n())
        .find(|&k| s.om_ref[k] == 0.0 && s.t[k] > T_ROT_START)
        .unwrap();
    assert!(s.t[k_off] > t_stop && s.t[k_off] > s.out.summary.t_slowing_s);
    // Held for exactly the delay before it: the speed is 0 from the hold's first step
    // k_h (the step after the last one that moved) to k_off, and k_off - k_h is
    // ceil(release / dt) steps.
    let k_h = (0..k_off).rev().find(|&k| s.om[k] > 0.0).unwrap() + 1;
    assert_eq!(k_off - k_h, (release / DT).ceil() as usize);
    assert!(s.iq_ref[k_off + 1..].iter().all(|&i| i == 0.0));
    assert!(s.om_ref[k_off..].iter().all(|&w| w == 0.0));
    // Without it, the drive keeps pushing at the limit to the end (the seed's reference).
    let base = steps(&[], &LAB_POLY, &[]);
    assert!(base.iq_ref.last().unwrap() > &(0.99 * ROT_I_LIM));
}
