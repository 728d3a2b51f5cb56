#![allow(clippy::type_complexity)] // test tables are clearer inline
//! Physics tests of the core, without Python.
//!
//! Every test builds `Params` / `RunInputs` directly from the lab data sheet
//! (`lab/machine.toml`, copied below as constants) and a synthetic cam of the lab's shape:
//! hold at 45 mm, descend, dwell at 6 mm, descend slowly through the contact height
//! (4.6 mm) to -2.6 mm, hold. Tolerances are stated next to each assertion with the
//! reason they are what they are.

use capper_core::batch::simulate_batch;
use capper_core::control::{design_speed_pi, SoDesign};
use capper_core::error::CoreError;
use capper_core::model::{simulate, Fidelity, RunInputs, SimOutput, OUTPUT_NAMES};
use capper_core::params::{Params, PARAM_NAMES};
use capper_core::pmsm::{DqStepper, PmsmParams};
use std::f64::consts::{PI, TAU};
use std::sync::OnceLock;

// ---------------------------------------------------------------------------------------
// Lab machine data (lab/machine.toml), SI.
// ---------------------------------------------------------------------------------------
const ROT_P: f64 = 5.0;
const ROT_R: f64 = 6.0;
const ROT_L: f64 = 0.03;
const ROT_LAMBDA: f64 = 0.12;
const ROT_J_MOTOR: f64 = 0.00011;
const ROT_J_HEAD: f64 = 2.0e-4;
const ROT_T_NL: f64 = 0.04;
const ROT_I_LIM: f64 = 2.1;
const ROT_KT: f64 = 0.9;
const VERT_P: f64 = 4.0;
const VERT_R: f64 = 4.5;
const VERT_L: f64 = 0.025;
const VERT_LAMBDA: f64 = 0.1;
const VERT_J_MOTOR: f64 = 0.00011;
const VERT_MASS: f64 = 7.6;
const VERT_LEAD: f64 = 0.010;
const VERT_I_LIM: f64 = 8.0;
const VERT_KT: f64 = 0.6;
const V_DC: f64 = 560.0;
const BAND: f64 = 0.1;
const Y_CONTACT: f64 = 4.6e-3;
const PITCH: f64 = 2.7e-3;
/// Current-loop bandwidth of the averaged model (config default, 1600 Hz).
const CURRENT_TAU: f64 = 1.0 / (2.0 * PI * 1600.0);
/// Recipe of the low series: cam 180 deg/s, gearing 10 (300 rpm), closure 60 rpm.
const CAM_SPEED: f64 = PI;
const OMEGA_HEAD: f64 = 300.0 * TAU / 60.0;
const OMEGA_CLOSURE: f64 = 60.0 * TAU / 60.0;
const T_ROT_START: f64 = 0.25;
/// f(theta) fitted to the lab's tester curves (ascending powers of theta [rad] -> Nm).
const LAB_POLY: [f64; 8] = [
    0.0,
    0.35300247139514945,
    -0.3783049057060727,
    0.19446454867934862,
    -0.053849731703079634,
    0.008402555154834934,
    -0.0006964617243453695,
    2.3741862254379407e-05,
];
const LAB_THETA_MAX: f64 = 9.943904330159443;

fn rot_inertia() -> f64 {
    ROT_J_MOTOR + ROT_J_HEAD
}

fn screw() -> f64 {
    VERT_LEAD / TAU
}

/// Speed-PI gains as the config layer designs them: symmetric optimum, the rotational
/// proportional gain raised x100 (seed), T_omega = 10 ms rotational, 0 vertical.
fn gains() -> (f64, f64, f64, f64) {
    let (kp_r, ki_r) = design_speed_pi(&SoDesign {
        k_t: 1.5 * ROT_P * ROT_LAMBDA,
        inertia: rot_inertia(),
        pole_pairs: ROT_P,
        k_i: 1.0,
        t_i: CURRENT_TAU,
        t_omega: 0.01,
    });
    let s = screw();
    let (kp_v, ki_v) = design_speed_pi(&SoDesign {
        k_t: 1.5 * VERT_P * VERT_LAMBDA,
        inertia: VERT_J_MOTOR + VERT_MASS * s * s,
        pole_pairs: VERT_P,
        k_i: 1.0,
        t_i: CURRENT_TAU,
        t_omega: 0.0,
    });
    (100.0 * kp_r, ki_r, kp_v, ki_v)
}

