//! The dual-axis capping twin: reference generators, controllers, current loops, PMSMs,
//! mechanics and the resistant torque, integrated with a fixed step.
//!
//! Both axes share the time loop. The seed keeps them independent; they couple only
//! through the `axial_load` effect (axial force on cap and screw).
//!
//! Fidelities:
//! - `Switching`: per-phase hysteresis current control of a two-level inverter, the dq
//!   PMSM equations integrated exactly over each step (dt <= 1 us);
//! - `Averaged`: an ideal current loop, a first-order lag of time constant `current_tau`
//!   with the same current limits, and no switching (dt about 50 us).
//!
//! Speed. A step is a long chain of dependent floating-point operations through the
//! states, and the processor overlaps consecutive steps only as far as its instruction
//! window reaches, so the loop is built to be short: the two axes run side by side in
//! two-wide lanes ([`Pair`]); the loop is compiled per constant switch of a run (effects,
//! speed disturbance), so the common path carries no code for what is off; the reference
//! generator's events are step indices known in advance; and what depends on time alone
//! (the cam reference) is computed a block of steps ahead. Every operation on the
//! physics is the one of the plain formulation, in the same order, so the results are
//! bit for bit those of `capper_tune.reference`.

//!
//! The modules, by what they model:
//! - [`time_loop`]: the fixed-step loop that advances both axes, compiled per constant
//!   switch of a run, and its fork/resume state;
//! - [`spindle`]: the rotational axis: resistant torque, effects path, hold logic;
//! - [`vertical`]: the vertical axis: ball-screw geometry, inertia, gravity, position loop;
//! - [`current`]: the current loops and the inverter (ideal lag, hysteresis + dq PMSM);
//! - [`lanes`]: several runs in lockstep, the step generic over the scalar;
//! - [`dispatch`]: the lockstep kernels compiled for AVX2+FMA and the baseline, one picked
//!   at run time;
//! - [`events`]: the reference generator's events as step indices;
//! - [`output`]: the output rows, their channel means, divergence checks and the summary;
//! - [`group`]: runs that share their steps up to contact;
//! - [`tables_pool`]: output tables reused across runs;
//! - [`sine`]: the lane-wise sine of the speed-sensor disturbance.

mod current;
mod dispatch;
#[cfg(test)]
mod dispatch_tests;
mod events;
#[cfg(test)]
mod fork_tests;
mod group;
pub mod lanes;
mod output;
pub mod sine;
mod spindle;
pub(crate) mod tables_pool;
/// The integration tests' helpers (inputs, parameters, cams), for the unit tests here.
#[cfg(test)]
#[path = "../../tests/common/mod.rs"]
mod test_common;
mod time_loop;
mod vertical;

pub use crate::error::CoreError;
pub use group::{contact_groups, simulate_group, simulate_group_lanes, simulate_groups_lanes};
pub use lanes::{lane_isa, LANES};

use crate::error::CoreResult;
use crate::params::Params;
use crate::tables::{CamProfile, Characteristic};
use crate::transforms::{Lane, Pair};
use current::{motor_params, HysteresisLoop, LagLoop};
use group::finish;
use time_loop::dispatch;

/// Which current-loop model to resolve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fidelity {
    Switching,
    Averaged,
}

impl Fidelity {
    pub fn parse(s: &str) -> CoreResult<Self> {
        match s {
            "switching" => Ok(Self::Switching),
            "averaged" => Ok(Self::Averaged),
            _ => Err(CoreError::InvalidTable {
                name: "fidelity".into(),
                reason: format!("'{s}' is not one of 'switching', 'averaged'"),
            }),
        }
    }
}

