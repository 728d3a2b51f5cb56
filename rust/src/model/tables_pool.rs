//! Reused row tables. A run's output table (2,001 rows of 19 channels, 300 kB for a
//! test-6 cycle) is above the allocator's mmap threshold, so a fresh one costs its page
//! faults and their zeroing; the batch calls that keep only the summaries
//! ([`crate::batch::simulate_overrides`]) hand their tables back here and the next runs
//! fill them again. A table comes back empty (its length 0): runs write every row they
//! keep, so nothing of a former run is read.

use std::sync::Mutex;

/// Tables kept at most, and the largest kept (in f64).
const KEEP: usize = 64;
const MAX_LEN: usize = 1 << 22;

static POOL: Mutex<Vec<Vec<f64>>> = Mutex::new(Vec::new());

/// An empty table with room for `cap` values: a kept one if one fits, else a new one.
pub(crate) fn table(cap: usize) -> Vec<f64> {
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(i) = pool.iter().position(|v| v.capacity() >= cap) {
        let mut v = pool.swap_remove(i);
        v.clear();
        return v;
    }
    drop(pool);
    Vec::with_capacity(cap)
}

/// Keeps a table no longer needed for the next runs.
pub(crate) fn recycle(v: Vec<f64>) {
    if v.capacity() == 0 || v.capacity() > MAX_LEN {
        return;
    }
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    if pool.len() < KEEP {
        pool.push(v);
    }
}
