//! Batches of runs on all cores (rayon), several runs per core in lockstep SIMD lanes
//! ([`crate::model::lanes`]). Results keep the input order, and every run is the same
//! computation whatever the thread count, the lanes and the grouping, so outputs are
//! bit-identical.

use crate::error::{CoreError, CoreResult};
use crate::model::lanes::{lane_chunks, simulate_lanes};
use crate::model::tables_pool::recycle;
use crate::model::{
    contact_groups, simulate, simulate_group, simulate_groups_lanes, Fidelity, RunInputs,
    SimOutput, Summary, LANES,
};
use rayon::prelude::*;

/// How many runs go in lockstep: `None` (automatic: [`LANES`]), `Some(1)` (the scalar
/// path, one run at a time) or `Some(LANES)`; anything else is an error.
pub fn check_lanes(lanes: Option<usize>) -> CoreResult<usize> {
    match lanes {
        None => Ok(LANES),
        Some(1) => Ok(1),
        Some(k) if k == LANES => Ok(LANES),
        Some(k) => Err(CoreError::invalid(
            "lanes",
            k as f64,
            &format!("must be None, 1 or {LANES}"),
        )),
    }
}

/// Runs every input with `threads` worker threads (None: all cores), in lockstep lanes
/// where runs allow it ([`simulate_batch_lanes`] with `lanes = None`).
pub fn simulate_batch(
    inputs: &[RunInputs],
    fidelity: Fidelity,
    threads: Option<usize>,
) -> Vec<CoreResult<SimOutput>> {
    inputs_results(
        simulate_batch_lanes(inputs, fidelity, threads, None),
        inputs,
    )
}

/// A lanes error for the whole call becomes every run's error.
fn inputs_results<T>(
    r: CoreResult<Vec<CoreResult<T>>>,
    inputs: &[RunInputs],
) -> Vec<CoreResult<T>> {
    r.unwrap_or_else(|e| inputs.iter().map(|_| Err(e.clone())).collect())
}

/// [`simulate_batch`] with the lane count chosen ([`check_lanes`]): consecutive runs
/// that share their steps up to contact (one test at several alphas: a campaign fit's
/// profile) take those steps once and continue from the fork ([`simulate_groups_lanes`]);
/// the other runs that share a lane key (fidelity, resistant-torque path, step, output
/// interval) go in lockstep chunks of [`LANES`], the rest one at a time. Results are
/// bit-identical to `lanes = Some(1)` (but `wall_time_s`: a chunk's time loop divided
/// among its runs, and a group's shared steps in each of its runs).
pub fn simulate_batch_lanes(
    inputs: &[RunInputs],
    fidelity: Fidelity,
    threads: Option<usize>,
    lanes: Option<usize>,
) -> CoreResult<Vec<CoreResult<SimOutput>>> {
    let lanes = check_lanes(lanes)?;
    let work = || {
        if lanes == 1 {
            return inputs
                .par_iter()
                .map(|inp| simulate(inp, fidelity))
                .collect::<Vec<_>>();
        }
        grouped_lanes(inputs, fidelity, lanes, |r| r)
    };
    match rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()
    {
        Ok(pool) => Ok(pool.install(work)),
        Err(_) => Ok(inputs.iter().map(|inp| simulate(inp, fidelity)).collect()),
    }
}

/// The lanes path of a batch, each result mapped by `keep` as soon as its item is done
/// (a summary only: its table goes back to the pool for the next items): the contact
/// groups of consecutive inputs ([`contact_groups`]) of two runs or more fork once and
/// continue in lockstep, their steps up to contact taken in lockstep too, up to `lanes`
/// groups at a time ([`simulate_groups_lanes`]); groups of one run go in lockstep chunks
/// with each other ([`lane_chunks`]).
fn grouped_lanes<T: Send>(
    inputs: &[RunInputs],
    fidelity: Fidelity,
    lanes: usize,
    keep: impl Fn(CoreResult<SimOutput>) -> CoreResult<T> + Sync,
) -> Vec<CoreResult<T>> {
    enum Item {
        Groups(Vec<std::ops::Range<usize>>),
        Chunk(Vec<usize>),
    }
    let mut items: Vec<Item> = Vec::new();
    let mut singles: Vec<usize> = Vec::new();
    let mut set: Vec<std::ops::Range<usize>> = Vec::new();
    for g in contact_groups(inputs) {
        if g.len() == 1 {
            singles.push(g.start);
        } else {
            set.push(g);
            if set.len() == lanes {
                items.push(Item::Groups(std::mem::take(&mut set)));
            }
        }
    }
    if !set.is_empty() {
        items.push(Item::Groups(set));
    }
    let single_refs: Vec<&RunInputs> = singles.iter().map(|&i| &inputs[i]).collect();
    for c in lane_chunks(&single_refs, lanes) {
        items.push(Item::Chunk(c.into_iter().map(|j| singles[j]).collect()));
    }
    let done: Vec<(Vec<usize>, Vec<CoreResult<T>>)> = items
        .into_par_iter()
        .map(|item| match item {
            Item::Groups(gs) => {
                let slices: Vec<&[RunInputs]> = gs.iter().map(|g| &inputs[g.clone()]).collect();
                let rs = simulate_groups_lanes(&slices, fidelity, false);
                let idx: Vec<usize> = gs.into_iter().flatten().collect();
                (idx, rs.into_iter().flatten().map(&keep).collect())
            }
            Item::Chunk(idx) => {
                let chunk: Vec<&RunInputs> = idx.iter().map(|&i| &inputs[i]).collect();
                let rs = simulate_lanes(&chunk, fidelity, false);
                (idx, rs.into_iter().map(&keep).collect())
            }
        })
        .collect();
    let mut out: Vec<Option<CoreResult<T>>> = inputs.iter().map(|_| None).collect();
    for (idx, rs) in done {
        for (i, r) in idx.into_iter().zip(rs) {
            out[i] = Some(r);
        }
    }
    out.into_iter()
        .zip(inputs)
        .map(|(o, inp)| o.unwrap_or_else(|| keep(simulate(inp, fidelity))))
        .collect()
}