/// Output channels, SI units, one row per output sample. Channels marked "mean" are
/// averaged over the output interval (as a drive's logged estimate would be).
pub const OUTPUT_NAMES: &[&str] = &[
    "time_s",                // time since cam angle 0
    "height_m",              // head height y
    "height_ref_m",          // cam reference y_ref
    "vert_speed_m_s",        // head vertical speed
    "head_angle_rad",        // head angle theta (rotor angle, direct drive)
    "head_speed_rad_s",      // head speed omega
    "head_speed_meas_rad_s", // speed sensor output, with its disturbance
    "wrap_angle_rad",        // head angle since contact
    "rot_torque_Nm",         // mean drive torque estimate K_t,nom i_q (what the drive logs)
    "rot_shaft_torque_Nm",   // mean electromagnetic torque on the shaft
    "vert_torque_Nm",        // mean vertical drive torque estimate
    "load_torque_Nm",        // mean resistant torque actually applied
    "iq_ref_rot_A",          // mean rotational i_q reference
    "iq_ref_vert_A",         // mean vertical i_q reference
    "iq_rot_A",              // mean rotational i_q
    "iq_vert_A",             // mean vertical i_q
    "rot_speed_ref_rad_s",   // rotational speed reference
    "axial_force_N",         // mean axial force of the head on the cap
    "id_rot_A",              // mean rotational i_d
];

pub(crate) const N_OUT: usize = 19;

/// Steps per block: of the vertical reference looked up ahead, and of the buffered
/// channel sums of the switching fidelity.
pub(crate) const REF_BLOCK: usize = 64;

/// Scalar results of one run. NaN marks an event that did not happen.
///
/// A run ended early (`end_after_stop_s`, see [`crate::params::Params`]) has the same
/// summary as the full run for everything of the spindle: its states are constant from
/// the end on, so every later row repeats the last (final angle, stall, stop, closure and
/// cycle times, closure torque, peak spindle torque, the events). Three fields differ:
/// `peak_vert_torque_nm` and `max_vert_error_capping_m` cover the simulated part only
/// (the lift after capping is not simulated; the vertical lane of a run is the same for
/// every alpha and engagement angle, so one full run gives it), `steps` counts the steps
/// simulated, and a divergence after the end is not seen.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub final_wrap_angle_rad: f64,
    pub closure_time_s: f64,
    pub closure_torque_nm: f64,
    pub t_contact_s: f64,
    pub t_trigger_s: f64,
    pub t_slowing_s: f64,
    pub t_stop_s: f64,
    pub cycle_time_s: f64,
    pub peak_rot_torque_nm: f64,
    pub peak_vert_torque_nm: f64,
    pub slowing_torque_at_trigger_nm: f64,
    pub max_vert_error_capping_m: f64,
    pub switching_freq_rot_hz: f64,
    pub switching_freq_vert_hz: f64,
    pub stalled: f64,
    pub steps: f64,
    pub wall_time_s: f64,
}

impl Summary {
    /// (name, value) pairs with units in the names.
    pub fn pairs(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("final_wrap_angle_rad", self.final_wrap_angle_rad),
            ("closure_time_s", self.closure_time_s),
            ("closure_torque_Nm", self.closure_torque_nm),
            ("t_contact_s", self.t_contact_s),
            ("t_trigger_s", self.t_trigger_s),
            ("t_slowing_s", self.t_slowing_s),
            ("t_stop_s", self.t_stop_s),
            ("cycle_time_s", self.cycle_time_s),
            ("peak_rot_torque_Nm", self.peak_rot_torque_nm),
            ("peak_vert_torque_Nm", self.peak_vert_torque_nm),
            (
                "slowing_torque_at_trigger_Nm",
                self.slowing_torque_at_trigger_nm,
            ),
            ("max_vert_error_capping_m", self.max_vert_error_capping_m),
            ("switching_freq_rot_hz", self.switching_freq_rot_hz),
            ("switching_freq_vert_hz", self.switching_freq_vert_hz),
            ("stalled", self.stalled),
            ("steps", self.steps),
            ("wall_time_s", self.wall_time_s),
        ]
    }
}

/// The summary's keys, in the order of [`Summary::pairs`].
pub const SUMMARY_NAMES: &[&str] = &[
    "final_wrap_angle_rad",
    "closure_time_s",
    "closure_torque_Nm",
    "t_contact_s",
    "t_trigger_s",
    "t_slowing_s",
    "t_stop_s",
    "cycle_time_s",
    "peak_rot_torque_Nm",
    "peak_vert_torque_Nm",
    "slowing_torque_at_trigger_Nm",
    "max_vert_error_capping_m",
    "switching_freq_rot_hz",
    "switching_freq_vert_hz",
    "stalled",
    "steps",
    "wall_time_s",
];