/// The full lab parameter set (switching step by default).
fn lab_pairs() -> Vec<(&'static str, f64)> {
    let (kp_r, ki_r, kp_v, ki_v) = gains();
    vec![
        ("rot_pole_pairs", ROT_P),
        ("rot_R", ROT_R),
        ("rot_Ld", ROT_L),
        ("rot_Lq", ROT_L),
        ("rot_lambda", ROT_LAMBDA),
        ("rot_J_motor", ROT_J_MOTOR),
        ("rot_J_head", ROT_J_HEAD),
        ("rot_T_noload", ROT_T_NL),
        ("rot_I_lim", ROT_I_LIM),
        ("rot_Kt_nominal", ROT_KT),
        ("vert_pole_pairs", VERT_P),
        ("vert_R", VERT_R),
        ("vert_Ld", VERT_L),
        ("vert_Lq", VERT_L),
        ("vert_lambda", VERT_LAMBDA),
        ("vert_J_motor", VERT_J_MOTOR),
        ("vert_mass", VERT_MASS),
        ("vert_lead", VERT_LEAD),
        ("vert_I_lim", VERT_I_LIM),
        ("vert_Kt_nominal", VERT_KT),
        ("gravity", 9.81),
        ("V_dc", V_DC),
        ("band", BAND),
        ("current_tau", CURRENT_TAU),
        ("rot_kp", kp_r),
        ("rot_ki", ki_r),
        ("vert_kp", kp_v),
        ("vert_ki", ki_v),
        ("vert_kpp", 1100.0),
        ("torque_filter", 1.0e-3),
        ("dt", 1.0e-6),
        ("t_end", 2.0),
        ("out_dt", 1.0e-3),
        ("cam_speed", CAM_SPEED),
        ("omega_head", OMEGA_HEAD),
        ("omega_closure", OMEGA_CLOSURE),
        ("T_slow", 0.6),
        ("t_rot_start", T_ROT_START),
        ("y_contact", Y_CONTACT),
        ("thread_pitch", PITCH),
        ("alpha", 1.0),
        ("poly_theta_max", LAB_THETA_MAX),
    ]
}

