//! The dual-axis capping twin: reference generators, controllers, current loops, PMSMs,
//! mechanics and the resistant torque, integrated with a fixed step.
//!
//! Both axes share the time loop. The seed keeps them independent; they couple only
//! through the `top_load_friction` effect (axial force on cap and screw).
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

use crate::control::{PiController, PiPair};
use crate::effects::{cap_height, EffectState, Effects};
use crate::error::{CoreError, CoreResult};
use crate::params::Params;
use crate::pmsm::{DqPair, DqStepper, PmsmParams, TorquePair};
use crate::tables::{CamProfile, Characteristic};
use crate::transforms::{clamp, phase_trig, rotate_small, Lane, Mask, Pair};
use std::f64::consts::TAU;
use std::time::Instant;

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

const N_OUT: usize = 19;

/// Steps per block: of the vertical reference looked up ahead, and of the buffered
/// channel sums of the switching fidelity.
const REF_BLOCK: usize = 64;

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

/// A current loop advances the q/d currents of both axes by one step, lanes
/// [rotational, vertical].
trait CurrentLoop: Clone {
    /// i_d is identically zero (the torque is K_t i_q, and the i_d mean is 0).
    const ZERO_ID: bool;
    /// Given i_q,ref [A], the rotor angles theta_m [rad] and speeds omega_m [rad/s],
    /// returns (i_q, i_d) [A].
    fn step(&mut self, iq_ref: Pair, theta_m: Pair, omega_m: Pair) -> (Pair, Pair);
    /// Leg toggles so far per axis.
    fn toggles(&self) -> [u64; 2];
    /// The loop's state can become constant (a fixed point of the step), which the early
    /// end (`end_after_stop_s`) needs; the hysteresis loop keeps switching.
    const SETTLES: bool;
    /// The rotational lane's state (compared step to step by the early end).
    fn rot_state(&self) -> f64;
}

/// Ideal current loop: first-order lag i_q += (i_q,ref - i_q) a, a = 1 - exp(-dt/tau);
/// i_d = 0.
#[derive(Clone)]
struct LagLoop {
    a: Pair,
    iq: Pair,
}

impl CurrentLoop for LagLoop {
    const ZERO_ID: bool = true;
    #[inline(always)]
    fn step(&mut self, iq_ref: Pair, _th: Pair, _om: Pair) -> (Pair, Pair) {
        self.iq = self.iq + (iq_ref - self.iq) * self.a;
        (self.iq, Pair::ZERO)
    }
    fn toggles(&self) -> [u64; 2] {
        [0, 0]
    }
    const SETTLES: bool = true;
    #[inline(always)]
    fn rot_state(&self) -> f64 {
        self.iq.rot()
    }
}

/// The switching fidelity for both axes: two-level inverters under per-phase hysteresis
/// (band/2 per phase, i_d* = 0), Park of the leg voltages, and the exact-exponential dq
/// step, lanes [rotational, vertical].
#[derive(Clone)]
struct HysteresisLoop {
    stepper: DqPair,
    pole_pairs: Pair,
    /// band/2 [A].
    half_band: Pair,
    /// -band/2 [A].
    neg_half_band: Pair,
    /// 2/3 * V_dc/2: Park of the leg voltages +-V_dc/2 (the zero sequence drops out).
    v_scale: Pair,
    /// (cos, sin) theta_e.
    c: Pair,
    s: Pair,
    theta_e_last: Pair,
    /// Leg states per phase: the mask is set where the leg sits at -V_dc/2.
    legs: [Mask; 3],
    i_q: Pair,
    i_d: Pair,
    /// Toggle counts per axis, as wrapping sums of the (all-ones = -1) change masks.
    neg_toggles: [u64; 2],
    k: u32,
}

impl HysteresisLoop {
    fn new(m: [PmsmParams; 2], dt: f64, band: f64, v_dc: f64, i_q0: Pair) -> Self {
        let v_scale = (2.0 / 3.0) * 0.5 * v_dc;
        let (up, down) = (Mask::NONE, Mask([!0, !0]));
        Self {
            stepper: DqPair::new(&DqStepper::new(m[0], dt), &DqStepper::new(m[1], dt)),
            pole_pairs: Pair::new(m[0].pole_pairs, m[1].pole_pairs),
            half_band: Pair::splat(0.5 * band),
            neg_half_band: Pair::splat(-(0.5 * band)),
            v_scale: Pair::splat(v_scale),
            c: Pair::splat(1.0),
            s: Pair::ZERO,
            theta_e_last: Pair::splat(f64::NAN),
            legs: [up, down, down],
            i_q: i_q0,
            i_d: Pair::ZERO,
            neg_toggles: [0, 0],
            k: 0,
        }
    }