/// Result of one run: row-major output table and the summary.
#[derive(Debug, Clone)]
pub struct SimOutput {
    pub n_rows: usize,
    pub n_cols: usize,
    /// Row-major, n_rows x n_cols, columns as in [`OUTPUT_NAMES`].
    pub data: Vec<f64>,
    pub summary: Summary,
}

impl SimOutput {
    pub fn col(&self, name: &str) -> Option<Vec<f64>> {
        let j = OUTPUT_NAMES.iter().position(|n| *n == name)?;
        Some(
            (0..self.n_rows)
                .map(|i| self.data[i * self.n_cols + j])
                .collect(),
        )
    }
}

/// Everything one run needs.
#[derive(Debug, Clone)]
pub struct RunInputs {
    pub params: Params,
    /// Cam table: angle [rad] and height [m].
    pub cam_angle: Vec<f64>,
    pub cam_height: Vec<f64>,
    /// f(theta) coefficients, ascending powers of theta [rad] -> Nm.
    pub poly: Vec<f64>,
    /// `data_driven_term` coefficients, see `effects::DATA_DRIVEN_FEATURES`.
    pub dd_coeffs: Vec<f64>,
}

/// The current loop of a run's fidelity.
pub(crate) enum Loop {
    Lag(LagLoop),
    Hysteresis(Box<HysteresisLoop>),
}

/// Checks a run's inputs; its tables and current loop.
pub(crate) fn prepare(
    inp: &RunInputs,
    fidelity: Fidelity,
) -> CoreResult<(CamProfile, Characteristic, Loop)> {
    prepare_with(inp, fidelity, None)
}

/// [`prepare`], with the cam profile taken as `cam` (a clone) where the caller has built
/// it from the same cam table, bit for bit (a contact group's runs: see
/// [`group::same_until_contact`]), instead of solving its spline again. The profile is a
/// function of the table alone, so the clone is what [`CamProfile::new`] would give.
pub(crate) fn prepare_with(
    inp: &RunInputs,
    fidelity: Fidelity,
    cam: Option<&CamProfile>,
) -> CoreResult<(CamProfile, Characteristic, Loop)> {
    let p = &inp.params;
    p.validate()?;
    let (m_rot, m_vert) = motor_params(p);
    m_rot.validate("rot")?;
    m_vert.validate("vert")?;
    let cam = match cam {
        Some(c) => c.clone(),
        None => CamProfile::new(&inp.cam_angle, &inp.cam_height)?,
    };
    let charac = Characteristic::new(&inp.poly, p.poly_theta_max)?;
    if inp.dd_coeffs.len() > crate::effects::DATA_DRIVEN_FEATURES.len()
        || inp.dd_coeffs.iter().any(|c| !c.is_finite())
    {
        return Err(CoreError::InvalidTable {
            name: "dd_coeffs".into(),
            reason: "too many or non-finite coefficients".into(),
        });
    }
    let g_hold = vertical::VerticalAxis::new(p, &m_vert).g_hold;
    let cl = match fidelity {
        Fidelity::Averaged => {
            let a = 1.0 - (-p.dt / p.current_tau).exp();
            Loop::Lag(LagLoop {
                a: Pair::splat(a),
                iq: Pair::new(0.0, g_hold),
            })
        }
        Fidelity::Switching => {
            p.check_switching_step()?;
            Loop::Hysteresis(Box::new(HysteresisLoop::new(
                [m_rot, m_vert],
                p.dt,
                p.band,
                p.v_dc,
                Pair::new(0.0, g_hold),
            )))
        }
    };
    Ok((cam, charac, cl))
}

/// Runs one simulation.
pub fn simulate(inp: &RunInputs, fidelity: Fidelity) -> CoreResult<SimOutput> {
    let (cam, charac, cl) = prepare(inp, fidelity)?;
    match cl {
        Loop::Lag(cl) => finish(dispatch(inp, &cam, &charac, cl, None, false)),
        Loop::Hysteresis(cl) => finish(dispatch(inp, &cam, &charac, *cl, None, false)),
    }
}
