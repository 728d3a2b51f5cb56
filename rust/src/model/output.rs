//! Output rows: the sums behind the channel means, the divergence checks on each row,
//! and the summary's event times and metrics computed from the finished table.

use super::{SimOutput, N_OUT, OUTPUT_NAMES, REF_BLOCK};
use crate::error::{CoreError, CoreResult};
use crate::params::Params;
use crate::transforms::Pair;

/// Sums of the mean channels over an output interval, as five pairs: [drive torque
/// estimate, vertical torque estimate], [shaft torque, load torque], the i_q references,
/// the i_q, and [axial force, rotational i_d], each added in step order.
///
/// Buffered (`push(.., true)`, a constant per time loop): the step only stores its values
/// in a block buffer, folded into the sums when the block fills or a row is due (the same
/// additions in the same order). That keeps the sums out of the registers of the
/// switching step, which needs them all for its dependency chains; the smaller averaged
/// step adds directly.
#[derive(Clone)]
pub(crate) struct ChannelSums {
    sum: [Pair; 5],
    buf: [[Pair; 5]; REF_BLOCK],
    len: usize,
}

impl ChannelSums {
    pub(crate) fn new(sum: [Pair; 5]) -> Self {
        Self {
            sum,
            buf: [[Pair::ZERO; 5]; REF_BLOCK],
            len: 0,
        }
    }

    #[inline(always)]
    pub(crate) fn push(&mut self, v: [Pair; 5], buffered: bool) {
        if buffered {
            self.buf[self.len] = v;
            self.len += 1;
            if self.len == REF_BLOCK {
                self.fold();
            }
        } else {
            Self::add(&mut self.sum, &v);
        }
    }

    #[inline(always)]
    fn add(sum: &mut [Pair; 5], v: &[Pair; 5]) {
        for (s, x) in sum.iter_mut().zip(v) {
            *s = *s + *x;
        }
    }

    #[inline(always)]
    fn fold(&mut self) {
        for v in &self.buf[..self.len] {
            Self::add(&mut self.sum, v);
        }
        self.len = 0;
    }

    /// The sums so far, the buffered values folded in (the same additions in order).
    pub(crate) fn folded(&self) -> [Pair; 5] {
        let mut sum = self.sum;
        for v in &self.buf[..self.len] {
            Self::add(&mut sum, v);
        }
        sum
    }

    /// The sums so far; restarts them at zero.
    #[inline(always)]
    pub(crate) fn take(&mut self) -> [Pair; 5] {
        self.fold();
        std::mem::replace(&mut self.sum, [Pair::ZERO; 5])
    }
}

/// The bits of the spindle lane's states, for an exact comparison.
#[inline(always)]
pub(crate) fn lane_bits(x: [f64; 7]) -> [u64; 7] {
    x.map(f64::to_bits)
}

/// The row is finite and inside the runaway limits of [`check_row`] (the fast test).
#[inline(always)]
pub(crate) fn row_ok(row: &[f64; N_OUT], om_max: f64, i_max: f64) -> bool {
    // x * 0 is 0 for finite x and NaN otherwise; the sum is NaN if any value is.
    let probe: f64 = row.iter().map(|v| v * 0.0).sum();
    probe == 0.0
        && row[5].abs() <= om_max
        && row[14].abs() <= i_max
        && row[15].abs() <= i_max
        && row[1].abs() <= 10.0
}

#[cold]
pub(crate) fn check_row(row: &[f64; N_OUT], t: f64, om_max: f64, i_max: f64) -> CoreResult<()> {
    for (j, v) in row.iter().enumerate() {
        if !v.is_finite() {
            return Err(CoreError::Diverged {
                t,
                signal: OUTPUT_NAMES[j].into(),
                value: *v,
            });
        }
    }
    let limits = [(5, om_max), (14, i_max), (15, i_max), (1, 10.0)];
    for (j, lim) in limits {
        if row[j].abs() > lim {
            return Err(CoreError::Diverged {
                t,
                signal: OUTPUT_NAMES[j].into(),
                value: row[j],
            });
        }
    }
    Ok(())
}

/// Event times and scalar metrics from the output table (the same definitions the
/// Python metrics apply to measured traces).
pub(crate) fn summarise(out: &mut SimOutput, p: &Params, t_contact: f64) {
    let n = out.n_rows;
    let c = out.n_cols;
    let at = |i: usize, j: usize| out.data[i * c + j];
    let wrap_final = at(n - 1, 7);
    let s = &mut out.summary;
    s.final_wrap_angle_rad = wrap_final;
    // Stopped: the wrap angle moved less than 0.1 deg over the last 20 ms.
    let tail = ((0.02 / p.out_dt).round() as usize).clamp(1, n - 1);
    s.stalled = if (wrap_final - at(n - 1 - tail, 7)).abs() < 0.1f64.to_radians() {
        1.0
    } else {
        0.0
    };
    // Stop time: first time the wrap angle reaches final - 0.5 deg (angle is monotone).
    if s.stalled > 0.0 {
        let thr = wrap_final - 0.5f64.to_radians();
        for i in 1..n {
            if at(i, 0) >= t_contact && at(i, 7) >= thr {
                let (a, b) = (at(i - 1, 7), at(i, 7));
                let w = if b > a {
                    ((thr - a) / (b - a)).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                s.t_stop_s = at(i - 1, 0) + w * (at(i, 0) - at(i - 1, 0));
                break;
            }
        }
        s.closure_time_s = s.t_stop_s - s.t_slowing_s;
        s.cycle_time_s = s.t_stop_s - p.t_rot_start;
        // Closure torque: the plateau of the resistant torque on the held head, the mean
        // over 10 ms from 20 ms after the stop while the drive still drives it (after a
        // switch-off the load relaxes); as measured on the machine's stall plateau. A row
        // counts only if the head was held over its whole interval (speed exactly 0 at
        // both ends): a row's means straddling the moment of the hold mix the moving load
        // alpha f(theta) with the held one.
        let t0 = s.t_stop_s + 0.02;
        let plateau: Vec<f64> = (1..n)
            .filter(|&i| {
                at(i, 0) >= t0
                    && at(i, 0) < t0 + 0.01
                    && at(i, 12) != 0.0
                    && at(i, 5) == 0.0
                    && at(i - 1, 5) == 0.0
            })
            .map(|i| at(i, 11))
            .collect();
        s.closure_torque_nm = if plateau.is_empty() {
            // too short a hold: the peak held load
            (0..n)
                .filter(|&i| at(i, 0) >= s.t_stop_s)
                .map(|i| at(i, 11))
                .fold(f64::NEG_INFINITY, f64::max)
        } else {
            plateau.iter().sum::<f64>() / plateau.len() as f64
        };
    }
    let mut t_bottom = f64::INFINITY;
    let mut y_min = f64::INFINITY;
    for i in 0..n {
        s.peak_rot_torque_nm = s.peak_rot_torque_nm.max(at(i, 8).abs());
        s.peak_vert_torque_nm = s.peak_vert_torque_nm.max(at(i, 10).abs());
        if at(i, 2) < y_min - 1e-9 {
            y_min = at(i, 2);
            t_bottom = at(i, 0);
        }
    }
    for i in 0..n {
        let t = at(i, 0);
        if t >= t_contact && t <= t_bottom {
            s.max_vert_error_capping_m =
                s.max_vert_error_capping_m.max((at(i, 1) - at(i, 2)).abs());
        }
    }
}
