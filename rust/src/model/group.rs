//! Runs that share their steps up to contact: a sweep's draws of one recipe (alpha, the
//! engagement angle, the early end) take the same steps until the cap is touched, so
//! those steps run once and every run continues from a copy of that state.

use super::current::{CurrentLoop, HysteresisLoop, LagLoop};
use super::spindle::torque_path;
use super::time_loop::{dispatch, unreachable_fork, Ran};
use super::{prepare_with, simulate, Fidelity, Loop, RunInputs, SimOutput};
use crate::effects::Effects;
use crate::error::CoreResult;
use crate::tables::{CamProfile, Characteristic};

/// The parameters a group of runs (see [`simulate_group`]) may differ in: read before
/// contact only where the result does not depend on them (alpha times a characteristic
/// of exactly 0, the engagement angle in a cap height and an axial force that are the
/// contact height and 0 before contact, the early end that cannot come before contact).
pub(crate) fn same_until_contact(a: &RunInputs, b: &RunInputs) -> bool {
    let mut pb = b.params.clone();
    pb.alpha = a.params.alpha;
    pb.theta_eng = a.params.theta_eng;
    pb.end_after_stop_s = a.params.end_after_stop_s;
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    pb.bits() == a.params.bits()
        && bits(&a.cam_angle) == bits(&b.cam_angle)
        && bits(&a.cam_height) == bits(&b.cam_height)
        && bits(&a.poly) == bits(&b.poly)
        && bits(&a.dd_coeffs) == bits(&b.dd_coeffs)
        && a.params.alpha > 0.0
        && b.params.alpha > 0.0
        && torque_path(&a.params, &Effects::new(&a.params, &a.dd_coeffs))
            == torque_path(&b.params, &Effects::new(&b.params, &b.dd_coeffs))
}

/// Splits inputs into runs of consecutive inputs that [`simulate_group`] runs from one
/// fork (each range starts with an input the next ones share their steps to contact with).
pub fn contact_groups(inputs: &[RunInputs]) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..=inputs.len() {
        if i == inputs.len() || !same_until_contact(&inputs[start], &inputs[i]) {
            out.push(start..i);
            start = i;
        }
    }
    out
}

/// Runs a group of inputs, each exactly as [`simulate`] runs it.
///
/// Runs that differ only in the parameters of [`same_until_contact`] (a sweep's draws
/// of one recipe: alpha, the engagement angle, the early end) take the same steps up to
/// contact, bit for bit: those steps run once, and every run continues from a copy of
/// that state and of the rows so far. A run's `wall_time_s` includes the shared steps.
/// Inputs that do not qualify, or fail their checks, run alone.
pub fn simulate_group(inputs: &[RunInputs], fidelity: Fidelity) -> Vec<CoreResult<SimOutput>> {
    let alone = || inputs.iter().map(|i| simulate(i, fidelity)).collect();
    if inputs.len() < 2
        || !inputs[1..]
            .iter()
            .all(|b| same_until_contact(&inputs[0], b))
    {
        return alone();
    }
    // One cam spline for the group (only the first run's profile is used below).
    let mut prepared: Vec<(CamProfile, Characteristic, Loop)> = Vec::with_capacity(inputs.len());
    for inp in inputs {
        match prepare_with(inp, fidelity, prepared.first().map(|x| &x.0)) {
            Ok(x) => prepared.push(x),
            Err(_) => return alone(),
        }
    }
    let mut it = prepared.into_iter();
    let Some((cam, charac, l0)) = it.next() else {
        return alone();
    };
    let (cam, charac) = (&cam, &charac);
    let loops: Vec<Loop> = std::iter::once(l0).chain(it.map(|(_, _, l)| l)).collect();
    match fidelity {
        Fidelity::Averaged => {
            let ls: Option<Vec<LagLoop>> = loops
                .into_iter()
                .map(|l| match l {
                    Loop::Lag(l) => Some(l),
                    Loop::Hysteresis(_) => None,
                })
                .collect();
            match ls {
                Some(ls) => group_from_fork(inputs, cam, charac, ls).unwrap_or_else(alone),
                None => alone(),
            }
        }
        Fidelity::Switching => {
            let ls: Option<Vec<HysteresisLoop>> = loops
                .into_iter()
                .map(|l| match l {
                    Loop::Hysteresis(l) => Some(*l),
                    Loop::Lag(_) => None,
                })
                .collect();
            match ls {
                Some(ls) => group_from_fork(inputs, cam, charac, ls).unwrap_or_else(alone),
                None => alone(),
            }
        }
    }
}

/// The first input up to contact, then every input from its fork; None if the first run
/// has no step before contact to fork at (or stopped before it).
pub(crate) fn group_from_fork<L: CurrentLoop + Send + Sync>(
    inputs: &[RunInputs],
    cam: &CamProfile,
    charac: &Characteristic,
    loops: Vec<L>,
) -> Option<Vec<CoreResult<SimOutput>>> {
    use rayon::prelude::*;
    let first = loops.first()?.clone();
    let f = match dispatch(&inputs[0], cam, charac, first, None, true) {
        Ok(Ran::Forked(f)) => f,
        _ => return None,
    };
    Some(
        inputs
            .par_iter()
            .zip(loops)
            .map(|(inp, cl)| finish(dispatch(inp, cam, charac, cl, Some(&f), false)))
            .collect(),
    )
}

