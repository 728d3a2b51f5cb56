//! The averaged fidelity (the one fit, diagnose and sweep explore with): its time-step
//! convergence, its agreement with the switching fidelity over a grid of recipes, and the
//! slowing trigger it and every fidelity share. Public API only.
//!
//! Recipes are the lab's (lab/tests.csv): the low series (cam 180 deg/s, gearing 10:
//! 300 rpm, closure 60 rpm) and the high series (cam 240 deg/s, gearing 12.5: 500 rpm,
//! closure 90 rpm), rotation start at cam 45 deg, each on its own cam sheet.

mod common;

use capper_core::batch::simulate_batch;
use capper_core::model::{simulate, Fidelity, RunInputs, SimOutput};
use common::*;
use std::f64::consts::TAU;

/// The recipe of a lab series as parameter overrides (cam speed, head and closure
/// speeds, rotation start at cam 45 deg, one cam revolution simulated).
fn series(name: &str) -> Vec<(&'static str, f64)> {
    let rpm = TAU / 60.0;
    let (cam_deg_s, gearing, closure_rpm) = match name {
        "low" => (180.0, 10.0, 60.0),
        "high" => (240.0, 12.5, 90.0),
        other => panic!("no series {other}"),
    };
    let cam_speed = f64::to_radians(cam_deg_s);
    vec![
        ("cam_speed", cam_speed),
        ("omega_head", gearing * cam_speed),
        ("omega_closure", closure_rpm * rpm),
        ("t_rot_start", 45.0 / cam_deg_s),
        ("t_end", 360.0 / cam_deg_s),
    ]
}

