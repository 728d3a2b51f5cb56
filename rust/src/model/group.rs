//! Runs that share their steps up to contact: a sweep's draws of one recipe (alpha, the
//! engagement angle, the early end) take the same steps until the cap is touched, so
//! those steps run once and every run continues from a copy of that state. In a batch of
//! several recipes (averaged), those steps of up to eight recipes run in lockstep too
//! ([`simulate_groups_lanes`]), each lane stopping at its own step before contact.

use super::current::{CurrentLoop, HysteresisLoop, LagLoop};
use super::spindle::torque_path;
use super::time_loop::{dispatch, unreachable_fork, Fork, Ran};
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
        Fidelity::Averaged => match lag_loops(&prepared) {
            Some(ls) => lanes_from_fork::<super::lanes::LagLanes<_>>(
                inputs, &prepared, ls, switches, force_base,
            )
            .unwrap_or_else(alone),
            None => alone(),
        },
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
    let (cam, charac, _) = &prepared[0];
    let first = loops.first()?.clone();
    let f = match dispatch(&inputs[0], cam, charac, first, None, true) {
        Ok(Ran::Forked(f)) => f,
        _ => return None,
    };
    Some(from_fork::<L>(
        inputs, prepared, &loops, &f, switches, force_base,
    ))
}

/// Every input of a group from the group's fork `f`, in lockstep chunks of
/// [`super::LANES`], each chunk a task of its own.
fn from_fork<L>(
    inputs: &[RunInputs],
    prepared: &[Prepared],
    loops: &[L::Scalar],
    f: &Fork<L::Scalar>,
    switches: (u8, bool),
    force_base: bool,
) -> Vec<CoreResult<SimOutput>>
where
    L: super::lanes::LaneLoop<super::lanes::LaneF64>,
    L::Scalar: CurrentLoop + Send + Sync,
{
    use rayon::prelude::*;
    let cam = &prepared[0].0; // the group's one profile (its runs share the cam table)
    let idx: Vec<usize> = (0..inputs.len()).collect();
    idx.par_chunks(super::LANES)
        .flat_map_iter(|c| {
            let runs = c
                .iter()
                .map(|&i| super::lanes::LaneRun {
                    inp: &inputs[i],
                    cam,
                    charac: &prepared[i].1,
                    cl: loops[i].clone(),
                })
                .collect();
            super::lanes::kernel::<L>(runs, Some(f), None, switches, force_base)
        })
        .collect()
}

/// A run's tables and current loop ([`prepare_with`]).
type Prepared = (CamProfile, Characteristic, Loop);

/// The runs' averaged current loops (None if any is a switching one).
fn lag_loops(prepared: &[Prepared]) -> Option<Vec<LagLoop>> {
    prepared
        .iter()
        .map(|(_, _, l)| match l {
            Loop::Lag(l) => Some(l.clone()),
            Loop::Hysteresis(_) => None,
        })
        .collect()
}

/// Several contact groups of averaged runs (a sweep batch's recipes, each with its
/// draws), each result exactly that of [`simulate`] (but `wall_time_s`): the steps up to
/// contact of the groups' first runs in lockstep chunks of up to [`super::LANES`] (the
/// prefix of each group once, as [`simulate_group_lanes`] takes it, but several groups
/// per instruction), then each group's runs from its own fork in lockstep chunks.
/// A group that does not qualify, or whose first run has no step before contact to fork
/// at, goes through [`simulate_group_lanes`]. Switching runs fork on the scalar path.
pub fn simulate_groups_lanes(
    groups: &[&[RunInputs]],
    fidelity: Fidelity,
    force_base: bool,
) -> Vec<Vec<CoreResult<SimOutput>>> {
    use super::lanes::{kernel, lane_chunks, lane_key, Forks, LagLanes, LaneF64, LaneRun};
    use rayon::prelude::*;
    let mut out: Vec<Option<Vec<CoreResult<SimOutput>>>> = groups.iter().map(|_| None).collect();
    // The groups that fork in lanes: their tables (one cam spline a group) and loops.
    let mut ready: Vec<(usize, Vec<Prepared>, Vec<LagLoop>)> = Vec::new();
    if fidelity == Fidelity::Averaged {
        for (gi, g) in groups.iter().enumerate() {
            if g.len() < 2
                || lane_key(&g[0]).is_none()
                || !g[1..].iter().all(|b| same_until_contact(&g[0], b))
            {
                continue;
            }
            let mut prepared: Vec<Prepared> = Vec::with_capacity(g.len());
            for inp in g.iter() {
                match prepare_with(inp, fidelity, prepared.first().map(|x| &x.0)) {
                    Ok(x) => prepared.push(x),
                    Err(_) => break,
                }
            }
            match lag_loops(&prepared) {
                Some(ls) if prepared.len() == g.len() => ready.push((gi, prepared, ls)),
                _ => {}
            }
        }
    }
    let firsts: Vec<&RunInputs> = ready.iter().map(|(gi, _, _)| &groups[*gi][0]).collect();
    for chunk in lane_chunks(&firsts, super::LANES) {
        let Some(key) = lane_key(firsts[chunk[0]]) else {
            continue;
        };
        let switches = (key.0, key.1);
        let runs: Vec<LaneRun<'_, LagLoop>> = chunk
            .iter()
            .map(|&j| {
                let (gi, prepared, loops) = &ready[j];
                LaneRun {
                    inp: &groups[*gi][0],
                    cam: &prepared[0].0,
                    charac: &prepared[0].1,
                    cl: loops[0].clone(),
                }
            })
            .collect();
        let mut forks: Forks<LagLoop> = Vec::new();
        kernel::<LagLanes<LaneF64>>(runs, None, Some(&mut forks), switches, force_base);
        // Each group from its fork, the groups and their lockstep chunks as tasks of
        // their own (the thread pool balances them).
        let done: Vec<(usize, Vec<CoreResult<SimOutput>>)> = chunk
            .iter()
            .zip(forks)
            .filter_map(|(&j, fork)| fork.map(|f| (j, f))) // none: the group's own path
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|(j, f)| {
                let (gi, prepared, loops) = &ready[j];
                let rs = from_fork::<LagLanes<LaneF64>>(
                    groups[*gi],
                    prepared,
                    loops,
                    &f,
                    switches,
                    force_base,
                );
                (*gi, rs)
            })
            .collect();
        for (gi, rs) in done {
            out[gi] = Some(rs);
        }
    }
    out.into_iter()
        .zip(groups)
        .map(|(o, g)| o.unwrap_or_else(|| simulate_group_lanes(g, fidelity, force_base)))
        .collect()
}