/// A run's summary; its table goes back to the pool for the next runs.
fn summary_of(out: SimOutput) -> Summary {
    recycle(out.data);
    out.summary
}

/// Runs one base input with per-run parameter overrides, summaries only.
///
/// `names` are core parameter names (see [`crate::params::PARAM_NAMES`]); `values` is
/// row-major, `n_runs` rows of `names.len()` values. Run i is `base` with its parameters
/// `names[j]` set to `values[i * names.len() + j]`: the same run as a full parameter set
/// with those values. A name the core does not know, or a `values` length other than
/// `n_runs * names.len()`, fails the whole call; a run whose parameters are out of range
/// or that diverges gives its error in its place. Results keep the row order and are
/// bit-identical whatever the thread count. Consecutive runs that differ only after
/// contact share their first steps ([`simulate_group`]); each result is still exactly
/// that of [`simulate`] (but `wall_time_s`, which includes the shared steps).
pub fn simulate_overrides(
    base: &RunInputs,
    names: &[&str],
    values: &[f64],
    n_runs: usize,
    fidelity: Fidelity,
    threads: Option<usize>,
) -> CoreResult<Vec<CoreResult<Summary>>> {
    simulate_overrides_lanes(base, names, values, n_runs, fidelity, threads, None)
}

/// [`simulate_overrides`] with the lane count chosen ([`check_lanes`]): the runs of a
/// contact group continue from its fork in lockstep chunks, and groups of one run go in
/// lockstep chunks with runs of other groups ([`simulate_groups_lanes`]). Results are
/// bit-identical to `lanes = Some(1)` (but `wall_time_s`).
pub fn simulate_overrides_lanes(
    base: &RunInputs,
    names: &[&str],
    values: &[f64],
    n_runs: usize,
    fidelity: Fidelity,
    threads: Option<usize>,
    lanes: Option<usize>,
) -> CoreResult<Vec<CoreResult<Summary>>> {
    let lanes = check_lanes(lanes)?;
    let mut probe = base.params.clone();
    for name in names {
        probe.set(name, 0.0)?;
    }
    let k = names.len();
    if n_runs.checked_mul(k) != Some(values.len()) {
        return Err(CoreError::InvalidTable {
            name: "values".into(),
            reason: format!(
                "{} values for {n_runs} runs of {k} parameters",
                values.len()
            ),
        });
    }
    let mut inputs = Vec::with_capacity(n_runs);
    for i in 0..n_runs {
        let mut inp = base.clone();
        for (name, v) in names.iter().zip(&values[i * k..(i + 1) * k]) {
            inp.params.set(name, *v)?;
        }
        inputs.push(inp);
    }
    // Runs that share their steps up to contact (a recipe's draws) run them once.
    let work = || {
        if lanes == 1 {
            return contact_groups(&inputs)
                .par_iter()
                .flat_map_iter(|g| simulate_group(&inputs[g.clone()], fidelity))
                .map(|r| r.map(summary_of))
                .collect::<Vec<_>>();
        }
        grouped_lanes(&inputs, fidelity, lanes, |r| r.map(summary_of))
    };
    Ok(
        match rayon::ThreadPoolBuilder::new()
            .num_threads(threads.unwrap_or(0))
            .build()
        {
            Ok(pool) => pool.install(work),
            Err(_) => inputs
                .iter()
                .map(|inp| simulate(inp, fidelity).map(summary_of))
                .collect(),
        },
    )
}
