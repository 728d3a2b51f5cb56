//! Shared fixtures of the integration tests that drive the core through its public API
//! only (`model::{simulate, Fidelity, RunInputs, SimOutput, OUTPUT_NAMES}`, `params`,
//! `batch`): the lab data sheet (`lab/machine.toml`) as constants, the speed-PI design of
//! the config layer, a synthetic cam of the lab's shape, and the lab's two cam sheets.
//! The constants are those of `physics.rs`, copied (that file keeps its own).
#![allow(dead_code)] // each test crate uses a different part

use capper_core::model::{simulate, Fidelity, RunInputs, SimOutput};
use capper_core::params::Params;
use std::f64::consts::{PI, TAU};

// Lab machine data (lab/machine.toml), SI.
pub const ROT_P: f64 = 5.0;
pub const ROT_R: f64 = 6.0;
pub const ROT_L: f64 = 0.03;
pub const ROT_LAMBDA: f64 = 0.12;
pub const ROT_J_MOTOR: f64 = 0.00011;
pub const ROT_J_HEAD: f64 = 2.0e-4;
/// No-load torque T_nl [Nm].
pub const ROT_T_NL: f64 = 0.04;
/// Rotational current limit I_lim [A].
pub const ROT_I_LIM: f64 = 2.1;
/// Data-sheet (nominal) torque constant K_t [Nm/A] = 1.5 P lambda.
pub const ROT_KT: f64 = 0.9;
pub const VERT_P: f64 = 4.0;
pub const VERT_R: f64 = 4.5;
pub const VERT_L: f64 = 0.025;
pub const VERT_LAMBDA: f64 = 0.1;
pub const VERT_J_MOTOR: f64 = 0.00011;
/// Moving mass m [kg].
pub const VERT_MASS: f64 = 7.6;
/// Screw lead [m/rev].
pub const VERT_LEAD: f64 = 0.010;
pub const VERT_I_LIM: f64 = 8.0;
/// Vertical K_t [Nm/A] = 1.5 P lambda.
pub const VERT_KT: f64 = 0.6;
pub const GRAVITY: f64 = 9.81;
pub const V_DC: f64 = 560.0;
pub const BAND: f64 = 0.1;
/// Contact height [m].
pub const Y_CONTACT: f64 = 4.6e-3;
/// Thread pitch p [m/turn].
pub const PITCH: f64 = 2.7e-3;
/// Current-loop time constant of the averaged model (config default, 1600 Hz) [s].
pub const CURRENT_TAU: f64 = 1.0 / (2.0 * PI * 1600.0);
/// Drive torque-estimate filter (config default) [s].
pub const TORQUE_FILTER: f64 = 1.0e-3;
/// Low series: cam 180 deg/s, gearing 10 (300 rpm), closure 60 rpm, rotation start at
/// cam 45 deg.
pub const CAM_SPEED: f64 = PI;
pub const OMEGA_HEAD: f64 = 300.0 * TAU / 60.0;
pub const OMEGA_CLOSURE: f64 = 60.0 * TAU / 60.0;
pub const T_ROT_START: f64 = 0.25;
/// f(theta) fitted to the lab's tester curves (ascending powers of theta [rad] -> Nm).
pub const LAB_POLY: [f64; 8] = [
    0.0,
    0.35300247139514945,
    -0.3783049057060727,
    0.19446454867934862,
    -0.053849731703079634,
    0.008402555154834934,
    -0.0006964617243453695,
    2.3741862254379407e-05,
];
pub const LAB_THETA_MAX: f64 = 9.943904330159443;

/// Rotational inertia J = J_motor + J_head [kg m^2].
pub fn rot_inertia() -> f64 {
    ROT_J_MOTOR + ROT_J_HEAD
}

/// Screw ratio s = lead / 2 pi [m/rad].
pub fn screw() -> f64 {
    VERT_LEAD / TAU
}

/// Vertical inertia at the motor J_v = J_motor + m s^2 [kg m^2].
pub fn vert_inertia() -> f64 {
    VERT_J_MOTOR + VERT_MASS * screw() * screw()
}

/// Symmetric-optimum PI gains (seed 3.4): K_ps = 4 / (9 K_g T_wi), K_is = 1 / (27 K_g
/// T_wi^2), K_g = K_t P / J, T_wi = T_omega + T_i. Written out here, not taken from the
/// core, so a wrong design in the core cannot hide in the fixtures.
fn so_gains(k_t: f64, j: f64, p: f64, t_i: f64, t_omega: f64) -> (f64, f64) {
    let k_g = k_t * p / j;
    let t_wi = t_omega + t_i;
    (4.0 / (9.0 * k_g * t_wi), 1.0 / (27.0 * k_g * t_wi * t_wi))
}

