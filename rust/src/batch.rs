//! Batches of runs on all cores (rayon). Results keep the input order, and every run is
//! the same computation whatever the thread count, so outputs are bit-identical.

use crate::error::CoreResult;
use crate::model::{simulate, Fidelity, RunInputs, SimOutput};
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