/// The finished run of a run not asked to fork.
pub(crate) fn finish<L>(r: CoreResult<Ran<L>>) -> CoreResult<SimOutput> {
    match r? {
        Ran::Done(out) => Ok(out),
        Ran::Forked(_) => unreachable_fork(),
    }
}

/// [`simulate_group`] with the runs after the shared fork in lockstep chunks of
/// [`super::LANES`] (`force_base`: the baseline kernel whatever the CPU). Each result is
/// exactly that of [`simulate`] (but `wall_time_s`).
pub fn simulate_group_lanes(
    inputs: &[RunInputs],
    fidelity: Fidelity,
    force_base: bool,
) -> Vec<CoreResult<SimOutput>> {
    let refs: Vec<&RunInputs> = inputs.iter().collect();
    let alone = || -> Vec<CoreResult<SimOutput>> {
        super::lanes::lane_chunks(&refs, super::LANES)
            .into_iter()
            .flat_map(|c| {
                let chunk: Vec<&RunInputs> = c.iter().map(|&i| refs[i]).collect();
                super::lanes::simulate_lanes(&chunk, fidelity, force_base)
                    .into_iter()
                    .zip(c)
            })
            .fold(
                inputs.iter().map(|_| None).collect::<Vec<_>>(),
                |mut acc, (r, i)| {
                    acc[i] = Some(r);
                    acc
                },
            )
            .into_iter()
            .zip(inputs)
            .map(|(o, inp)| o.unwrap_or_else(|| simulate(inp, fidelity)))
            .collect()
    };
    if inputs.len() < 2
        || super::lanes::lane_key(&inputs[0]).is_none()
        || !inputs[1..]
            .iter()
            .all(|b| same_until_contact(&inputs[0], b))
    {
        return alone();
    }
    // One cam spline for the group: its runs share the cam table bit for bit.
    let mut prepared: Vec<(CamProfile, Characteristic, Loop)> = Vec::with_capacity(inputs.len());
    for inp in inputs {
        match prepare_with(inp, fidelity, prepared.first().map(|x| &x.0)) {
            Ok(x) => prepared.push(x),
            Err(_) => return alone(),
        }
    }
    let switches = super::lanes::lane_key(&inputs[0])
        .map_or((super::dispatch::PATH_PLAIN, false), |k| (k.0, k.1));
    match fidelity {
        Fidelity::Averaged => {
            let ls: Option<Vec<LagLoop>> = prepared
                .iter()
                .map(|(_, _, l)| match l {
                    Loop::Lag(l) => Some(l.clone()),
                    Loop::Hysteresis(_) => None,
                })
                .collect();
            match ls {
                Some(ls) => lanes_from_fork::<super::lanes::LagLanes<_>>(
                    inputs, &prepared, ls, switches, force_base,
                )
                .unwrap_or_else(alone),
                None => alone(),
            }
        }
        Fidelity::Switching => {
            let ls: Option<Vec<HysteresisLoop>> = prepared
                .iter()
                .map(|(_, _, l)| match l {
                    Loop::Hysteresis(l) => Some((**l).clone()),
                    Loop::Lag(_) => None,
                })
                .collect();
            match ls {
                Some(ls) => lanes_from_fork::<super::lanes::HystLanes<_>>(
                    inputs, &prepared, ls, switches, force_base,
                )
                .unwrap_or_else(alone),
                None => alone(),
            }
        }
    }
}

/// The first input up to contact, then every input from its fork in lockstep chunks;
/// None if the first run has no step before contact to fork at.
fn lanes_from_fork<L>(
    inputs: &[RunInputs],
    prepared: &[(CamProfile, Characteristic, Loop)],
    loops: Vec<L::Scalar>,
    switches: (u8, bool),
    force_base: bool,
) -> Option<Vec<CoreResult<SimOutput>>>
where
    L: super::lanes::LaneLoop<super::lanes::LaneF64>,
    L::Scalar: CurrentLoop + Send + Sync,
{
    use rayon::prelude::*;
    let (cam, charac, _) = &prepared[0];
    let first = loops.first()?.clone();
    let f = match dispatch(&inputs[0], cam, charac, first, None, true) {
        Ok(Ran::Forked(f)) => f,
        _ => return None,
    };
    let idx: Vec<usize> = (0..inputs.len()).collect();
    Some(
        idx.par_chunks(super::LANES)
            .flat_map_iter(|c| {
                let runs = c
                    .iter()
                    .map(|&i| super::lanes::LaneRun {
                        inp: &inputs[i],
                        cam, // the group's one profile (its runs share the cam table)
                        charac: &prepared[i].1,
                        cl: loops[i].clone(),
                    })
                    .collect();
                super::lanes::kernel::<L>(runs, Some(&f), switches, force_base)
            })
            .collect(),
    )
}
