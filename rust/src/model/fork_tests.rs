//! The lockstep prefix's forks against the scalar time loop's, field by field: recipes
//! that differ in what the steps up to contact read (the cam speed, so the contact step;
//! the rotation start; the speeds; the current limit), with and without the speed-sensor
//! disturbance and the effect library, in one lockstep chunk and through the baseline
//! kernel too. The cached cam reference block is the one field left out: a function of
//! the step alone, which both paths look up again from `ref_i = REF_BLOCK`; the
//! disturbance's cached sine must be the sine of its cached argument.

use super::test_common as common;

use super::current::LagLoop;
use super::lanes::{kernel, lane_key, Forks, LagLanes, LaneF64, LaneRun};
use super::sine::sin1;
use super::time_loop::{dispatch, Fork, Ran};
use super::{prepare, Fidelity, Loop, RunInputs};
use crate::tables::{CamProfile, Characteristic};
use std::f64::consts::PI;

fn recipes(extra: &[(&'static str, f64)]) -> Vec<RunInputs> {
    (0..7)
        .map(|r| {
            let r = r as f64;
            let mut over: Vec<(&'static str, f64)> = vec![
                ("cam_speed", PI * (1.0 + 0.07 * (r % 4.0))),
                ("omega_head", 30.0 + 3.0 * r),
                ("omega_closure", 6.0 + 0.5 * r),
                ("t_rot_start", 0.10 + 0.015 * r),
                ("rot_I_lim", 1.7 + 0.05 * r),
            ];
            over.extend_from_slice(extra);
            common::inputs(common::params(&over))
        })
        .collect()
}

fn bits(x: f64) -> u64 {
    x.to_bits()
}

fn same_fork(a: &Fork<LagLoop>, b: &Fork<LagLoop>, amp: f64) {
    assert_eq!((a.k, a.rows, a.until_out), (b.k, b.rows, b.until_out));
    assert_eq!(
        a.data.iter().map(|x| bits(*x)).collect::<Vec<_>>(),
        b.data.iter().map(|x| bits(*x)).collect::<Vec<_>>()
    );
    let st = |f: &Fork<LagLoop>| {
        [
            f.th.rot(),
            f.th.vert(),
            f.om.rot(),
            f.om.vert(),
            f.th_at_contact,
            f.om_ref,
            f.tq_f1,
            f.tq_f2,
            f.t_trigger,
            f.t_slowing,
            f.tq_at_trigger,
            f.target,
            f.pi.integ.rot(),
            f.pi.integ.vert(),
            f.cl.a.rot(),
            f.cl.a.vert(),
            f.cl.iq.rot(),
            f.cl.iq.vert(),
        ]
        .map(bits)
    };
    assert_eq!(st(a), st(b));
    let sums = |f: &Fork<LagLoop>| f.acc.folded().map(|p| [bits(p.rot()), bits(p.vert())]);
    assert_eq!(sums(a), sums(b));
    assert_eq!(
        (a.k_slow, a.next_event, a.held_from),
        (b.k_slow, b.next_event, b.held_from)
    );
    assert_eq!(
        (
            a.rotating,
            a.contact,
            a.slowed,
            a.armed,
            a.triggered,
            a.released
        ),
        (
            b.rotating,
            b.contact,
            b.slowed,
            b.armed,
            b.triggered,
            b.released
        )
    );
    assert_eq!(a.pi.kp, b.pi.kp);
    assert_eq!(a.pi.limit, b.pi.limit);
    for f in [a, b] {
        // a cached sine is the sine of its argument (or the empty cache)
        let (arg, val) = f.dist_last;
        if !f64::from_bits(arg).is_nan() {
            assert_eq!(bits(val), bits(amp * sin1(f64::from_bits(arg))));
        }
    }
}

type Prepared = (CamProfile, Characteristic, Loop);

fn prepared(inputs: &[RunInputs]) -> Vec<Prepared> {
    inputs
        .iter()
        .map(|i| prepare(i, Fidelity::Averaged).expect("prepares"))
        .collect()
}

fn lag(l: &Loop) -> LagLoop {
    match l {
        Loop::Lag(l) => l.clone(),
        Loop::Hysteresis(_) => panic!("averaged"),
    }
}

/// The inputs' prefixes in one lockstep chunk: their forks (a forking chunk builds no
/// results).
fn lane_forks(inputs: &[RunInputs], prepared: &[Prepared], force_base: bool) -> Forks<LagLoop> {
    let key = lane_key(&inputs[0]).expect("a lane key");
    assert!(inputs.iter().all(|i| lane_key(i) == Some(key)));
    let runs: Vec<LaneRun<'_, LagLoop>> = inputs
        .iter()
        .zip(prepared)
        .map(|(inp, (cam, charac, l))| LaneRun {
            inp,
            cam,
            charac,
            cl: lag(l),
        })
        .collect();
    let mut forks: Forks<LagLoop> = Vec::new();
    let out = kernel::<LagLanes<LaneF64>>(runs, None, Some(&mut forks), (key.0, key.1), force_base);
    assert!(out.is_empty());
    assert_eq!(forks.len(), inputs.len());
    forks
}

fn check(extra: &[(&'static str, f64)], force_base: bool) {
    let inputs = recipes(extra);
    let prepared = prepared(&inputs);
    let scalar: Vec<Box<Fork<LagLoop>>> = inputs
        .iter()
        .zip(&prepared)
        .map(
            |(inp, (cam, ch, l))| match dispatch(inp, cam, ch, lag(l), None, true) {
                Ok(Ran::Forked(f)) => f,
                _ => panic!("the scalar run forks"),
            },
        )
        .collect();
    let steps: std::collections::BTreeSet<i64> = scalar.iter().map(|f| f.k).collect();
    assert!(steps.len() >= 3, "forks at different steps");
    let forks = lane_forks(&inputs, &prepared, force_base);
    let amp = inputs[0].params.speed_dist_amp;
    for (lane, s) in forks.iter().zip(&scalar) {
        same_fork(lane.as_deref().expect("every lane forks"), s, amp);
    }
}

#[test]
fn lane_forks_are_the_scalar_forks() {
    for force_base in [false, true] {
        check(&[], force_base);
        check(
            &[
                ("speed_dist_amp", 0.5),
                ("speed_dist_per_rev", 3.0),
                ("speed_dist_freq", 7.0),
            ],
            force_base,
        );
        check(
            &[
                ("viscous_b", 2e-3),
                ("top_load_k", 3e4),
                ("top_load_preload", 20.0),
                ("top_load_mu_r", 1e-3),
                ("theta_eng", 0.4),
            ],
            force_base,
        );
    }
}

#[test]
fn a_lane_without_a_step_before_contact_does_not_fork() {
    // contact at the first step: the scalar loop takes no fork either
    let mut inputs = recipes(&[]);
    inputs[2] = common::inputs(common::params(&[("y_contact", 0.045)]));
    let prepared = prepared(&inputs);
    let (cam, ch, l) = &prepared[2];
    assert!(!matches!(
        dispatch(&inputs[2], cam, ch, lag(l), None, true),
        Ok(Ran::Forked(_))
    ));
    let forks = lane_forks(&inputs, &prepared, false);
    assert!(forks[2].is_none());
    assert!(forks
        .iter()
        .enumerate()
        .all(|(i, f)| (i == 2) == f.is_none()));
}
