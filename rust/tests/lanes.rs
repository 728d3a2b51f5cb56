//! Lockstep lanes: every run's results are bit-identical whatever lanes, threads,
//! grouping or kernel it ran in, on mixed batches (runs that stop at different times,
//! runs on different resistant-torque paths and effects, errors).
//!
//! The lab machine and cam helpers are those of `physics.rs`.

use capper_core::batch::{simulate_batch_lanes, simulate_overrides_lanes};
use capper_core::control::{design_speed_pi, SoDesign};
use capper_core::error::CoreError;
use capper_core::model::lanes::{simulate_generic_f64, simulate_lanes};
use capper_core::model::{simulate, Fidelity, RunInputs, SimOutput, Summary};
use capper_core::params::Params;
use std::f64::consts::{PI, TAU};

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

/// Summary values as bits, `wall_time_s` (a timing) left out.
fn summary_bits(s: &Summary) -> Vec<(&'static str, u64)> {
    s.pairs()
        .into_iter()
        .filter(|(n, _)| *n != "wall_time_s")
        .map(|(n, v)| (n, v.to_bits()))
        .collect()
}

fn assert_same(
    a: &[Result<SimOutput, capper_core::error::CoreError>],
    b: &[Result<SimOutput, capper_core::error::CoreError>],
    what: &str,
) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (a, b)) in a.iter().zip(b).enumerate() {
        match (a, b) {
            (Ok(a), Ok(b)) => {
                assert_eq!(
                    (a.n_rows, a.n_cols),
                    (b.n_rows, b.n_cols),
                    "{what}: run {i} shape"
                );
                let differ = a
                    .data
                    .iter()
                    .zip(&b.data)
                    .position(|(x, y)| x.to_bits() != y.to_bits());
                assert_eq!(differ, None, "{what}: run {i} first differing value");
                assert_eq!(
                    summary_bits(&a.summary),
                    summary_bits(&b.summary),
                    "{what}: run {i}"
                );
            }
            (Err(a), Err(b)) => assert_eq!(a, b, "{what}: run {i}"),
            _ => panic!("{what}: run {i}: one ok, one error: {a:?} / {b:?}"),
        }
    }
}

/// A mixed averaged batch: different slowing torques and alphas (different stop times),
/// early ends at different times, a drive switch-off, engagement angles (the engagement
/// path), an effect (the general path, in lanes of its own), speed disturbances (in time, alone in its key;
/// per revolution, as the lab's, with early ends and a switch-off, in lockstep), a shorter
/// run, a run that fails its checks and one that diverges.
fn mixed_averaged() -> Vec<RunInputs> {
    let mut runs = Vec::new();
    for i in 0..11 {
        let x = i as f64;
        let mut over: Vec<(&'static str, f64)> = vec![
            ("dt", 5e-5),
            ("alpha", 0.7 + 0.09 * x),
            ("T_slow", 0.45 + 0.03 * x),
        ];
        if i % 3 == 0 {
            over.push(("end_after_stop_s", 0.035 + 0.01 * x));
        }
        if i % 4 == 1 {
            over.push(("stall_release", 0.05));
        }
        if i % 5 == 2 {
            over.push(("theta_eng", 0.2 + 0.1 * x));
        }
        if i == 7 {
            over.push(("t_end", 1.3));
        }
        runs.push(inputs(params(&over)));
    }
    runs.insert(3, inputs(params(&[("dt", 5e-5), ("viscous_b", 1e-3)])));
    runs.insert(
        6,
        inputs(params(&[
            ("dt", 5e-5),
            ("speed_dist_amp", 0.5),
            ("speed_dist_freq", 30.0),
        ])),
    );
    for (j, extra) in [
        vec![("end_after_stop_s", 0.04)],
        vec![("stall_release", 0.05)],
        vec![("end_after_stop_s", 0.05), ("theta_eng", 0.3)],
        vec![],
    ]
    .into_iter()
    .enumerate()
    {
        let mut over = vec![
            ("dt", 5e-5),
            ("speed_dist_amp", 1.2 - 0.2 * j as f64),
            ("speed_dist_per_rev", 2.0),
            ("speed_dist_phase", 0.01 * j as f64),
            ("alpha", 0.9 + 0.1 * j as f64),
        ];
        over.extend(extra);
        runs.push(inputs(params(&over)));
    }
    let mut bad = params(&[("dt", 5e-5)]);
    bad.rot_j_motor = -1.0;
    runs.insert(8, inputs(bad));
    // A head of almost no inertia: the speed runs away, a divergence error.
    runs.push(inputs(params(&[
        ("dt", 5e-5),
        ("rot_J_head", 1e-9),
        ("rot_J_motor", 1e-9),
    ])));
    runs
}

