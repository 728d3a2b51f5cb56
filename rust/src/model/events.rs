//! The reference generator's events (rotation start, contact, the end of the slowing
//! delay) as step indices: `t >= t_x` with t = k dt is monotone in k, so the time loop
//! tests one index instead of comparing times.

/// A step index no run reaches.
pub(crate) const NEVER: i64 = i64::MAX;

/// The first step k in [k_min, k_max] whose time k dt [s] reaches `t_x` [s] (exactly the
/// test `k as f64 * dt >= t_x` of a step), or [`NEVER`].
pub(crate) fn first_step_at(dt: f64, t_x: f64, k_min: i64, k_max: i64) -> i64 {
    let reached = |k: i64| k as f64 * dt >= t_x;
    if k_min > k_max || !reached(k_max) {
        return NEVER;
    }
    // A guess from the quotient, then exact steps down and up (k dt is monotone in k).
    let mut k = ((t_x / dt).ceil().max(k_min as f64).min(k_max as f64)) as i64;
    while k > k_min && reached(k - 1) {
        k -= 1;
    }
    while !reached(k) {
        k += 1;
    }
    k
}