/// Speed-PI gains as the config layer designs them: the rotational proportional gain
/// raised x100 (seed), T_omega = 10 ms rotational, 0 vertical.
pub fn gains() -> (f64, f64, f64, f64) {
    let (kp_r, ki_r) = so_gains(ROT_KT, rot_inertia(), ROT_P, CURRENT_TAU, 0.01);
    let (kp_v, ki_v) = so_gains(VERT_KT, vert_inertia(), VERT_P, CURRENT_TAU, 0.0);
    (100.0 * kp_r, ki_r, kp_v, ki_v)
}

/// The full lab parameter set of the low series (averaged step 50 us).
pub fn lab_pairs() -> Vec<(&'static str, f64)> {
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
        ("gravity", GRAVITY),
        ("V_dc", V_DC),
        ("band", BAND),
        ("current_tau", CURRENT_TAU),
        ("rot_kp", kp_r),
        ("rot_ki", ki_r),
        ("vert_kp", kp_v),
        ("vert_ki", ki_v),
        ("vert_kpp", 1100.0),
        ("torque_filter", TORQUE_FILTER),
        ("dt", 5.0e-5),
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
pub fn pairs_with(over: &[(&'static str, f64)]) -> Vec<(&'static str, f64)> {
    let mut v = lab_pairs();
    for (n, x) in over {
        match v.iter_mut().find(|(m, _)| m == n) {
            Some(slot) => slot.1 = *x,
            None => v.push((n, *x)),
        }
    }
    v
}

pub fn params(over: &[(&'static str, f64)]) -> Params {
    Params::from_pairs(pairs_with(over)).expect("valid lab parameters")
}

/// Cosine blend from h0 to h1 as u goes 0 -> 1 (zero slope at both ends).
fn blend(h0: f64, h1: f64, u: f64) -> f64 {
    h0 + (h1 - h0) * 0.5 * (1.0 - (PI * u.clamp(0.0, 1.0)).cos())
}

/// Synthetic cam on a 0.5-degree grid (as in `physics.rs`): hold 45 mm to 0.40 rad,
/// descend to 6 mm by 1.10 rad, dwell to 1.30 rad, descend slowly to -2.6 mm by 3.00 rad
/// (crossing the contact height at about 1.75 rad, t = 0.56 s), then hold to 2 pi.
pub fn synthetic_cam() -> (Vec<f64>, Vec<f64>) {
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

/// One of the lab's cam sheets (`rust/tests/data/cam_{low,high}.csv`, the table of
/// `cam_{low,high}.xlsx` as exported: cam angle [deg], height [mm]) in SI: [rad], [m].
pub fn lab_cam(series: &str) -> (Vec<f64>, Vec<f64>) {
    let text = match series {
        "low" => include_str!("../data/cam_low.csv"),
        "high" => include_str!("../data/cam_high.csv"),
        other => panic!("no cam sheet for series {other}"),
    };
    let mut a = Vec::new();
    let mut h = Vec::new();
    for line in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
    {
        let (x, y) = line.split_once(',').expect("two columns");
        a.push(x.trim().parse::<f64>().expect("angle").to_radians());
        h.push(y.trim().parse::<f64>().expect("height") * 1e-3);
    }
    (a, h)
}

pub fn inputs(p: Params) -> RunInputs {
    let (cam_angle, cam_height) = synthetic_cam();
    RunInputs {
        params: p,
        cam_angle,
        cam_height,
        poly: LAB_POLY.to_vec(),
        dd_coeffs: vec![],
    }
}

/// A run of the lab pairs with `over`, averaged fidelity unless told.
pub fn run(over: &[(&'static str, f64)], fid: Fidelity) -> SimOutput {
    simulate(&inputs(params(over)), fid).expect("simulation runs")
}

pub fn col(out: &SimOutput, name: &str) -> Vec<f64> {
    out.col(name)
        .unwrap_or_else(|| panic!("no output channel {name}"))
}

pub fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

/// The characteristic f(theta) of the design: 0 before the onset, the polynomial on
/// [0, theta_max], the tangent line beyond, never negative [Nm].
pub fn charac(poly: &[f64], theta_max: f64, theta: f64) -> f64 {
    let p = |x: f64| poly.iter().rev().fold(0.0, |acc, c| acc * x + c);
    let dp = |x: f64| {
        poly.iter()
            .enumerate()
            .skip(1)
            .rev()
            .fold(0.0, |acc, (k, c)| acc * x + k as f64 * c)
    };
    if theta <= 0.0 {
        0.0
    } else if theta <= theta_max {
        p(theta).max(0.0)
    } else {
        (p(theta_max) + dp(theta_max).max(0.0) * (theta - theta_max)).max(0.0)
    }
}