/// The lab pairs with some replaced or added.
fn pairs_with(over: &[(&'static str, f64)]) -> Vec<(&'static str, f64)> {
    let mut v = lab_pairs();
    for (n, x) in over {
        match v.iter_mut().find(|(m, _)| m == n) {
            Some(slot) => slot.1 = *x,
            None => v.push((n, *x)),
        }
    }
    v
}

fn params(over: &[(&'static str, f64)]) -> Params {
    Params::from_pairs(pairs_with(over)).expect("valid lab parameters")
}

/// Cosine blend from h0 to h1 as u goes 0 -> 1 (zero slope at both ends).
fn blend(h0: f64, h1: f64, u: f64) -> f64 {
    h0 + (h1 - h0) * 0.5 * (1.0 - (PI * u.clamp(0.0, 1.0)).cos())
}

/// Synthetic cam on a 0.5-degree grid (as the lab sheets): hold 45 mm to 0.40 rad,
/// descend to 6 mm by 1.10 rad, dwell to 1.30 rad, descend slowly to -2.6 mm by 3.00 rad
/// (crossing the contact height 4.6 mm at about 1.75 rad, t = 0.56 s), hold.
fn cam() -> (Vec<f64>, Vec<f64>) {
    let n = 721;
    let mut a = Vec::with_capacity(n);
    let mut h = Vec::with_capacity(n);
    for i in 0..n {
        let phi = i as f64 * TAU / (n - 1) as f64;
        let y = if phi < 0.40 {
            0.045
        } else if phi < 1.10 {
            blend(0.045, 0.006, (phi - 0.40) / 0.70)
        } else if phi < 1.30 {
            0.006
        } else {
            blend(0.006, -0.0026, (phi - 1.30) / 1.70)
        };
        a.push(phi);
        h.push(y);
    }
    (a, h)
}

const CAM_BOTTOM_T: f64 = 3.0 / CAM_SPEED;

fn inputs(p: Params) -> RunInputs {
    let (cam_angle, cam_height) = cam();
    RunInputs {
        params: p,
        cam_angle,
        cam_height,
        poly: LAB_POLY.to_vec(),
        dd_coeffs: vec![],
    }
}

fn run(over: &[(&'static str, f64)], fid: Fidelity) -> SimOutput {
    simulate(&inputs(params(over)), fid).expect("simulation runs")
}

fn col(out: &SimOutput, name: &str) -> Vec<f64> {
    out.col(name)
        .unwrap_or_else(|| panic!("no output channel {name}"))
}

/// The lab cycle in the switching fidelity (dt = 1 us), shared by several tests.
fn switching_cycle() -> &'static SimOutput {
    static OUT: OnceLock<SimOutput> = OnceLock::new();
    OUT.get_or_init(|| run(&[], Fidelity::Switching))
}

/// The lab cycle in the averaged fidelity (dt = 50 us).
fn averaged_cycle() -> &'static SimOutput {
    static OUT: OnceLock<SimOutput> = OnceLock::new();
    OUT.get_or_init(|| run(&[("dt", 5.0e-5)], Fidelity::Averaged))
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

// ---------------------------------------------------------------------------------------
// PMSM
// ---------------------------------------------------------------------------------------

fn rot_motor() -> PmsmParams {
    PmsmParams {
        pole_pairs: ROT_P,
        r: ROT_R,
        l_d: ROT_L,
        l_q: ROT_L,
        lambda: ROT_LAMBDA,
    }
}

/// At constant i_q (i_d = 0) the torque is 1.5 P lambda i_q, and the dq stepper held at
/// the steady-state voltages of eq. 3.13 keeps i_q constant at speed.
#[test]
fn pmsm_constant_iq_torque() {
    let m = rot_motor();
    for &iq in &[-2.1, -0.3, 0.0, 0.7, 2.1] {
        let expect = 1.5 * ROT_P * ROT_LAMBDA * iq;
        assert!((m.torque(iq, 0.0) - expect).abs() <= 1e-15 * (1.0 + expect.abs()));
    }
    assert!(
        (m.k_t() - ROT_KT).abs() < 1e-15,
        "data sheet K_t = 1.5 P lambda"
    );
    // Reluctance term with L_d != L_q: 1.5 P (lambda + (L_d - L_q) i_d) i_q.
    let sal = PmsmParams {
        l_d: 0.02,
        l_q: 0.035,
        ..m
    };
    let t = sal.torque(1.2, -0.5);
    assert!((t - 1.5 * 5.0 * (0.12 + (0.02 - 0.035) * -0.5) * 1.2).abs() < 1e-14);

    // Steady state at omega_e: v_q = R i_q + omega_e lambda, v_d = -omega_e L_q i_q keeps
    // (i_q, 0) fixed under the stepper, so the torque stays 1.5 P lambda i_q.
    let st = DqStepper::new(m, 1e-6);
    let (iq0, om_e) = (1.7, ROT_P * OMEGA_HEAD);
    let (vq, vd) = (ROT_R * iq0 + om_e * ROT_LAMBDA, -om_e * ROT_L * iq0);
    let (mut iq, mut id) = (iq0, 0.0);
    for _ in 0..100_000 {
        (iq, id) = st.step(iq, id, vq, vd, om_e);
    }
    assert!(
        (iq - iq0).abs() < 1e-12 && id.abs() < 1e-12,
        "iq {iq} id {id}"
    );
    assert!(rel(m.torque(iq, id), 1.5 * ROT_P * ROT_LAMBDA * iq0) < 1e-12);
}

/// Locked rotor, voltage step: i(t) = V/R (1 - exp(-R t / L)) on both axes, exactly (the
/// stepper integrates the R-L part with the exact exponential), to 1e-9 relative.
#[test]
fn pmsm_locked_rotor_step_is_exact() {
    // Distinct L_d, L_q so a swapped time constant would show.
    let m = PmsmParams {
        l_d: 0.02,
        l_q: 0.035,
        ..rot_motor()
    };
    for &dt in &[1e-6, 5e-5] {
        let st = DqStepper::new(m, dt);
        let (vq, vd) = (24.0, -9.0);
        let (mut iq, mut id) = (0.0, 0.0);
        let n = (0.03 / dt) as usize; // 30 ms: several time constants (3.3 and 5.8 ms)
        let mut worst: f64 = 0.0;
        for k in 1..=n {
            (iq, id) = st.step(iq, id, vq, vd, 0.0);
            let t = k as f64 * dt;
            let iq_a = vq / m.r * (1.0 - (-m.r * t / m.l_q).exp());
            let id_a = vd / m.r * (1.0 - (-m.r * t / m.l_d).exp());
            worst = worst.max(rel(iq, iq_a)).max(rel(id, id_a));
        }
        assert!(worst < 1e-9, "dt {dt}: worst relative error {worst:e}");
    }
}

/// Back-EMF at constant speed: with v_q = omega_e lambda and v_d = 0 the currents stay at
/// 0; with v = 0 they settle on the analytic steady state of eq. 3.13:
/// i_q = -omega_e lambda R / (R^2 + omega_e^2 L_d L_q), i_d = omega_e L_q i_q / R.
#[test]
fn pmsm_back_emf_at_constant_speed() {
    let m = PmsmParams {
        l_d: 0.025,
        l_q: 0.035,
        ..rot_motor()
    };
    let st = DqStepper::new(m, 1e-6);
    for &om_e in &[
        ROT_P * OMEGA_CLOSURE,
        ROT_P * OMEGA_HEAD,
        -ROT_P * OMEGA_HEAD,
    ] {
        let (mut iq, mut id) = (0.0, 0.0);
        for _ in 0..50_000 {
            (iq, id) = st.step(iq, id, om_e * m.lambda, 0.0, om_e);
        }
        assert!(
            iq.abs() < 1e-13 && id.abs() < 1e-13,
            "om_e {om_e}: iq {iq} id {id}"
        );

        let den = m.r * m.r + om_e * om_e * m.l_d * m.l_q;
        let iq_ss = -om_e * m.lambda * m.r / den;
        let id_ss = om_e * m.l_q * iq_ss / m.r;
        let (mut iq, mut id) = (0.0, 0.0);
        // 0.2 s = 34 slowest time constants: the transient is below 1e-14 of the answer.
        for _ in 0..200_000 {
            (iq, id) = st.step(iq, id, 0.0, 0.0, om_e);
        }
        assert!(
            rel(iq, iq_ss) < 1e-9 && rel(id, id_ss) < 1e-9,
            "om_e {om_e}: ({iq}, {id}) vs ({iq_ss}, {id_ss})"
        );
        // The braking torque it makes (negative for positive speed).
        assert!(rel(m.torque(iq, id), m.torque(iq_ss, id_ss)) < 1e-9);
        assert!(m.torque(iq, id) * om_e < 0.0);
    }
}

/// Through the whole model: the shaft torque output is K_t i_q sample by sample
/// (averaged fidelity, i_d = 0), and the drive's estimate uses the nominal K_t.
#[test]
fn model_shaft_torque_is_kt_iq() {
    let out = averaged_cycle();
    let iq = col(out, "iq_rot_A");
    let t_sh = col(out, "rot_shaft_torque_Nm");
    let t_est = col(out, "rot_torque_Nm");
    let mut worst: f64 = 0.0;
    for i in 0..out.n_rows {
        worst = worst.max((t_sh[i] - 1.5 * ROT_P * ROT_LAMBDA * iq[i]).abs());
        worst = worst.max((t_est[i] - ROT_KT * iq[i]).abs());
    }
    // Means over 20 steps of products vs the product of means: equal up to rounding.
    assert!(worst < 1e-12, "worst {worst:e}");
}

// ---------------------------------------------------------------------------------------
// Hysteresis current control
// ---------------------------------------------------------------------------------------

/// With out_dt = dt every row is one step. The core's comparator at step k+1 sees the
/// currents and angle after step k (row k) and the reference of step k+1 (row k+1), so
/// the phase errors below are exactly the ones it switches on (up to its recursive
/// sin/cos, 1e-12). One step moves a phase current by at most delta = V_dc dt / L.
///
/// Expected bound. The leg voltages enter through Park, so the star point is isolated and
/// a phase's voltage depends on all three legs. A phase whose error has left the band
/// keeps drifting while the other two legs, still inside the band, leave the zero vector
/// in place; since the three errors sum to zero, one of them must leave the band once the
/// first reaches 2 (band/2). Hence the classic bound for independent per-phase hysteresis
/// with an isolated neutral: |e| <= band + delta, and an excursion beyond band/2 + delta
/// happens only with both other phases inside band/2 + delta and of the opposite sign.
/// (band/2 + delta alone holds for a neutral tied to the DC midpoint, not modelled here.)
/// The reference step at rotation start (0 -> I_lim within a step; the current slews
/// 2.1 A at 2/3 V_dc / L in 0.17 ms) is excluded for 1 ms.
#[test]
fn hysteresis_holds_the_band() {
    let dt = 1e-6;
    let t_start = 0.005;
    let out = run(
        &[
            ("dt", dt),
            ("out_dt", dt),
            ("t_end", 0.06),
            ("t_rot_start", t_start),
        ],
        Fidelity::Switching,
    );
    let iq = col(&out, "iq_rot_A");
    let id = col(&out, "id_rot_A");
    let th = col(&out, "head_angle_rad");
    let iq_ref = col(&out, "iq_ref_rot_A");
    let om = col(&out, "head_speed_rad_s");
    let delta = V_DC * dt / ROT_L;
    let in_band = 0.5 * BAND + delta;
    let bound = BAND + delta;
    let k_start = (t_start / dt).round() as usize;
    let (mut worst, mut worst_at, mut outside, mut checked) = (0.0f64, 0, 0usize, 0usize);
    for k in 0..out.n_rows - 1 {
        if k + 1 >= k_start && k < k_start + 1000 {
            continue;
        }
        let th_e = ROT_P * th[k];
        let e: Vec<f64> = [0.0, -TAU / 3.0, TAU / 3.0]
            .iter()
            .map(|shift| {
                let (s, c) = (th_e + shift).sin_cos();
                iq_ref[k + 1] * c - (iq[k] * c + id[k] * s)
            })
            .collect();
        checked += 1;
        for x in 0..3 {
            if e[x].abs() > worst {
                worst = e[x].abs();
                worst_at = k;
            }
            if e[x].abs() > in_band {
                outside += 1;
                for y in (0..3).filter(|&y| y != x) {
                    assert!(
                        e[y].abs() <= in_band && e[y] * e[x] < 0.0,
                        "row {k}: phase {x} out of the band ({:.4} A) while phase {y} is at {:.4} A",
                        e[x],
                        e[y]
                    );
                }
            }
        }
    }
    eprintln!(
        "hysteresis: worst phase error {worst:.5} A at t = {:.6} s (band/2 + delta {in_band:.5}, band + delta {bound:.5}); beyond band/2 + delta in {:.2} % of phase samples",
        worst_at as f64 * dt,
        100.0 * outside as f64 / (3 * checked) as f64
    );
    assert!(
        worst <= bound,
        "phase error {worst} A > band + V_dc dt/L = {bound} A at row {worst_at}"
    );
    // The window covers standstill, the current-limited start and 300 rpm.
    assert!(om[out.n_rows - 1] > 0.98 * OMEGA_HEAD);
    // The error does use the band: it is not trivially inside it.
    assert!(worst > 0.5 * BAND);
}

/// The switching frequency emerges from the band; on the lab parameters it is in the tens
/// of kHz (the seed measured about 48 kHz).
#[test]
fn switching_frequency_tens_of_khz() {
    let s = &switching_cycle().summary;
    eprintln!(
        "switching frequency: rot {:.0} Hz, vert {:.0} Hz",
        s.switching_freq_rot_hz, s.switching_freq_vert_hz
    );
    for f in [s.switching_freq_rot_hz, s.switching_freq_vert_hz] {
        assert!(
            (10.0e3..=100.0e3).contains(&f),
            "switching frequency {f} Hz"
        );
    }
}

// ---------------------------------------------------------------------------------------
// Tracking
// ---------------------------------------------------------------------------------------

fn check_tracking(out: &SimOutput, label: &str) {
    let t = col(out, "time_s");
    let om = col(out, "head_speed_rad_s");
    let y = col(out, "height_m");
    let y_ref = col(out, "height_ref_m");
    let t_contact = out.summary.t_contact_s;
    assert!((t_contact - 0.557).abs() < 0.01, "contact at {t_contact}");
    let mut worst_speed: f64 = 0.0;
    let mut worst_y: f64 = 0.0;
    for i in 0..out.n_rows {
        if t[i] >= T_ROT_START + 0.05 && t[i] < t_contact {
            worst_speed = worst_speed.max(rel(om[i], OMEGA_HEAD));
        }
        if t[i] >= t_contact && t[i] <= CAM_BOTTOM_T {
            worst_y = worst_y.max((y[i] - y_ref[i]).abs());
        }
    }
    eprintln!(
        "{label}: speed error {:.4} %, vertical error {:.4} mm",
        100.0 * worst_speed,
        1e3 * worst_y
    );
    assert!(worst_speed < 0.02, "{label}: speed error {worst_speed}");
    assert!(worst_y < 0.2e-3, "{label}: vertical error {worst_y} m");
    assert!(out.summary.max_vert_error_capping_m < 0.2e-3);
}

/// The spindle holds 300 rpm within 2% between rotation start + 50 ms and contact (no
/// load yet); the vertical axis follows the cam within 0.2 mm from contact to the bottom.
#[test]
fn tracking_switching() {
    check_tracking(switching_cycle(), "switching");
}

#[test]
fn tracking_averaged() {
    check_tracking(averaged_cycle(), "averaged");
}

// ---------------------------------------------------------------------------------------
// Load
// ---------------------------------------------------------------------------------------

fn check_never_driven(out: &SimOutput, label: &str) {
    let om = col(out, "head_speed_rad_s");
    let wrap = col(out, "wrap_angle_rad");
    let load = col(out, "load_torque_Nm");
    assert!(
        om.iter().all(|&w| w >= 0.0),
        "{label}: head turned backwards"
    );
    assert!(
        wrap.windows(2).all(|w| w[1] >= w[0]),
        "{label}: wrap angle decreased"
    );
    assert!(
        load.iter().all(|&l| l >= 0.0),
        "{label}: the load drove the head"
    );
    // It did stall against the cap (the hold logic was exercised).
    assert_eq!(out.summary.stalled, 1.0, "{label}");
    assert_eq!(*om.last().unwrap(), 0.0, "{label}");
}

/// The load is resistive: the head speed is >= 0 everywhere and the wrap angle never
/// decreases, through the stall at the current limit.
#[test]
fn load_never_drives_the_head() {
    check_never_driven(switching_cycle(), "switching");
    check_never_driven(averaged_cycle(), "averaged");
}

/// Stall: with the slowing torque above the stall torque the reference never drops, the
/// no-load torque stays on, and the head stops where the cap torque alpha f(theta) plus
/// the no-load torque equals K_t I_lim. A linear characteristic f = c0 + c1 theta makes
/// the stall angle analytic. The speed reference is low (2 rad/s): the P-dominated speed
/// loop (1.5 A per rad/s of error) saturates the current once the head has drooped to
/// about 0.6 rad/s, so its kinetic energy carries it past the equilibrium by only
/// omega sqrt(J c1) = 0.01 Nm (0.6%); the 2% tolerance covers that with margin.
#[test]
fn stall_torque_is_kt_ilim_minus_noload() {
    let (c0, c1) = (0.2, 1.0);
    for (fid, dt) in [(Fidelity::Averaged, 5.0e-5), (Fidelity::Switching, 1.0e-6)] {
        let over = [
            ("dt", dt),
            ("T_slow", 3.0),
            ("omega_head", 2.0),
            ("omega_closure", 0.5),
            ("t_end", 4.0),
            ("poly_theta_max", 100.0),
        ];
        let mut inp = inputs(params(&over));
        inp.poly = vec![c0, c1];
        let out = simulate(&inp, fid).unwrap();
        let s = &out.summary;
        assert_eq!(s.stalled, 1.0, "{fid:?}");
        assert!(s.t_slowing_s.is_nan(), "the reference must never drop");
        let stall = c0 + c1 * s.final_wrap_angle_rad; // alpha = 1
        let expect = ROT_KT * ROT_I_LIM - ROT_T_NL;
        eprintln!(
            "{fid:?}: stall torque {stall:.4} Nm vs K_t I_lim - T_nl = {expect:.4} Nm ({:+.3} %), held load {:.4} Nm",
            100.0 * (stall / expect - 1.0),
            s.closure_torque_nm
        );
        assert!(
            rel(stall, expect) < 0.02,
            "{fid:?}: stall torque {stall} vs {expect}"
        );
        // The cap holds the head: its torque is at least the motor's share.
        assert!(
            stall >= expect * (1.0 - 1e-6),
            "{fid:?}: the head stopped before the equilibrium"
        );
        // The held load torque is the motor torque at the current limit, K_t I_lim (mean
        // of the last 10 ms); the cap's share of it is K_t I_lim - T_nl. Averaged: exact;
        // switching: the mean i_q sits within the band of the limit.
        let tol = if fid == Fidelity::Averaged {
            1e-9
        } else {
            0.5 * BAND / ROT_I_LIM
        };
        assert!(
            rel(s.closure_torque_nm - ROT_T_NL, expect) < tol,
            "{fid:?}: held {}",
            s.closure_torque_nm
        );
    }
}

// ---------------------------------------------------------------------------------------
// Energy
// ---------------------------------------------------------------------------------------

/// Energy balance of the rotational axis, averaged fidelity, one row per step, over a
/// window without hold events (speed > 0 throughout: a hold sets it to exactly 0).
///
/// Semi-implicit Euler updates omega_k = omega_{k-1} + dt (T_k - tau_k) / J, so
/// 0.5 J (omega_k^2 - omega_{k-1}^2) = dt (T_k - tau_k) (omega_k + omega_{k-1}) / 2
/// exactly: with the mean speed of each step the balance holds to rounding (we allow
/// 1e-9 of the total |work|, some 1e6 times the rounding of 3e4 steps). With the end
/// speed omega_k (the one the angle update uses), the work exceeds Delta KE by
/// 0.5 J sum (Delta omega)^2 <= 0.5 dt max|T - tau| sum |Delta omega|: first order in dt.
#[test]
fn energy_balance_averaged() {
    let dt = 5.0e-5;
    let out = run(&[("dt", dt), ("out_dt", dt)], Fidelity::Averaged);
    let t = col(&out, "time_s");
    let om = col(&out, "head_speed_rad_s");
    let t_sh = col(&out, "rot_shaft_torque_Nm");
    let load = col(&out, "load_torque_Nm");
    let j = rot_inertia();
    let t_stop = out.summary.t_stop_s;
    let i0 = t.iter().position(|&x| x >= T_ROT_START + 0.01).unwrap();
    let i1 = t.iter().position(|&x| x >= t_stop - 0.02).unwrap();
    assert!(
        t[i1] > out.summary.t_slowing_s + 0.05,
        "window covers contact and slowing"
    );
    assert!(
        om[i0..=i1].iter().all(|&w| w > 0.0),
        "no hold event in the window"
    );
    let (mut w_mid, mut w_end, mut w_abs, mut sum_dom, mut max_net) = (0.0, 0.0, 0.0, 0.0, 0.0f64);
    for k in i0 + 1..=i1 {
        let net = t_sh[k] - load[k];
        w_mid += dt * net * 0.5 * (om[k] + om[k - 1]);
        w_end += dt * net * om[k];
        w_abs += (dt * net * om[k]).abs();
        sum_dom += (om[k] - om[k - 1]).abs();
        max_net = max_net.max(net.abs());
    }
    let dke = 0.5 * j * (om[i1] * om[i1] - om[i0] * om[i0]);
    eprintln!(
        "energy: dKE {dke:.6e} J, work(mid) - dKE {:.3e} J, work(end) - dKE {:.3e} J, |work| {w_abs:.3e} J",
        w_mid - dke,
        w_end - dke
    );
    assert!(
        (w_mid - dke).abs() < 1e-9 * w_abs,
        "midpoint balance off by {}",
        w_mid - dke
    );
    let bound = 0.5 * dt * max_net * sum_dom;
    assert!(
        w_end - dke >= 0.0 && w_end - dke <= bound,
        "end-speed balance {} outside [0, {bound}]",
        w_end - dke
    );
}

// ---------------------------------------------------------------------------------------
// Convergence
// ---------------------------------------------------------------------------------------

/// Halving the switching step (1 us -> 0.5 us) moves the mechanical results by less than
/// stated tolerances: final wrap angle 0.5 deg, closure time 2 ms (two output samples:
/// the stop time is interpolated on the 1 ms grid), closure torque 0.5%. The held torque
/// is the mean of the hysteresis ripple, whose offset grows with the one-step overshoot
/// V_dc dt / L (0.019 A = 0.9% of I_lim at 1 us); halving dt may move it by half of that.
#[test]
fn convergence_halving_the_switching_step() {
    let a = &switching_cycle().summary;
    let b = run(&[("dt", 0.5e-6)], Fidelity::Switching).summary;
    let d_wrap = (a.final_wrap_angle_rad - b.final_wrap_angle_rad)
        .abs()
        .to_degrees();
    let d_time = (a.closure_time_s - b.closure_time_s).abs();
    let d_tq = rel(a.closure_torque_nm, b.closure_torque_nm);
    eprintln!(
        "convergence: wrap {:.2}/{:.2} deg (d {d_wrap:.4}), closure {:.2}/{:.2} ms (d {:.4}), torque {:.4}/{:.4} Nm (d {:.4} %)",
        a.final_wrap_angle_rad.to_degrees(),
        b.final_wrap_angle_rad.to_degrees(),
        1e3 * a.closure_time_s,
        1e3 * b.closure_time_s,
        1e3 * d_time,
        a.closure_torque_nm,
        b.closure_torque_nm,
        100.0 * d_tq
    );
    assert!(d_wrap < 0.5, "final wrap angle moved {d_wrap} deg");
    assert!(d_time < 2e-3, "closure time moved {d_time} s");
    assert!(d_tq < 0.005, "closure torque moved {d_tq}");
}

// ---------------------------------------------------------------------------------------
// Guards
// ---------------------------------------------------------------------------------------

fn invalid_name(r: Result<impl std::fmt::Debug, CoreError>) -> String {
    match r {
        Err(CoreError::InvalidParameter { name, .. }) => name,
        other => panic!("expected InvalidParameter, got {other:?}"),
    }
}

#[test]
fn guards_name_the_parameter() {
    for (name, v) in [
        ("rot_J_motor", 0.0),
        ("rot_J_motor", -1e-4),
        ("vert_J_motor", 0.0),
        ("vert_mass", 0.0),
        ("rot_Ld", 0.0),
        ("rot_Lq", -0.03),
        ("vert_Ld", 0.0),
        ("rot_R", 0.0),
        ("vert_R", -4.5),
        ("alpha", f64::NAN),
        ("rot_kp", f64::NAN),
        ("V_dc", f64::INFINITY),
        ("y_contact", f64::NAN),
    ] {
        let e = Params::from_pairs(pairs_with(&[(name, v)]));
        assert_eq!(invalid_name(e), name, "{name} = {v}");
    }
    // A Params built by hand that bypasses from_pairs is still validated by simulate.
    let mut p = params(&[]);
    p.rot_j_head = -1.0;
    assert_eq!(
        invalid_name(simulate(&inputs(p), Fidelity::Averaged)),
        "rot_J_head"
    );

    // Unknown and missing names.
    let mut v = lab_pairs();
    v.push(("rot_Jmotor", 1.0));
    assert_eq!(
        Params::from_pairs(v).unwrap_err(),
        CoreError::UnknownParameter {
            name: "rot_Jmotor".into()
        }
    );
    let v: Vec<_> = lab_pairs()
        .into_iter()
        .filter(|(n, _)| *n != "V_dc")
        .collect();
    assert_eq!(
        Params::from_pairs(v).unwrap_err(),
        CoreError::MissingParameter {
            name: "V_dc".into()
        }
    );

    // A step too coarse for the band in switching: V_dc dt / L must stay <= band/2.
    let coarse = inputs(params(&[("dt", 1.0e-6), ("band", 0.02)])); // 0.0224 A > 0.01 A
    assert_eq!(invalid_name(simulate(&coarse, Fidelity::Switching)), "dt");
    let coarse = inputs(params(&[("dt", 2.0e-6)]));
    assert_eq!(invalid_name(simulate(&coarse, Fidelity::Switching)), "dt");
    // ...which the averaged fidelity accepts.
    assert!(simulate(
        &inputs(params(&[("dt", 5e-5), ("t_end", 0.1)])),
        Fidelity::Averaged
    )
    .is_ok());

    // Tables.
    let mut bad = inputs(params(&[("dt", 5e-5)]));
    bad.cam_angle[10] = bad.cam_angle[9];
    assert!(
        matches!(simulate(&bad, Fidelity::Averaged), Err(CoreError::InvalidTable { ref name, .. }) if name == "cam")
    );
    let mut bad = inputs(params(&[("dt", 5e-5)]));
    bad.poly = vec![];
    assert!(
        matches!(simulate(&bad, Fidelity::Averaged), Err(CoreError::InvalidTable { ref name, .. }) if name == "poly")
    );
    // A contact height the cam never reaches.
    let e = simulate(
        &inputs(params(&[("dt", 5e-5), ("y_contact", -0.01)])),
        Fidelity::Averaged,
    );
    assert_eq!(invalid_name(e), "y_contact");
}

/// Absurd gains (with a current limit large enough not to hide them) make the discrete
/// speed loop unstable in the averaged fidelity: the run stops with Diverged, naming the
/// time and the signal. In the switching fidelity the inverter's slew rate bounds any
/// such limit cycle, so there the runaway is a weight the vertical motor cannot hold
/// (gravity 1e4 m/s^2: 121 Nm on the screw against 4.8 Nm at the current limit); the
/// falling head back-drives the motor until its back-EMF exceeds the bus and the current
/// runs away past the 50 I_lim guard (or the height past 10 m).
#[test]
fn divergence_is_reported() {
    let cases: [(Fidelity, Vec<(&'static str, f64)>, &[&str]); 2] = [
        (
            Fidelity::Averaged,
            vec![
                ("dt", 5e-5),
                ("t_rot_start", 0.01),
                ("rot_kp", 1e3),
                ("rot_I_lim", 1e5),
            ],
            &["head_speed_rad_s"],
        ),
        (
            Fidelity::Switching,
            vec![("dt", 1e-6), ("gravity", 1e4)],
            &["iq_vert_A", "height_m"],
        ),
    ];
    for (fid, mut over, signals) in cases {
        over.push(("t_end", 0.2));
        match simulate(&inputs(params(&over)), fid) {
            Err(CoreError::Diverged { t, signal, value }) => {
                eprintln!("{fid:?}: diverged at t = {t} s in {signal} = {value:e}");
                assert!(t > 0.0 && t < 0.2, "t {t}");
                assert!(signals.contains(&signal.as_str()), "signal {signal}");
                assert!(OUTPUT_NAMES.contains(&signal.as_str()));
                assert!(!value.is_finite() || value.abs() > 10.0, "value {value}");
            }
            other => panic!(
                "{fid:?}: expected Diverged, got {:?}",
                other.map(|o| o.summary)
            ),
        }
    }
}

/// No input panics: every parameter set to 0, -1, NaN, +-inf, 1e300 and 1e-300 in turn,
/// and a few odd but well-formed tables, give Ok or a CoreError, in both fidelities.
#[test]
fn nothing_panics() {
    let values = [
        0.0,
        -1.0,
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        1e300,
        1e-300,
    ];
    let mut errors = 0;
    let mut panics = Vec::new();
    for &name in PARAM_NAMES {
        for &v in &values {
            for fid in [Fidelity::Averaged, Fidelity::Switching] {
                let dt = if fid == Fidelity::Averaged {
                    5e-5
                } else {
                    1e-6
                };
                let mut over = vec![("dt", dt), ("t_end", 0.02), ("t_rot_start", 0.005)];
                over.push((name, v));
                let r = std::panic::catch_unwind(|| match Params::from_pairs(pairs_with(&over)) {
                    Ok(p) => simulate(&inputs(p), fid).map(|_| ()),
                    Err(e) => Err(e),
                });
                match r {
                    Ok(Ok(())) => {}
                    Ok(Err(_)) => errors += 1,
                    Err(_) => panics.push(format!("{name} = {v:e} ({fid:?})")),
                }
            }
        }
    }
    // Odd but well-formed tables.
    let base = params(&[("dt", 5e-5), ("t_end", 0.05), ("t_rot_start", 0.005)]);
    let tables: Vec<(&str, Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>)> = vec![
        (
            "two-point cam",
            vec![0.0, 0.1],
            vec![0.045, -0.003],
            LAB_POLY.to_vec(),
            vec![],
        ),
        (
            "tiny cam steps",
            vec![0.0, 1e-12, 0.02],
            vec![0.01, 0.01, 0.0],
            LAB_POLY.to_vec(),
            vec![],
        ),
        (
            "huge cam span",
            vec![0.0, 0.01, 1e300],
            vec![0.01, 0.0, 0.0],
            LAB_POLY.to_vec(),
            vec![],
        ),
        ("huge poly", cam().0, cam().1, vec![1e300; 16], vec![]),
        (
            "huge data-driven",
            cam().0,
            cam().1,
            LAB_POLY.to_vec(),
            vec![1e300; 10],
        ),
        (
            "too many data-driven",
            cam().0,
            cam().1,
            LAB_POLY.to_vec(),
            vec![0.0; 11],
        ),
    ];
    for (label, cam_angle, cam_height, poly, dd_coeffs) in tables {
        let inp = RunInputs {
            params: base.clone(),
            cam_angle,
            cam_height,
            poly,
            dd_coeffs,
        };
        for fid in [Fidelity::Averaged, Fidelity::Switching] {
            let mut inp = inp.clone();
            inp.params.dt = if fid == Fidelity::Averaged {
                5e-5
            } else {
                1e-6
            };
            match std::panic::catch_unwind(|| simulate(&inp, fid).map(|_| ())) {
                Ok(Ok(())) => {}
                Ok(Err(_)) => errors += 1,
                Err(_) => panics.push(format!("{label} ({fid:?})")),
            }
        }
    }
    assert!(panics.is_empty(), "the core panicked on: {panics:?}");
    // Most of these are rejected; the test is that none of them panicked.
    assert!(errors > PARAM_NAMES.len() * 4);
}

// ---------------------------------------------------------------------------------------
// Determinism
// ---------------------------------------------------------------------------------------

/// simulate_batch with 1 and 2 threads gives bit-identical outputs, in input order.
#[test]
fn batch_is_deterministic() {
    let mut runs: Vec<RunInputs> = (0..6)
        .map(|i| {
            inputs(params(&[
                ("dt", 5e-5),
                ("alpha", 0.8 + 0.1 * i as f64),
                ("T_slow", 0.5 + 0.05 * i as f64),
            ]))
        })
        .collect();
    let mut bad = params(&[("dt", 5e-5)]);
    bad.rot_j_motor = -1.0; // an error keeps its slot
    runs.push(inputs(bad));
    let one = simulate_batch(&runs, Fidelity::Averaged, Some(1));
    let two = simulate_batch(&runs, Fidelity::Averaged, Some(2));
    assert_eq!(one.len(), runs.len());
    for (i, (a, b)) in one.iter().zip(&two).enumerate() {
        match (a, b) {
            (Ok(a), Ok(b)) => {
                assert_eq!(a.n_rows, b.n_rows);
                assert!(
                    a.data
                        .iter()
                        .zip(&b.data)
                        .all(|(x, y)| x.to_bits() == y.to_bits()),
                    "run {i}"
                );
                let mut sa = a.summary.clone();
                let mut sb = b.summary.clone();
                sa.wall_time_s = 0.0;
                sb.wall_time_s = 0.0;
                let bits = |s: &capper_core::model::Summary| {
                    s.pairs()
                        .iter()
                        .map(|(_, v)| v.to_bits())
                        .collect::<Vec<_>>()
                };
                assert_eq!(bits(&sa), bits(&sb), "run {i}");
                // In order: each equals the single run of its input.
                let single = simulate(&runs[i], Fidelity::Averaged).unwrap();
                assert!(
                    single
                        .data
                        .iter()
                        .zip(&a.data)
                        .all(|(x, y)| x.to_bits() == y.to_bits()),
                    "run {i} order"
                );
            }
            (Err(a), Err(b)) => {
                assert_eq!(a, b);
                assert_eq!(i, runs.len() - 1);
            }
            _ => panic!("run {i}: one ok, one error"),
        }
    }
    // Switching too, on a short window.
    let sw: Vec<RunInputs> = (0..3)
        .map(|i| {
            inputs(params(&[
                ("t_end", 0.05),
                ("t_rot_start", 0.01 + 0.005 * i as f64),
            ]))
        })
        .collect();
    let one = simulate_batch(&sw, Fidelity::Switching, Some(1));
    let two = simulate_batch(&sw, Fidelity::Switching, Some(2));
    for (a, b) in one.iter().zip(&two) {
        let (a, b) = (a.as_ref().unwrap(), b.as_ref().unwrap());
        assert!(a
            .data
            .iter()
            .zip(&b.data)
            .all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}