    /// The phasor (cos, sin) theta_e: rotated by the step's small angle, and exactly
    /// re-synchronised periodically and whenever the angle jumps (the first step).
    #[inline(always)]
    fn advance_phasor(&mut self, theta_e: Pair) {
        self.k = self.k.wrapping_add(1);
        let delta = theta_e - self.theta_e_last;
        // !(|delta| < 0.05): a jump, or NaN on the first step.
        let jump = delta.abs().lt(Pair::splat(0.05)).xor(Mask([!0, !0]));
        if self.k & 4095 == 0 || jump.any() {
            for x in 0..2 {
                if self.k & 4095 == 0 || jump.lane(x) {
                    let (s, c) = theta_e.0[x].sin_cos();
                    self.s.0[x] = s;
                    self.c.0[x] = c;
                } else {
                    let (c, s) = rotate_small(self.c.0[x], self.s.0[x], delta.0[x]);
                    self.c.0[x] = c;
                    self.s.0[x] = s;
                }
            }
        } else {
            (self.c, self.s) = rotate_small(self.c, self.s, delta);
        }
        self.theta_e_last = theta_e;
    }
}

impl CurrentLoop for HysteresisLoop {
    const ZERO_ID: bool = false;
    #[inline(always)]
    fn step(&mut self, iq_ref: Pair, theta_m: Pair, omega_m: Pair) -> (Pair, Pair) {
        self.advance_phasor(self.pole_pairs * theta_m);
        let (cs, ss) = phase_trig(self.c, self.s);
        // Per phase x: the error i_x* - i_x against the band picks the leg (above band/2:
        // +V_dc/2, below -band/2: -V_dc/2, else hold); Park of the legs,
        // v = sum_x leg_x (cos, sin)_x, accumulates in phase order.
        let mut v_q = Pair::ZERO;
        let mut v_d = Pair::ZERO;
        for x in 0..3 {
            let i_x = self.i_q * cs[x] + self.i_d * ss[x];
            let err = iq_ref * cs[x] - i_x;
            let old = self.legs[x];
            let leg = old
                .and_not(err.gt(self.half_band))
                .or(err.lt(self.neg_half_band));
            let changed = leg.xor(old);
            for (n, c) in self.neg_toggles.iter_mut().zip(changed.0) {
                *n = n.wrapping_add(c);
            }
            self.legs[x] = leg;
            // The sums start from the first term (0 + y == y).
            if x == 0 {
                v_q = cs[x].flip(leg);
                v_d = ss[x].flip(leg);
            } else {
                v_q = v_q + cs[x].flip(leg);
                v_d = v_d + ss[x].flip(leg);
            }
        }
        let (iq, id) = self.stepper.step(
            self.i_q,
            self.i_d,
            v_q * self.v_scale,
            v_d * self.v_scale,
            self.pole_pairs * omega_m,
        );
        self.i_q = iq;
        self.i_d = id;
        (iq, id)
    }
    fn toggles(&self) -> [u64; 2] {
        self.neg_toggles.map(|n| n.wrapping_neg())
    }
    const SETTLES: bool = false;
    fn rot_state(&self) -> f64 {
        f64::NAN
    }
}

fn motor_params(p: &Params) -> (PmsmParams, PmsmParams) {
    (
        PmsmParams {
            pole_pairs: p.rot_pole_pairs,
            r: p.rot_r,
            l_d: p.rot_l_d,
            l_q: p.rot_l_q,
            lambda: p.rot_lambda,
        },
        PmsmParams {
            pole_pairs: p.vert_pole_pairs,
            r: p.vert_r,
            l_d: p.vert_l_d,
            l_q: p.vert_l_q,
            lambda: p.vert_lambda,
        },
    )
}

/// The current loop of a run's fidelity.
enum Loop {
    Lag(LagLoop),
    Hysteresis(Box<HysteresisLoop>),
}