#[test]
fn averaged_mixed_batch_is_bit_identical_in_any_lanes() {
    let runs = mixed_averaged();
    let fid = Fidelity::Averaged;
    let scalar: Vec<_> = runs.iter().map(|r| simulate(r, fid)).collect();
    assert!(
        scalar
            .iter()
            .any(|r| matches!(r, Err(CoreError::Diverged { .. })))
            && scalar
                .iter()
                .any(|r| matches!(r, Err(CoreError::InvalidParameter { .. }))),
        "the batch holds a divergence and a failed check"
    );
    let ends: Vec<f64> = scalar
        .iter()
        .filter_map(|r| r.as_ref().ok())
        .map(|o| o.summary.steps)
        .collect();
    assert!(
        ends.iter().any(|s| *s != ends[0]),
        "runs stop at different steps: {ends:?}"
    );
    let one = simulate_batch_lanes(&runs, fid, Some(1), Some(1)).unwrap();
    assert_same(&scalar, &one, "lanes=1");
    for threads in [1, 2] {
        let auto = simulate_batch_lanes(&runs, fid, Some(threads), None).unwrap();
        assert_same(&scalar, &auto, &format!("lanes=None threads={threads}"));
    }
    // Another grouping: reversed order, and every chunk on the baseline kernel.
    let rev: Vec<RunInputs> = runs.iter().rev().cloned().collect();
    let mut back =
        simulate_batch_lanes(&rev, fid, Some(1), Some(capper_core::model::LANES)).unwrap();
    back.reverse();
    assert_same(&scalar, &back, "reversed");
    // The plain-path runs (the error and the divergence among them), four to a chunk.
    let refs: Vec<&RunInputs> = runs
        .iter()
        .filter(|r| {
            r.params.viscous_b == 0.0 && r.params.speed_dist_amp == 0.0 && r.params.theta_eng == 0.0
        })
        .collect();
    assert!(refs.len() >= 8);
    let want: Vec<_> = refs.iter().map(|r| simulate(r, fid)).collect();
    let mut got = Vec::new();
    for c in refs.chunks(4) {
        got.extend(simulate_lanes(c, fid, true));
    }
    assert_same(&want, &got, "baseline kernel");
    // The generic step at T = f64, run by run.
    let generic: Vec<_> = runs.iter().map(|r| simulate_generic_f64(r, fid)).collect();
    assert_same(&scalar, &generic, "generic step at f64");
    assert!(
        simulate_batch_lanes(&runs, fid, None, Some(3)).is_err(),
        "lanes=3 is refused"
    );
}