fn lab_inputs(name: &str, over: &[(&'static str, f64)]) -> RunInputs {
    let mut all = series(name);
    all.extend_from_slice(over);
    let (cam_angle, cam_height) = lab_cam(name);
    RunInputs {
        params: params(&all),
        cam_angle,
        cam_height,
        poly: LAB_POLY.to_vec(),
        dd_coeffs: vec![],
    }
}

// ---------------------------------------------------------------------------------------
// The slowing trigger
// ---------------------------------------------------------------------------------------

/// The first-order lag coefficient of a filter of time constant `tau` [s] over a step
/// `dt` [s] (exact for a held input; 1, no filter, for tau = 0).
fn lag(dt: f64, tau: f64) -> f64 {
    if tau > 0.0 {
        1.0 - (-dt / tau).exp()
    } else {
        1.0
    }
}

/// t_slowing is the first crossing of T_slow, after contact, by the drive's torque
/// estimate K_t,nom i_q through the drive filter (`torque_filter`) and the slowing
/// latency's extra filter (`slowing_filter`), recomputed here from the output channel
/// `rot_torque_Nm` (with out_dt = dt each row is one step's estimate). Step k compares
/// the filter state after step k - 1; the watch starts at contact. Exact: the trigger
/// step is the same step, the torque at the trigger the same to 1e-12 relative. It is not
/// vacuous: the filtered estimate passes T_slow during the spin-up at the current limit,
/// before contact, and the trigger must ignore that.
#[test]
fn slowing_trigger_is_the_first_crossing_after_contact() {
    let dt = 5.0e-5;
    let cases: [(f64, f64, f64, f64); 5] = [
        // (torque_filter, slowing_filter, T_slow, kt_scale)
        (1.0e-3, 0.0, 0.6, 1.0),
        (1.0e-3, 3.0e-3, 0.6, 1.0),
        (0.0, 0.0, 0.45, 1.0),
        (5.0e-3, 1.0e-3, 0.9, 1.0),
        (1.0e-3, 0.0, 0.6, 1.25),
    ];
    for (tf, sf, t_slow, kt_scale) in cases {
        let out = simulate(
            &inputs(params(&[
                ("dt", dt),
                ("out_dt", dt),
                ("torque_filter", tf),
                ("slowing_filter", sf),
                ("T_slow", t_slow),
                ("kt_scale", kt_scale),
            ])),
            Fidelity::Averaged,
        )
        .unwrap();
        let t = col(&out, "time_s");
        let est = col(&out, "rot_torque_Nm");
        let iq = col(&out, "iq_rot_A");
        let s = &out.summary;
        let (b1, b2) = (lag(dt, tf), lag(dt, sf));
        let (mut f1, mut f2) = (0.0f64, 0.0f64);
        let mut k_trig = None;
        let mut crossed_before_contact = false;
        for k in 1..out.n_rows {
            // The estimate is the nominal K_t times i_q, whatever the real K_t.
            assert!((est[k] - ROT_KT * iq[k]).abs() < 1e-12);
            if t[k] >= s.t_contact_s && f2 >= t_slow {
                k_trig = Some((k, f2));
                break;
            }
            if t[k] < s.t_contact_s && f2 >= t_slow {
                crossed_before_contact = true;
            }
            f1 += (est[k] - f1) * b1;
            f2 += (f1 - f2) * b2;
        }
        let (k, f2_at) = k_trig.expect("the filtered estimate crosses T_slow after contact");
        eprintln!(
            "filters {tf}/{sf} s, T_slow {t_slow}, K_t x{kt_scale}: trigger at {:.5} s (recomputed {:.5} s), {:.6} Nm",
            s.t_trigger_s, t[k], s.slowing_torque_at_trigger_nm
        );
        assert_eq!(s.t_trigger_s, t[k], "the trigger step");
        assert_eq!(
            s.t_slowing_s, s.t_trigger_s,
            "no delay: slowing at the trigger"
        );
        assert!(rel(s.slowing_torque_at_trigger_nm, f2_at) < 1e-12);
        assert!(f2_at >= t_slow && t[k] > s.t_contact_s);
        assert!(crossed_before_contact, "the spin-up crossing is ignored");
    }
}

// ---------------------------------------------------------------------------------------
// Convergence of the averaged fidelity
// ---------------------------------------------------------------------------------------

/// The outcomes a fit and a sweep read: final wrap angle [rad], t_slowing [s], closure
/// time [s], closure torque [Nm].
fn outcomes(out: &SimOutput) -> [f64; 4] {
    let s = &out.summary;
    [
        s.final_wrap_angle_rad,
        s.t_slowing_s,
        s.closure_time_s,
        s.closure_torque_nm,
    ]
}

/// The largest difference of a channel between two runs on their common 1 ms output
/// rows, over rows with time in [t0, t1) [channel unit].
fn sup_diff(a: &SimOutput, b: &SimOutput, name: &str, t0: f64, t1: f64) -> f64 {
    let (t, xa, xb) = (col(a, "time_s"), col(a, name), col(b, name));
    assert_eq!(a.n_rows, b.n_rows);
    (0..a.n_rows)
        .filter(|&i| t[i] >= t0 && t[i] < t1)
        .map(|i| (xa[i] - xb[i]).abs())
        .fold(0.0, f64::max)
}

/// Halving the averaged step three times (100, 50, 25, 12.5 us) on both lab series.
///
/// The time loop is first order in dt: semi-implicit Euler on the mechanics, a zero-order
/// hold of the i_q reference over the step, and the events (contact, trigger, hold)
/// located to the step. Measured on the changes d_j = |x(dt_j) - x(dt_j / 2)|:
/// - the head-speed trajectory from rotation start to 10 ms before contact (no event
///   inside but the on-grid rotation start: a smooth error), sup-norm on the common 1 ms
///   rows: each observed order log2(d_j / d_j+1) in [0.8, 1.25] (first order; a second-order
///   scheme gives 2, an inconsistent one 0 or less);
/// - the closure time, which also carries the event quantisation (the trigger is located
///   to the step, a phase that does not shrink smoothly): the mean order over the three
///   halvings, log2(d_1 / d_3) / 2, in [0.6, 1.6], and the last change below 2 steps of
///   the coarser step plus the stop's interpolation on the 1 ms grid, 0.1 ms;
/// - t_slowing: every change at most two of the coarser steps (the trigger is the first
///   step past the crossing, less than one step late, and the crossing itself moves at
///   first order, measured below one step);
/// - the final wrap angle: the stall is a static equilibrium (alpha f(theta) = K_t I_lim),
///   independent of dt but for the overshoot's last step: changes below 1e-5 rad;
/// - the closure torque, the motor torque at the current limit: changes below 1e-12
///   relative.
#[test]
fn averaged_converges_at_first_order() {
    let dts = [100e-6, 50e-6, 25e-6, 12.5e-6];
    for name in ["low", "high"] {
        let runs: Vec<RunInputs> = dts
            .iter()
            .map(|&dt| lab_inputs(name, &[("dt", dt)]))
            .collect();
        let outs: Vec<SimOutput> = simulate_batch(&runs, Fidelity::Averaged, Some(1))
            .into_iter()
            .map(|r| r.unwrap())
            .collect();
        let o: Vec<[f64; 4]> = outs.iter().map(outcomes).collect();
        for (j, x) in o.iter().enumerate() {
            eprintln!(
                "{name} dt {:5.1} us: final {:.6} deg, t_slowing {:.5} s, closure {:.3} ms, torque {:.6} Nm",
                1e6 * dts[j],
                x[0].to_degrees(),
                x[1],
                1e3 * x[2],
                x[3]
            );
        }
        let change =
            |m: usize| -> Vec<f64> { (0..3).map(|j| (o[j][m] - o[j + 1][m]).abs()).collect() };
        let t_rot = runs[0].params.t_rot_start;
        let t_c = outs[0].summary.t_contact_s;
        let d_speed: Vec<f64> = (0..3)
            .map(|j| {
                sup_diff(
                    &outs[j],
                    &outs[j + 1],
                    "head_speed_rad_s",
                    t_rot,
                    t_c - 0.01,
                )
            })
            .collect();
        let orders = |d: &[f64]| -> Vec<f64> { (0..2).map(|j| (d[j] / d[j + 1]).log2()).collect() };
        eprintln!(
            "{name} speed before contact: changes {d_speed:?} rad/s, orders {:.2?}",
            orders(&d_speed)
        );
        for p in orders(&d_speed) {
            assert!(
                (0.8..=1.25).contains(&p),
                "{name}: speed order {p} ({d_speed:?})"
            );
        }
        let d_close = change(2);
        let p_close = (d_close[0] / d_close[2]).log2() / 2.0;
        eprintln!(
            "{name} closure time: changes {d_close:?} s, orders {:.2?}, mean {p_close:.2}",
            orders(&d_close)
        );
        assert!(
            (0.6..=1.6).contains(&p_close),
            "{name}: closure-time order {p_close}"
        );
        assert!(
            d_close[2] < 2.0 * dts[2] + 1e-4,
            "{name}: closure time moved {} s",
            d_close[2]
        );
        for (j, d) in change(1).iter().enumerate() {
            assert!(
                *d <= 2.0 * dts[j] * (1.0 + 1e-9),
                "{name}: t_slowing moved {d} s at dt {}",
                dts[j]
            );
        }
        for d in change(0) {
            assert!(d < 1e-5, "{name}: final angle moved {d} rad");
        }
        for d in change(3) {
            assert!(d < 1e-12 * o[0][3], "{name}: closure torque moved {d} Nm");
        }
    }
}

// ---------------------------------------------------------------------------------------
// Averaged against switching
// ---------------------------------------------------------------------------------------

/// Mean drive torque estimate per 2-degree wrap-angle bin, over the turning part after
/// contact and before the stop (NaN where a bin has no sample) [Nm].
fn torque_by_wrap(out: &SimOutput, top_deg: f64) -> Vec<f64> {
    let t = col(out, "time_s");
    let wrap = col(out, "wrap_angle_rad");
    let om = col(out, "head_speed_rad_s");
    let tq = col(out, "rot_torque_Nm");
    let s = &out.summary;
    let n_bins = (top_deg / 2.0).floor() as usize;
    let mut sum = vec![0.0; n_bins];
    let mut cnt = vec![0usize; n_bins];
    for i in 0..out.n_rows {
        if t[i] >= s.t_contact_s && t[i] < s.t_stop_s && om[i] > 0.0 {
            let b = (wrap[i].to_degrees() / 2.0).floor() as usize;
            if b < n_bins {
                sum[b] += tq[i];
                cnt[b] += 1;
            }
        }
    }
    sum.iter()
        .zip(&cnt)
        .map(|(s, &c)| if c > 0 { s / c as f64 } else { f64::NAN })
        .collect()
}

/// Over both lab series x slowing torques {0.4, 0.6, 0.9} Nm x rotational current limits
/// {1.7, 2.1, 2.5} A, the two fidelities agree on the mechanical outputs within the
/// design's stated tolerances (DESIGN.md "Fidelities", as tests/test_physics_lab.py
/// states them for two recipes): final wrap angle 2 deg, closure time 5 ms, torque
/// against wrap angle 0.03 Nm RMS over 2-degree bins. The closure torque, the held load
/// at the current limit, within K_t band/2 (the switching i_q's mean sits within the
/// band of its limit, the averaged one on it: the physics of the band, 0.045 Nm). Every
/// recipe closes (stalls), and its torque rises through its slowing torque.
#[test]
fn averaged_agrees_with_switching_over_recipes() {
    let mut av_runs = Vec::new();
    let mut sw_runs = Vec::new();
    let mut labels = Vec::new();
    for name in ["low", "high"] {
        for t_slow in [0.4, 0.6, 0.9] {
            for i_lim in [1.7, 2.1, 2.5] {
                let over = [("T_slow", t_slow), ("rot_I_lim", i_lim), ("out_dt", 2e-4)];
                let mut a = over.to_vec();
                a.push(("dt", 5e-5));
                av_runs.push(lab_inputs(name, &a));
                let mut s = over.to_vec();
                s.push(("dt", 1e-6));
                sw_runs.push(lab_inputs(name, &s));
                labels.push((name, t_slow, i_lim));
            }
        }
    }
    let av = simulate_batch(&av_runs, Fidelity::Averaged, None);
    let sw = simulate_batch(&sw_runs, Fidelity::Switching, None);
    let mut worst = [0.0f64; 4];
    for ((a, s), (name, t_slow, i_lim)) in av.into_iter().zip(sw).zip(labels) {
        let (a, s) = (a.unwrap(), s.unwrap());
        let (sa, ss) = (&a.summary, &s.summary);
        let label = format!("{name} T_slow {t_slow} I_lim {i_lim}");
        assert_eq!(sa.stalled, 1.0, "{label}: averaged closes");
        assert_eq!(ss.stalled, 1.0, "{label}: switching closes");
        let d_wrap = (sa.final_wrap_angle_rad - ss.final_wrap_angle_rad)
            .abs()
            .to_degrees();
        let d_close = (sa.closure_time_s - ss.closure_time_s).abs();
        let d_tq = (sa.closure_torque_nm - ss.closure_torque_nm).abs();
        let top = sa
            .final_wrap_angle_rad
            .min(ss.final_wrap_angle_rad)
            .to_degrees();
        let (ta, ts) = (torque_by_wrap(&a, top), torque_by_wrap(&s, top));
        let both: Vec<(f64, f64)> = ta
            .iter()
            .zip(&ts)
            .filter(|(x, y)| !x.is_nan() && !y.is_nan())
            .map(|(x, y)| (*x, *y))
            .collect();
        let rms =
            (both.iter().map(|(x, y)| (x - y).powi(2)).sum::<f64>() / both.len() as f64).sqrt();
        let peak = ts
            .iter()
            .cloned()
            .filter(|x| !x.is_nan())
            .fold(0.0, f64::max);
        eprintln!(
            "{label}: final {:.2}/{:.2} deg (d {d_wrap:.3}), closure {:.2}/{:.2} ms (d {:.3}), held {:.4}/{:.4} Nm, torque-angle RMS {rms:.4} Nm over {} bins",
            sa.final_wrap_angle_rad.to_degrees(),
            ss.final_wrap_angle_rad.to_degrees(),
            1e3 * sa.closure_time_s,
            1e3 * ss.closure_time_s,
            1e3 * d_close,
            sa.closure_torque_nm,
            ss.closure_torque_nm,
            both.len()
        );
        assert!(
            both.len() as f64 >= 0.9 * ta.len() as f64,
            "{label}: the bins cover the capping"
        );
        assert!(peak > t_slow, "{label}: the torque rises through T_slow");
        assert!(
            rel(sa.closure_torque_nm, ROT_KT * i_lim) < 1e-9,
            "{label}: averaged holds K_t I_lim"
        );
        assert!(d_wrap < 2.0, "{label}: final angle differs by {d_wrap} deg");
        assert!(
            d_close < 5e-3,
            "{label}: closure time differs by {d_close} s"
        );
        assert!(
            d_tq < ROT_KT * 0.5 * BAND,
            "{label}: closure torque differs by {d_tq} Nm"
        );
        assert!(rms <= 0.03, "{label}: torque-angle RMS {rms} Nm");
        for (w, x) in worst.iter_mut().zip([d_wrap, 1e3 * d_close, d_tq, rms]) {
            *w = w.max(x);
        }
    }
    eprintln!(
        "worst over the grid: final {:.3} deg, closure {:.3} ms, held {:.4} Nm, RMS {:.4} Nm",
        worst[0], worst[1], worst[2], worst[3]
    );
}