/// Checks a run's inputs; its tables and current loop.
fn prepare(inp: &RunInputs, fidelity: Fidelity) -> CoreResult<(CamProfile, Characteristic, Loop)> {
    let p = &inp.params;
    p.validate()?;
    let (m_rot, m_vert) = motor_params(p);
    m_rot.validate("rot")?;
    m_vert.validate("vert")?;
    let cam = CamProfile::new(&inp.cam_angle, &inp.cam_height)?;
    let charac = Characteristic::new(&inp.poly, p.poly_theta_max)?;
    if inp.dd_coeffs.len() > crate::effects::DATA_DRIVEN_FEATURES.len()
        || inp.dd_coeffs.iter().any(|c| !c.is_finite())
    {
        return Err(CoreError::InvalidTable {
            name: "dd_coeffs".into(),
            reason: "too many or non-finite coefficients".into(),
        });
    }
    let s_screw = p.vert_lead / TAU;
    let g_hold = p.vert_mass * p.gravity * s_screw / m_vert.k_t();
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

/// The parameters a group of runs (see [`simulate_group`]) may differ in: read before
/// contact only where the result does not depend on them (alpha times a characteristic
/// of exactly 0, the engagement angle in a cap height and an axial force that are the
/// contact height and 0 before contact, the early end that cannot come before contact).
fn same_until_contact(a: &RunInputs, b: &RunInputs) -> bool {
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
    let mut prepared = Vec::with_capacity(inputs.len());
    for inp in inputs {
        match prepare(inp, fidelity) {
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
fn group_from_fork<L: CurrentLoop + Send + Sync>(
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
fn finish<L>(r: CoreResult<Ran<L>>) -> CoreResult<SimOutput> {
    match r? {
        Ran::Done(out) => Ok(out),
        Ran::Forked(_) => unreachable_fork(),
    }
}

#[inline(always)]
fn lag_coeff(dt: f64, tau: f64) -> f64 {
    if tau <= 0.0 {
        1.0
    } else {
        1.0 - (-dt / tau).exp()
    }
}

/// Whether a run needs the general resistant-torque path: any effect of the library on,
/// an engagement angle, or a torque-constant scale. Off (the common case, every fit's
/// base model), the time loop is compiled without that code: the axial force and the
/// effect torques are exact zeros there, theta - 0 is theta and 1 * T is T, so both paths
/// give the same values.
fn needs_effects(p: &Params, effects: &Effects) -> bool {
    !effects.all_off() || p.theta_eng != 0.0 || p.kt_scale != 1.0
}

/// The resistant-torque path of a run: `Plain` (see [`needs_effects`]), `Engagement`
/// (the general path's values where an engagement angle is all it needs: a sweep's
/// draws), or `General`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TorquePath {
    Plain,
    Engagement,
    General,
}

fn torque_path(p: &Params, effects: &Effects) -> TorquePath {
    if !needs_effects(p, effects) {
        TorquePath::Plain
    } else if effects.all_off() && p.kt_scale == 1.0 {
        TorquePath::Engagement
    } else {
        TorquePath::General
    }
}

/// Whether the two axes are independent of each other: no axial force (top_load_friction
/// off: the force is 0 + 0 x compression = 0) and no data-driven term on the compression
/// (which reads the head height). Then the spindle's lane never reads the vertical one,
/// and the vertical lane never reads the spindle's.
fn axes_independent(p: &Params, dd_coeffs: &[f64]) -> bool {
    let i_comp = crate::effects::DATA_DRIVEN_FEATURES.len() - 1;
    p.top_load_k == 0.0
        && p.top_load_preload == 0.0
        && dd_coeffs.get(i_comp).is_none_or(|c| *c == 0.0)
}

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
struct ChannelSums {
    sum: [Pair; 5],
    buf: [[Pair; 5]; REF_BLOCK],
    len: usize,
}

impl ChannelSums {
    fn new(sum: [Pair; 5]) -> Self {
        Self {
            sum,
            buf: [[Pair::ZERO; 5]; REF_BLOCK],
            len: 0,
        }
    }

    #[inline(always)]
    fn push(&mut self, v: [Pair; 5], buffered: bool) {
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

    /// The sums so far; restarts them at zero.
    #[inline(always)]
    fn take(&mut self) -> [Pair; 5] {
        self.fold();
        std::mem::replace(&mut self.sum, [Pair::ZERO; 5])
    }
}

/// Picks the time loop compiled for the run's constant switches (effects, speed-sensor
/// disturbance).
fn dispatch<L: CurrentLoop>(
    inp: &RunInputs,
    cam: &CamProfile,
    charac: &Characteristic,
    cl: L,
    resume: Option<&Fork<L>>,
    fork: bool,
) -> CoreResult<Ran<L>> {
    let p = &inp.params;
    let effects = Effects::new(p, &inp.dd_coeffs);
    let dist = p.speed_dist_amp != 0.0;
    use TorquePath::{Engagement, General, Plain};
    match (torque_path(p, &effects), dist) {
        (Plain, false) => {
            run::<L, false, false, false>(inp, cam, charac, &effects, cl, resume, fork)
        }
        (Plain, true) => run::<L, false, true, false>(inp, cam, charac, &effects, cl, resume, fork),
        (Engagement, false) => {
            run::<L, false, false, true>(inp, cam, charac, &effects, cl, resume, fork)
        }
        (Engagement, true) => {
            run::<L, false, true, true>(inp, cam, charac, &effects, cl, resume, fork)
        }
        (General, false) => {
            run::<L, true, false, false>(inp, cam, charac, &effects, cl, resume, fork)
        }
        (General, true) => {
            run::<L, true, true, false>(inp, cam, charac, &effects, cl, resume, fork)
        }
    }
}

/// A run asked not to fork never returns a fork; as an error rather than a panic.
#[cold]
fn unreachable_fork() -> CoreResult<SimOutput> {
    Err(CoreError::InvalidTable {
        name: "fork".into(),
        reason: "internal: a run forked unasked".into(),
    })
}

/// What [`run`] gives: the finished run, or (asked to fork) its state at the step before
/// contact.
enum Ran<L> {
    Done(SimOutput),
    Forked(Box<Fork<L>>),
}

/// Every state of the time loop after step `k`, and the rows so far: a run resumes from
/// it as if it had run those steps itself.
#[derive(Clone)]
struct Fork<L> {
    k: i64,
    wall_s: f64,
    rows: usize,
    data: Vec<f64>,
    th: Pair,
    om: Pair,
    th_at_contact: f64,
    om_ref: f64,
    tq_f1: f64,
    tq_f2: f64,
    t_trigger: f64,
    t_slowing: f64,
    tq_at_trigger: f64,
    k_slow: i64,
    next_event: i64,
    rotating: bool,
    contact: bool,
    slowed: bool,
    armed: bool,
    triggered: bool,
    target: f64,
    held_from: i64,
    released: bool,
    pi: PiPair,
    cl: L,
    acc: ChannelSums,
    until_out: usize,
    y_ref_blk: [f64; REF_BLOCK],
    ref_i: usize,
    dist_last: (u64, f64),
}

/// The time loop. `FX`: the general resistant torque with the effect library (see
/// [`needs_effects`]); `DIST`: the speed-sensor disturbance is on; `ENG` (without `FX`):
/// the engagement angle is the only thing that needs the general path.
///
/// `resume`: continue from a [`Fork`] of a run with the same parameters up to contact
/// (see [`simulate_group`]) instead of from the start. `fork`: stop after the step before
/// contact and return the state (only where contact comes after step 1).
fn run<L: CurrentLoop, const FX: bool, const DIST: bool, const ENG: bool>(
    inp: &RunInputs,
    cam: &CamProfile,
    charac: &Characteristic,
    effects: &Effects,
    mut cl: L,
    resume: Option<&Fork<L>>,
    fork: bool,
) -> CoreResult<Ran<L>> {
    let wall = Instant::now();
    let p = &inp.params;
    let (m_rot, m_vert) = motor_params(p);
    let torque = TorquePair::new(&m_rot, &m_vert);
    let dt = p.dt;
    let n_steps = (p.t_end / dt).round() as usize;
    let out_every = ((p.out_dt / dt).round() as usize).max(1);
    let n_rows = n_steps / out_every + 1;

    // Geometry and inertias.
    let s_screw = p.vert_lead / TAU; // [m/rad]
    let j_vert = p.vert_j_motor + p.vert_mass * s_screw * s_screw;
    let j_rot = (p.rot_j_motor + p.rot_j_head) * p.inertia_scale;
    let kt_v = m_vert.k_t();
    let dt_j_vert = dt / j_vert;
    let dt_j_rot = dt / j_rot;
    let weight = p.vert_mass * p.gravity;
    // Screw torque of gravity alone, s (0 - m g) [Nm], sign turned: the vertical load
    // without effects.
    let neg_gravity_torque = -(s_screw * (0.0 - weight));
    let dt_j = Pair::new(dt_j_rot, dt_j_vert);
    let kt_scale = Pair::new(p.kt_scale, 1.0);
    let pitch_per_rad = p.thread_pitch / TAU;
    let inv_s_screw = 1.0 / s_screw;
    let pp_v = m_vert.pole_pairs;
    let pp_r = m_rot.pole_pairs;
    let kpp_v = p.vert_kpp * pp_v;
    let cam_speed = p.cam_speed;
    let (t_rot_start, t_slow, slowing_delay) = (p.t_rot_start, p.t_slow, p.slowing_delay);
    let (omega_head, omega_closure) = (p.omega_head, p.omega_closure);
    let (alpha, t_noload) = (p.alpha, p.rot_t_noload);
    // [K_t,nom, K_t,vert]: the drive torque estimate and the vertical one, from i_q.
    let kt_est = Pair::new(p.rot_kt_nominal, kt_v);
    let dist_arg = |t: f64, th_r: f64| {
        TAU * p.speed_dist_freq * t + p.speed_dist_per_rev * th_r + p.speed_dist_phase
    };
    let dist = |t: f64, th_r: f64| p.speed_dist_amp * dist_arg(t, th_r).sin();
    // The step's disturbance: the sine of the last argument is kept, and taken again
    // when the argument repeats bit for bit (a held or not yet turning head under an
    // angle-periodic disturbance), the same value without the sine on the step's chain.
    let mut dist_last = (f64::NAN.to_bits(), 0.0f64);
    let phi_contact = cam.first_down_crossing(p.y_contact).ok_or_else(|| {
        CoreError::invalid(
            "y_contact",
            p.y_contact,
            "the cam never descends to the contact height",
        )
    })?;
    let t_contact = phi_contact / cam_speed;

    // Controllers. The vertical integrator starts holding the weight.
    let g_hold = p.vert_mass * p.gravity * s_screw / kt_v;
    let pi_rot = PiController::new(p.rot_kp, p.rot_ki, p.rot_i_lim);
    let mut pi_vert = PiController::new(p.vert_kp, p.vert_ki, p.vert_i_lim);
    pi_vert.integ = clamp(g_hold, -p.vert_i_lim, p.vert_i_lim);
    let mut pi = PiPair::new(&pi_rot, &pi_vert);
    let dt2 = Pair::splat(dt);

    // States. Angles [rad] and speeds [rad/s]: [head angle, vertical motor angle].
    let mut th = Pair::new(0.0, cam.height(0.0) / s_screw);
    let mut om = Pair::ZERO;
    let mut th_at_contact = 0.0;
    let mut om_ref = 0.0;
    let mut tq_f1 = 0.0; // drive torque estimate, filtered
    let mut tq_f2 = 0.0; // after the slowing_latency filter
    let mut t_trigger = f64::NAN;
    let mut t_slowing = f64::NAN;
    let mut tq_at_trigger = f64::NAN;
    let b1 = lag_coeff(dt, p.torque_filter);
    let b2 = lag_coeff(dt, p.slowing_filter);
    let ramp_step = if p.rot_ref_ramp > 0.0 {
        p.rot_ref_ramp * dt
    } else {
        f64::INFINITY
    };
    let i_runaway = 50.0 * p.rot_i_lim.max(p.vert_i_lim);
    let om_runaway = 100.0 * p.omega_head + 1000.0;

    // The reference generator's events happen at steps known in advance (rotation start,
    // contact: `t >= t_x` with t = k dt is monotone in k) or fixed when the trigger fires
    // (the end of the slowing delay), so the step tests one index instead of comparing
    // times. Between events the flags and the speed target are constants.
    let n = n_steps as i64;
    let k_rot = first_step_at(dt, t_rot_start, 1, n);
    let k_contact = first_step_at(dt, t_contact, 1, n);
    let mut k_slow = NEVER;
    let mut next_event = k_rot.min(k_contact);
    let mut rotating = false;
    let mut contact = false;
    let mut slowed = false;
    // Contact made, trigger not yet fired: the filtered torque estimate is watched.
    let mut armed = false;
    let mut triggered = false;
    let mut target = 0.0;
    // Drive switch-off after the stall: steps the head must stay held, the step the hold
    // began, and whether the drive is off.
    let release_steps = if p.stall_release > 0.0 {
        ((p.stall_release / dt).ceil() as i64).max(1)
    } else {
        NEVER
    };
    let mut held_from = NEVER;
    let mut released = false;

    // Early end (`end_after_stop_s`). The spindle lane is a fixed map of its own states
    // when nothing else enters it: no event pending, no speed disturbance that reads the
    // time (one with speed_dist_freq = 0 reads the head angle alone: TAU 0 t = 0; after a
    // switch-off the controller it enters is off), the axes independent (so the vertical
    // lane's motion does not enter), and a current loop that settles. Once one step
    // leaves every state of that lane bit for bit unchanged, it never changes again: the
    // rows from then on repeat, and the run ends `end_after_stop_s` later, on a row. The
    // test runs on the steps that end a row only: it compares the states with those of
    // the step before.
    //
    // A drive switch-off still pending (`stall_release`) changes nothing the summary
    // reads. It comes to a head held for the whole delay, so with the motor torque at
    // most the resistant torque; after it the current reference is 0, so i_q, the motor
    // torques and the held load decay monotonically (in magnitude, keeping their sign)
    // from their settled values while the head stays held: the angle stays, the plateau
    // takes no row with a zero current reference, and no later row exceeds the settled
    // ones that the peaks and the closure torque's fallback (the peak held load) saw.
    let early_steps = (p.end_after_stop_s / dt).ceil();
    let dist_in_time = DIST && p.speed_dist_freq != 0.0;
    let early = p.end_after_stop_s > 0.0
        && L::SETTLES
        && axes_independent(p, &inp.dd_coeffs)
        && early_steps < n as f64;
    let early_steps = if early { early_steps as i64 } else { NEVER };
    let out_every_k = out_every as i64;
    // The step the run ends on (a row), once the lane has settled.
    let mut k_end = NEVER;
    let mut settled_from = [0u64; 7];
    let mut steps_done = n;

    let mut data = vec![0.0; n_rows * N_OUT];
    let mut until_out = out_every;
    // Vertical reference y_ref(Omega t) [m] of the steps ahead.
    let mut y_ref_blk = [0.0f64; REF_BLOCK];
    let mut ref_i = REF_BLOCK;
    let mut k_start = 1;
    let mut rows_before = 0;
    let mut wall_before = 0.0;
    let mut acc_resumed = None;
    if let Some(f) = resume {
        let keep = (f.rows * N_OUT).min(data.len());
        data[..keep].copy_from_slice(&f.data[..keep]);
        (k_start, rows_before, wall_before) = (f.k + 1, f.rows, f.wall_s);
        (th, om, th_at_contact, om_ref, tq_f1, tq_f2) =
            (f.th, f.om, f.th_at_contact, f.om_ref, f.tq_f1, f.tq_f2);
        (t_trigger, t_slowing, tq_at_trigger, k_slow, next_event) = (
            f.t_trigger,
            f.t_slowing,
            f.tq_at_trigger,
            f.k_slow,
            f.next_event,
        );
        (rotating, contact, slowed, armed, triggered, target) = (
            f.rotating,
            f.contact,
            f.slowed,
            f.armed,
            f.triggered,
            f.target,
        );
        (held_from, released, pi, cl) = (f.held_from, f.released, f.pi, f.cl.clone());
        (until_out, y_ref_blk, ref_i, dist_last) = (f.until_out, f.y_ref_blk, f.ref_i, f.dist_last);
        acc_resumed = Some(f.acc.clone());
    }
    let k_fork = if fork && k_contact != NEVER && k_contact > 1 {
        k_contact - 1
    } else {
        NEVER
    };
    let mut rows = data.chunks_exact_mut(N_OUT);
    if rows_before > 0 {
        rows.nth(rows_before - 1);
    }
    // The first row (k = 0) shows the initial state.
    let mut acc = ChannelSums::new([
        Pair::new(0.0, kt_v * g_hold),
        Pair::ZERO,
        Pair::new(0.0, g_hold),
        Pair::new(0.0, g_hold),
        Pair::ZERO,
    ]);
    // One output row at step k: the states now, the channel means over the interval.
    let mut emit = |k: i64,
                    n_avg: f64,
                    sums: [Pair; 5],
                    th: Pair,
                    om: Pair,
                    y_ref: f64,
                    wrap: f64,
                    om_ref: f64| {
        let t = k as f64 * dt;
        let [s_est, s_tl, s_ref, s_iq, s_fd] = sums;
        let om_meas = om.rot() + if DIST { dist(t, th.rot()) } else { 0.0 };
        let row = [
            t,
            s_screw * th.vert(),
            y_ref,
            s_screw * om.vert(),
            th.rot(),
            om.rot(),
            om_meas,
            wrap,
            s_est.rot() / n_avg,
            s_tl.rot() / n_avg,
            s_est.vert() / n_avg,
            s_tl.vert() / n_avg,
            s_ref.rot() / n_avg,
            s_ref.vert() / n_avg,
            s_iq.rot() / n_avg,
            s_iq.vert() / n_avg,
            om_ref,
            s_fd.rot() / n_avg,
            s_fd.vert() / n_avg,
        ];
        if !row_ok(&row, om_runaway, i_runaway) {
            check_row(&row, t, om_runaway, i_runaway)?;
        }
        if let Some(dst) = rows.next() {
            dst.copy_from_slice(&row);
        }
        Ok::<(), CoreError>(())
    };
    if let Some(a) = acc_resumed {
        acc = a;
    } else {
        emit(0, 1.0, acc.take(), th, om, cam.height(0.0), 0.0, om_ref)?;
    }
    let mut rows_done = rows_before + usize::from(resume.is_none());

    // Every state of the spindle lane, bit for bit (the early end's settledness test).
    macro_rules! spindle_bits {
        () => {
            lane_bits([
                om_ref,
                pi.integ.rot(),
                cl.rot_state(),
                th.rot(),
                om.rot(),
                tq_f1,
                tq_f2,
            ])
        };
    }
    for k in k_start..=n {
        if early && k_end == NEVER && until_out == 1 {
            settled_from = spindle_bits!();
        }
        // --- rotational reference generator: events ---
        if k == next_event {
            if k == k_rot {
                rotating = true;
            }
            if k == k_contact {
                contact = true;
                th_at_contact = th.rot();
                armed = !triggered;
            }
            if k == k_slow {
                slowed = true;
                t_slowing = k as f64 * dt;
            }
            next_event = [k_rot, k_contact, k_slow]
                .into_iter()
                .filter(|&e| e > k)
                .min()
                .unwrap_or(NEVER);
            target = if !rotating {
                0.0
            } else if slowed {
                omega_closure
            } else {
                omega_head
            };
        }
        if armed && tq_f2 >= t_slow {
            armed = false;
            triggered = true;
            t_trigger = k as f64 * dt;
            tq_at_trigger = tq_f2;
            k_slow = first_step_at(dt, t_trigger + slowing_delay, k, n);
            if k_slow == k {
                slowed = true;
                t_slowing = t_trigger;
                if rotating {
                    target = omega_closure;
                }
            } else {
                next_event = next_event.min(k_slow);
            }
        }
        om_ref += clamp(target - om_ref, -ramp_step, ramp_step);

        // --- vertical reference and position loop (cascade P -> PI -> current) ---
        // The reference depends on t alone: it is looked up for a block of steps ahead, a
        // loop of independent lookups, so the spline is off the step's chain.
        if ref_i == REF_BLOCK {
            for (j, r) in y_ref_blk.iter_mut().enumerate() {
                *r = cam.height(cam_speed * ((k + j as i64) as f64 * dt));
            }
            ref_i = 0;
        }
        let y_ref = y_ref_blk[ref_i];
        ref_i += 1;
        let om_e_ref_v = kpp_v * (y_ref * inv_s_screw - th.vert());
        let om_meas = if DIST {
            let arg = dist_arg(k as f64 * dt, th.rot());
            if arg.to_bits() != dist_last.0 {
                dist_last = (arg.to_bits(), p.speed_dist_amp * arg.sin());
            }
            om.rot() + dist_last.1
        } else {
            om.rot()
        };

        // --- speed PIs (electrical speed errors) -> i_q references ---
        let iq_ref = pi.update(
            Pair::new(pp_r * (om_ref - om_meas), om_e_ref_v - pp_v * om.vert()),
            dt2,
        );
        let iq_ref = if released {
            // The spindle drive is off: no current reference, no integrator state.
            pi.integ.0[0] = 0.0;
            Pair::new(0.0, iq_ref.vert())
        } else {
            iq_ref
        };

        // --- current loops and motor torques ---
        let (iq, id) = cl.step(iq_ref, th, om);
        let tq = if L::ZERO_ID {
            torque.at_zero_id(iq)
        } else {
            torque.torque(iq, id)
        };
        // [shaft torque, vertical motor torque] [Nm].
        let tq = if FX { kt_scale * tq } else { tq };
        let t_shaft = tq.rot();
        // [drive torque estimate K_t,nom i_q, vertical estimate] [Nm].
        let est = kt_est * iq;
        if !triggered {
            // Only the trigger reads the filtered estimate.
            tq_f1 += (est.rot() - tq_f1) * b1;
            tq_f2 += (tq_f1 - tq_f2) * b2;
        }

        // --- resistant torque and the head-cap compliance ---
        let (tau_res, f_ax) = if FX {
            let y = s_screw * th.vert();
            let theta_wrap = if contact {
                th.rot() - th_at_contact
            } else {
                0.0
            };
            let f_theta = if contact {
                charac.eval(theta_wrap - p.theta_eng)
            } else {
                0.0
            };
            let compression =
                (cap_height(p.y_contact, pitch_per_rad, theta_wrap, p.theta_eng) - y).max(0.0);
            let f_ax = effects.axial_force(compression, contact);
            let engaged = contact && theta_wrap >= p.theta_eng;
            let es = EffectState {
                omega: om.rot(),
                theta_wrap,
                f_theta,
                compression,
                contact,
                engaged,
                rotating,
            };
            let mut tau_res = alpha * f_theta + effects.spindle_torque(&es, f_ax);
            if rotating && !slowed {
                tau_res += t_noload;
            }
            (tau_res.max(0.0), f_ax)
        } else {
            // No effects: the axial force and the effect torques are zero, and
            // theta_eng = 0. `ENG`: an engagement angle, and the general path's values
            // otherwise: its effect torque is exactly +0 (0 + 0 omega, 0 x 0 with the
            // effects off), added as it adds it; its axial force is 0 + 0 x compression =
            // 0, so the vertical load is the one of gravity alone; 1 x T is T.
            let f_theta = if contact {
                let wrap = th.rot() - th_at_contact;
                charac.eval(if ENG { wrap - p.theta_eng } else { wrap })
            } else {
                0.0
            };
            let mut tau_res = if ENG {
                alpha * f_theta + 0.0
            } else {
                alpha * f_theta
            };
            if rotating && !slowed {
                tau_res += t_noload;
            }
            (tau_res.max(0.0), 0.0)
        };

        // --- mechanics (semi-implicit Euler); resistive loads hold instead of reversing ---
        // Load torques [rot, vert]: the resistant torque, and the screw torque of gravity
        // and the axial force with its sign turned (t + x == t - (-x)).
        let load_v = if FX {
            -(s_screw * (f_ax - weight))
        } else {
            neg_gravity_torque
        };
        let mut om_new = om + dt_j * (tq - Pair::new(tau_res, load_v));
        let load = if om_new.rot() < 0.0 {
            om_new.0[0] = 0.0;
            clamp(t_shaft, 0.0, tau_res)
        } else {
            tau_res
        };
        om = om_new;
        th = th + dt2 * om;
        if slowed && !released && release_steps != NEVER {
            if om.rot() == 0.0 {
                if held_from == NEVER {
                    held_from = k;
                } else if k - held_from >= release_steps {
                    released = true;
                    target = 0.0;
                    om_ref = 0.0;
                }
            } else {
                held_from = NEVER;
            }
        }

        acc.push(
            [
                est,
                Pair::new(t_shaft, load),
                iq_ref,
                iq,
                // Zero without effects in the averaged fidelity: 0 + 0 = 0, nothing to add.
                if FX || !L::ZERO_ID {
                    Pair::new(f_ax, id.rot())
                } else {
                    Pair::ZERO
                },
            ],
            !L::ZERO_ID,
        );
        until_out -= 1;
        if until_out == 0 {
            until_out = out_every;
            let wrap = if contact {
                th.rot() - th_at_contact
            } else {
                0.0
            };
            emit(k, out_every as f64, acc.take(), th, om, y_ref, wrap, om_ref)?;
            rows_done += 1;
            if early {
                if k == k_end {
                    steps_done = k;
                    break;
                }
                if k_end == NEVER
                    && next_event == NEVER
                    && (!dist_in_time || released)
                    && spindle_bits!() == settled_from
                {
                    // The first row at least `end_after_stop_s` on (at most the last step).
                    let k_e = k.saturating_add(early_steps);
                    k_end = k_e
                        .div_euclid(out_every_k)
                        .saturating_add(i64::from(k_e.rem_euclid(out_every_k) != 0))
                        .saturating_mul(out_every_k)
                        .min(n);
                }
            }
        }
        if k == k_fork {
            let mut kept = data;
            kept.truncate(rows_done * N_OUT);
            return Ok(Ran::Forked(Box::new(Fork {
                k,
                wall_s: wall_before + wall.elapsed().as_secs_f64(),
                rows: rows_done,
                data: kept,
                th,
                om,
                th_at_contact,
                om_ref,
                tq_f1,
                tq_f2,
                t_trigger,
                t_slowing,
                tq_at_trigger,
                k_slow,
                next_event,
                rotating,
                contact,
                slowed,
                armed,
                triggered,
                target,
                held_from,
                released,
                pi,
                cl,
                acc,
                until_out,
                y_ref_blk,
                ref_i,
                dist_last,
            })));
        }
    }
    // An early end keeps the rows up to its last one.
    let n_rows = if steps_done < n {
        let rows = (steps_done / out_every_k) as usize + 1;
        data.truncate(rows * N_OUT);
        rows
    } else {
        n_rows
    };

    let toggles = cl.toggles();
    let mut out = SimOutput {
        n_rows,
        n_cols: N_OUT,
        data,
        summary: Summary {
            final_wrap_angle_rad: f64::NAN,
            closure_time_s: f64::NAN,
            closure_torque_nm: f64::NAN,
            t_contact_s: t_contact,
            t_trigger_s: t_trigger,
            t_slowing_s: t_slowing,
            t_stop_s: f64::NAN,
            cycle_time_s: f64::NAN,
            peak_rot_torque_nm: 0.0,
            peak_vert_torque_nm: 0.0,
            slowing_torque_at_trigger_nm: tq_at_trigger,
            max_vert_error_capping_m: 0.0,
            switching_freq_rot_hz: toggles[0] as f64 / (6.0 * p.t_end),
            switching_freq_vert_hz: toggles[1] as f64 / (6.0 * p.t_end),
            stalled: 0.0,
            steps: steps_done as f64,
            wall_time_s: 0.0,
        },
    };
    summarise(&mut out, p, t_contact);
    out.summary.wall_time_s = wall_before + wall.elapsed().as_secs_f64();
    Ok(Ran::Done(out))
}

/// The bits of the spindle lane's states, for an exact comparison.
#[inline(always)]
fn lane_bits(x: [f64; 7]) -> [u64; 7] {
    x.map(f64::to_bits)
}

/// A step index no run reaches.
const NEVER: i64 = i64::MAX;

/// The first step k in [k_min, k_max] whose time k dt [s] reaches `t_x` [s] (exactly the
/// test `k as f64 * dt >= t_x` of a step), or [`NEVER`].
fn first_step_at(dt: f64, t_x: f64, k_min: i64, k_max: i64) -> i64 {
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

/// The row is finite and inside the runaway limits of [`check_row`] (the fast test).
#[inline(always)]
fn row_ok(row: &[f64; N_OUT], om_max: f64, i_max: f64) -> bool {
    // x * 0 is 0 for finite x and NaN otherwise; the sum is NaN if any value is.
    let probe: f64 = row.iter().map(|v| v * 0.0).sum();
    probe == 0.0
        && row[5].abs() <= om_max
        && row[14].abs() <= i_max
        && row[15].abs() <= i_max
        && row[1].abs() <= 10.0
}

#[cold]
fn check_row(row: &[f64; N_OUT], t: f64, om_max: f64, i_max: f64) -> CoreResult<()> {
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
fn summarise(out: &mut SimOutput, p: &Params, t_contact: f64) {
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
