//! Batches of runs on all cores (rayon). Results keep the input order, and every run is
//! the same computation whatever the thread count, so outputs are bit-identical.

use crate::error::{CoreError, CoreResult};
use crate::model::{
    contact_groups, simulate, simulate_group, Fidelity, RunInputs, SimOutput, Summary,
};
use rayon::prelude::*;

/// Runs every input with `threads` worker threads (None: all cores).
pub fn simulate_batch(
    inputs: &[RunInputs],
    fidelity: Fidelity,
    threads: Option<usize>,
) -> Vec<CoreResult<SimOutput>> {
    let work = || {
        inputs
            .par_iter()
            .map(|inp| simulate(inp, fidelity))
            .collect::<Vec<_>>()
    };
    match rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()
    {
        Ok(pool) => pool.install(work),
        Err(_) => inputs.iter().map(|inp| simulate(inp, fidelity)).collect(),
    }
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
    let groups = contact_groups(&inputs);
    let work = || {
        groups
            .par_iter()
            .flat_map_iter(|g| simulate_group(&inputs[g.clone()], fidelity))
            .map(|r| r.map(|out| out.summary))
            .collect::<Vec<_>>()
    };
    Ok(
        match rayon::ThreadPoolBuilder::new()
            .num_threads(threads.unwrap_or(0))
            .build()
        {
            Ok(pool) => pool.install(work),
            Err(_) => inputs
                .iter()
                .map(|inp| simulate(inp, fidelity).map(|out| out.summary))
                .collect(),
        },
    )
}