/// The engaged-only effects (engaged viscous and dry friction, the engagement-locked
/// periodic torque and its mean part) run on the general path: in a batch beside plain
/// and engagement-path runs of the same recipe they give the scalar results bit for
/// bit, and each differs from the run without it (so a lanes kernel that ignored it
/// would fail the comparison).
#[test]
fn engaged_effects_in_lanes_are_the_scalar_results() {
    let base: Vec<(&'static str, f64)> = vec![("dt", 5e-5), ("theta_eng", 0.3)];
    let mut runs = vec![inputs(params(&base)), inputs(params(&[("dt", 5e-5)]))];
    for (name, v) in [
        ("engaged_viscous_b", 2e-3),
        ("engaged_coulomb_T", 0.05),
        ("eng_periodic_amp", 0.03),
        ("eng_periodic_mean", 0.03),
    ] {
        let mut over = base.clone();
        over.push((name, v));
        runs.push(inputs(params(&over)));
    }
    runs.push(inputs(params(&base)));
    let fid = Fidelity::Averaged;
    let scalar: Vec<_> = runs.iter().map(|r| simulate(r, fid)).collect();
    let plain = scalar[0].as_ref().unwrap();
    for (i, r) in scalar.iter().enumerate().skip(2).take(4) {
        let r = r.as_ref().unwrap();
        assert!(
            r.data.iter().zip(&plain.data).any(|(a, b)| a != b),
            "run {i}: the effect changes the output"
        );
    }
    for threads in [1, 2] {
        let got = simulate_batch_lanes(&runs, fid, Some(threads), None).unwrap();
        assert_same(&scalar, &got, &format!("threads={threads}"));
    }
}

/// Runs on the general path, each with a different effect of the library (the axial force
/// through the head-cap compliance, with and without its friction; viscous, dry and
/// Stribeck friction; the contact- and engagement-locked periodic torques; the engaged
/// frictions; the thread's speed weakening; the torque-constant and inertia scales), at different alphas, some with the
/// lab's per-revolution speed disturbance, a drive switch-off or an early end, beside
/// plain runs: in lanes, on either kernel and at `T = f64`, each is the scalar run bit
/// for bit; each effect changes its run; and eight of them run in one lockstep chunk
/// (the chunk's time loop divided among its runs: one `wall_time_s` for all).
fn fx_runs() -> Vec<RunInputs> {
    let effects: [&[(&'static str, f64)]; 15] = [
        &[("top_load_k", 3.0e4), ("top_load_preload", 50.0)],
        &[
            ("top_load_k", 2.0e4),
            ("top_load_preload", 60.0),
            ("top_load_mu_r", 1.5e-3),
        ],
        &[("viscous_b", 1.0e-3)],
        &[("coulomb_T", 0.05)],
        &[("stribeck_T", 0.05), ("stribeck_omega", 5.0)],
        &[
            ("periodic_amp", 0.03),
            ("periodic_harmonic", 4.0),
            ("periodic_phase", 0.3),
        ],
        &[("engaged_viscous_b", 2.0e-3), ("theta_eng", 0.3)],
        &[("engaged_coulomb_T", 0.04), ("theta_eng", 0.2)],
        &[
            ("eng_periodic_amp", 0.03),
            ("eng_periodic_harmonic", 4.0),
            ("eng_periodic_phase", -0.5),
            ("eng_periodic_mean", 0.02),
            ("theta_eng", 0.25),
        ],
        &[("kt_scale", 0.9)],
        &[
            ("kt_scale", 1.05),
            ("inertia_scale", 1.2),
            ("coulomb_T", 0.02),
        ],
        &[
            ("top_load_k", 3.0e4),
            ("top_load_preload", 40.0),
            ("viscous_b", 5.0e-4),
        ],
        &[
            ("top_load_k", 3.7e4),
            ("top_load_preload", 60.0),
            ("top_load_mu_c", 2.0e-3),
        ],
        &[("thread_weak_s", 0.3), ("thread_weak_omega", 20.0)],
        &[
            ("thread_weak_s", 0.2),
            ("thread_weak_omega", 8.0),
            ("engaged_coulomb_T", 0.03),
            ("theta_eng", 0.2),
        ],
    ];
    let mut runs = Vec::new();
    for (i, fx) in effects.iter().enumerate() {
        let x = i as f64;
        let mut over: Vec<(&'static str, f64)> = vec![("dt", 5e-5), ("alpha", 0.8 + 0.05 * x)];
        over.extend_from_slice(fx);
        match i % 4 {
            1 => over.push(("end_after_stop_s", 0.04)),
            2 => over.push(("stall_release", 0.05)),
            _ => {}
        }
        runs.push(inputs(params(&over)));
        if i % 3 == 0 {
            // the lab's per-revolution disturbance: a key of its own
            over.extend_from_slice(&[("speed_dist_amp", 1.0), ("speed_dist_per_rev", 2.0)]);
            runs.push(inputs(params(&over)));
        }
    }
    runs.insert(2, inputs(params(&[("dt", 5e-5)])));
    runs.push(inputs(params(&[("dt", 5e-5), ("theta_eng", 0.3)])));
    runs
}

#[test]
fn effects_in_lanes_are_the_scalar_results() {
    let runs = fx_runs();
    let fid = Fidelity::Averaged;
    let scalar: Vec<_> = runs.iter().map(|r| simulate(r, fid)).collect();
    assert!(scalar.iter().all(|r| r.is_ok()));
    // Every effect changes its run (against the same run without effects).
    for (i, (r, out)) in runs.iter().zip(&scalar).enumerate() {
        let mut plain = r.clone();
        plain.params.top_load_k = 0.0;
        plain.params.top_load_preload = 0.0;
        plain.params.top_load_mu_r = 0.0;
        plain.params.top_load_mu_c = 0.0;
        plain.params.viscous_b = 0.0;
        plain.params.coulomb_t = 0.0;
        plain.params.stribeck_t = 0.0;
        plain.params.periodic_amp = 0.0;
        plain.params.engaged_viscous_b = 0.0;
        plain.params.engaged_coulomb_t = 0.0;
        plain.params.eng_periodic_amp = 0.0;
        plain.params.eng_periodic_mean = 0.0;
        plain.params.thread_weak_s = 0.0;
        plain.params.kt_scale = 1.0;
        plain.params.inertia_scale = 1.0;
        if plain.params.bits() == r.params.bits() {
            continue;
        }
        let p = simulate(&plain, fid).unwrap();
        let o = out.as_ref().unwrap();
        assert!(
            o.data.iter().zip(&p.data).any(|(a, b)| a != b),
            "run {i}: the effect changes the output"
        );
    }
    let one = simulate_batch_lanes(&runs, fid, Some(1), Some(1)).unwrap();
    assert_same(&scalar, &one, "effects lanes=1");
    for threads in [1, 2] {
        let auto = simulate_batch_lanes(&runs, fid, Some(threads), None).unwrap();
        assert_same(
            &scalar,
            &auto,
            &format!("effects lanes=None threads={threads}"),
        );
    }
    let generic: Vec<_> = runs.iter().map(|r| simulate_generic_f64(r, fid)).collect();
    assert_same(&scalar, &generic, "effects, generic step at f64");
    // Eight general-path runs without the disturbance in one chunk, on both kernels.
    let fx: Vec<&RunInputs> = runs
        .iter()
        .filter(|r| {
            r.params.speed_dist_amp == 0.0
                && (r.params.kt_scale != 1.0
                    || r.params.top_load_k != 0.0
                    || r.params.viscous_b != 0.0
                    || r.params.coulomb_t != 0.0
                    || r.params.stribeck_t != 0.0
                    || r.params.periodic_amp != 0.0
                    || r.params.engaged_viscous_b != 0.0
                    || r.params.engaged_coulomb_t != 0.0
                    || r.params.eng_periodic_amp != 0.0)
        })
        .take(capper_core::model::LANES)
        .collect();
    assert_eq!(fx.len(), capper_core::model::LANES);
    let want: Vec<_> = fx.iter().map(|r| simulate(r, fid)).collect();
    for force_base in [false, true] {
        let got = simulate_lanes(&fx, fid, force_base);
        assert_same(
            &want,
            &got,
            &format!("one chunk of effects, baseline kernel {force_base}"),
        );
        let walls: Vec<u64> = got
            .iter()
            .map(|r| r.as_ref().unwrap().summary.wall_time_s.to_bits())
            .collect();
        assert!(
            walls.iter().all(|w| *w == walls[0]),
            "one lockstep chunk: {walls:?}"
        );
    }
    // The switching fidelity: the axial force with its friction, and a scaled torque.
    let sw: Vec<RunInputs> = [
        vec![
            ("top_load_k", 2.0e4),
            ("top_load_preload", 60.0),
            ("top_load_mu_r", 1.5e-3),
        ],
        vec![("kt_scale", 0.9), ("viscous_b", 1.0e-3)],
    ]
    .into_iter()
    .map(|mut o| {
        o.extend_from_slice(&[("t_end", 0.75), ("T_slow", 0.35)]);
        inputs(params(&o))
    })
    .collect();
    let refs: Vec<&RunInputs> = sw.iter().collect();
    let want: Vec<_> = sw
        .iter()
        .map(|r| simulate(r, Fidelity::Switching))
        .collect();
    assert_same(
        &want,
        &simulate_lanes(&refs, Fidelity::Switching, false),
        "switching effects",
    );
}

#[test]
fn switching_mixed_batch_is_bit_identical_in_any_lanes() {
    // Through contact and the slowing (contact near 0.56 s) on a shortened cycle; two
    // runs end earlier, one has an engagement angle.
    let runs: Vec<RunInputs> = (0..6)
        .map(|i| {
            let x = i as f64;
            let mut over = vec![
                ("t_end", if i % 3 == 1 { 0.62 } else { 0.75 }),
                ("alpha", 0.8 + 0.1 * x),
                ("T_slow", 0.3 + 0.05 * x),
                ("t_rot_start", 0.2 + 0.01 * x),
            ];
            if i == 4 {
                over.push(("theta_eng", 0.3));
            }
            inputs(params(&over))
        })
        .collect();
    let fid = Fidelity::Switching;
    let scalar: Vec<_> = runs.iter().map(|r| simulate(r, fid)).collect();
    assert!(scalar.iter().all(|r| r.is_ok()));
    let auto = simulate_batch_lanes(&runs, fid, Some(1), None).unwrap();
    assert_same(&scalar, &auto, "switching lanes=None");
    let generic: Vec<_> = runs[..2]
        .iter()
        .map(|r| simulate_generic_f64(r, fid))
        .collect();
    assert_same(&scalar[..2], &generic, "switching generic step at f64");
    let refs: Vec<&RunInputs> = runs.iter().filter(|r| r.params.theta_eng == 0.0).collect();
    let want: Vec<_> = refs.iter().map(|r| simulate(r, fid)).collect();
    let base = simulate_lanes(&refs[1..], fid, true);
    assert_same(&want[1..], &base, "switching baseline kernel");
}

#[test]
fn overrides_in_lanes_are_the_scalar_summaries() {
    // Draws of two recipes (groups that fork at contact) and runs of their own.
    overrides_are_the_scalar_summaries(inputs(params(&[("dt", 5e-5), ("end_after_stop_s", 0.04)])));
}

#[test]
fn overrides_with_a_speed_disturbance_in_lanes_are_the_scalar_summaries() {
    // The sweep's case: the lab's measured speed-sensor disturbance (per revolution) on
    // every run, forks at contact, lanes after them, early ends.
    overrides_are_the_scalar_summaries(inputs(params(&[
        ("dt", 5e-5),
        ("end_after_stop_s", 0.04),
        ("speed_dist_amp", 1.2),
        ("speed_dist_per_rev", 2.0),
        ("speed_dist_phase", 0.011),
    ])));
}

fn overrides_are_the_scalar_summaries(base: RunInputs) {
    let names = ["alpha", "theta_eng", "T_slow", "end_after_stop_s"];
    let mut values = Vec::new();
    for i in 0..23 {
        let x = i as f64;
        let t_slow = if i < 9 {
            0.5
        } else if i < 14 {
            0.6
        } else {
            0.4 + 0.02 * x
        };
        values.extend([
            0.75 + 0.03 * x,
            0.1 * (i % 4) as f64,
            t_slow,
            0.035 + 0.005 * (i % 5) as f64,
        ]);
    }
    let n = values.len() / names.len();
    let one = simulate_overrides_lanes(
        &base,
        &names,
        &values,
        n,
        Fidelity::Averaged,
        Some(1),
        Some(1),
    )
    .unwrap();
    for threads in [1, 2] {
        let auto = simulate_overrides_lanes(
            &base,
            &names,
            &values,
            n,
            Fidelity::Averaged,
            Some(threads),
            None,
        )
        .unwrap();
        assert_eq!(one.len(), auto.len());
        for (i, (a, b)) in one.iter().zip(&auto).enumerate() {
            let (a, b) = (a.as_ref().unwrap(), b.as_ref().unwrap());
            assert_eq!(
                summary_bits(a),
                summary_bits(b),
                "run {i} threads {threads}"
            );
        }
    }
}

#[test]
fn switching_overrides_from_a_fork_are_the_scalar_summaries() {
    // One recipe's draws (one group: the fork before contact, then lanes) and two runs of
    // their own, through contact and the slowing.
    let base = inputs(params(&[
        ("t_end", 0.7),
        ("t_rot_start", 0.2),
        ("T_slow", 0.3),
    ]));
    let names = ["alpha", "theta_eng", "T_slow"];
    let mut values = Vec::new();
    for i in 0..7 {
        let x = i as f64;
        let t_slow = if i < 5 { 0.3 } else { 0.25 + 0.1 * x };
        values.extend([0.8 + 0.05 * x, 0.1 + 0.1 * (i % 3) as f64, t_slow]);
    }
    let n = values.len() / names.len();
    let fid = Fidelity::Switching;
    let one = simulate_overrides_lanes(&base, &names, &values, n, fid, Some(1), Some(1)).unwrap();
    let auto = simulate_overrides_lanes(&base, &names, &values, n, fid, Some(2), None).unwrap();
    for (i, (a, b)) in one.iter().zip(&auto).enumerate() {
        let (a, b) = (a.as_ref().unwrap(), b.as_ref().unwrap());
        assert!(a.switching_freq_rot_hz > 0.0);
        assert_eq!(summary_bits(a), summary_bits(b), "run {i}");
    }
}
