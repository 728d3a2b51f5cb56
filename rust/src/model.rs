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

use crate::control::PiController;
use crate::effects::{cap_height, EffectState, Effects};
use crate::error::{CoreError, CoreResult};
use crate::params::Params;
use crate::pmsm::{DqStepper, PmsmParams};
use crate::tables::{CamProfile, Characteristic};
use crate::transforms::{phase_trig, rotate_small};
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

/// Scalar results of one run. NaN marks an event that did not happen.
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

/// A current loop advances the q/d currents of both axes by one step.
trait CurrentLoop {
    /// `iq_ref`, `theta_m`, `omega_m` per axis [rot, vert]; returns (i_q, i_d) per axis.
    fn step(&mut self, iq_ref: [f64; 2], theta_m: [f64; 2], omega_m: [f64; 2]) -> [(f64, f64); 2];
    fn toggles(&self) -> [u64; 2];
}

/// Ideal current loop: first-order lag, i_d = 0.
struct LagLoop {
    a: f64,
    iq: [f64; 2],
}

impl CurrentLoop for LagLoop {
    #[inline(always)]
    fn step(&mut self, iq_ref: [f64; 2], _th: [f64; 2], _om: [f64; 2]) -> [(f64, f64); 2] {
        for (iq, r) in self.iq.iter_mut().zip(iq_ref) {
            *iq += (r - *iq) * self.a;
        }
        [(self.iq[0], 0.0), (self.iq[1], 0.0)]
    }
    fn toggles(&self) -> [u64; 2] {
        [0, 0]
    }
}

/// One axis of the switching fidelity: a two-level inverter under per-phase hysteresis.
struct HysteresisAxis {
    stepper: DqStepper,
    pole_pairs: f64,
    half_band: f64,
    /// 2/3 * V_dc/2: Park of the leg voltages +-V_dc/2 (the zero sequence drops out).
    v_scale: f64,
    c: f64,
    s: f64,
    theta_e_last: f64,
    legs: [f64; 3],
    i_q: f64,
    i_d: f64,
    toggles: u64,
    k: u32,
}

impl HysteresisAxis {
    fn new(m: PmsmParams, dt: f64, band: f64, v_dc: f64, i_q0: f64) -> Self {
        Self {
            stepper: DqStepper::new(m, dt),
            pole_pairs: m.pole_pairs,
            half_band: 0.5 * band,
            v_scale: (2.0 / 3.0) * 0.5 * v_dc,
            c: 1.0,
            s: 0.0,
            theta_e_last: f64::NAN,
            legs: [1.0, -1.0, -1.0],
            i_q: i_q0,
            i_d: 0.0,
            toggles: 0,
            k: 0,
        }
    }

    #[inline(always)]
    fn step(&mut self, iq_ref: f64, theta_m: f64, omega_m: f64) -> (f64, f64) {
        let theta_e = self.pole_pairs * theta_m;
        self.k = self.k.wrapping_add(1);
        let delta = theta_e - self.theta_e_last;
        // Exact re-synchronisation periodically, and whenever the angle jumps (first step).
        if self.k & 4095 == 0 || delta.is_nan() || delta.abs() >= 0.05 {
            let (s, c) = theta_e.sin_cos();
            self.s = s;
            self.c = c;
        } else {
            let (c, s) = rotate_small(self.c, self.s, delta);
            self.c = c;
            self.s = s;
        }
        self.theta_e_last = theta_e;
        let (cs, ss) = phase_trig(self.c, self.s);
        let mut v_q = 0.0;
        let mut v_d = 0.0;
        for x in 0..3 {
            let i_x = self.i_q * cs[x] + self.i_d * ss[x];
            let err = iq_ref * cs[x] - i_x; // i_d* = 0
            let leg = if err > self.half_band {
                1.0
            } else if err < -self.half_band {
                -1.0
            } else {
                self.legs[x]
            };
            if leg != self.legs[x] {
                self.toggles += 1;
                self.legs[x] = leg;
            }
            v_q += leg * cs[x];
            v_d += leg * ss[x];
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
}

struct SwitchingLoop {
    axes: [HysteresisAxis; 2],
}

impl CurrentLoop for SwitchingLoop {
    #[inline(always)]
    fn step(&mut self, iq_ref: [f64; 2], th: [f64; 2], om: [f64; 2]) -> [(f64, f64); 2] {
        [
            self.axes[0].step(iq_ref[0], th[0], om[0]),
            self.axes[1].step(iq_ref[1], th[1], om[1]),
        ]
    }
    fn toggles(&self) -> [u64; 2] {
        [self.axes[0].toggles, self.axes[1].toggles]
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

/// Runs one simulation.
pub fn simulate(inp: &RunInputs, fidelity: Fidelity) -> CoreResult<SimOutput> {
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
    match fidelity {
        Fidelity::Averaged => {
            let a = 1.0 - (-p.dt / p.current_tau).exp();
            let lp = LagLoop {
                a,
                iq: [0.0, g_hold],
            };
            run(inp, &cam, &charac, lp)
        }
        Fidelity::Switching => {
            p.check_switching_step()?;
            let sw = SwitchingLoop {
                axes: [
                    HysteresisAxis::new(m_rot, p.dt, p.band, p.v_dc, 0.0),
                    HysteresisAxis::new(m_vert, p.dt, p.band, p.v_dc, g_hold),
                ],
            };
            run(inp, &cam, &charac, sw)
        }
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

fn run<L: CurrentLoop>(
    inp: &RunInputs,
    cam: &CamProfile,
    charac: &Characteristic,
    mut cl: L,
) -> CoreResult<SimOutput> {
    let wall = Instant::now();
    let p = &inp.params;
    let (m_rot, m_vert) = motor_params(p);
    let effects = Effects::new(p, &inp.dd_coeffs);
    let dt = p.dt;
    let n_steps = (p.t_end / dt).round() as usize;
    let out_every = ((p.out_dt / dt).round() as usize).max(1);
    let n_rows = n_steps / out_every + 1;
    let mut data = Vec::with_capacity(n_rows * N_OUT);

    // Geometry and inertias.
    let s_screw = p.vert_lead / TAU; // [m/rad]
    let j_vert = p.vert_j_motor + p.vert_mass * s_screw * s_screw;
    let j_rot = (p.rot_j_motor + p.rot_j_head) * p.inertia_scale;
    let kt_v = m_vert.k_t();
    let dt_j_vert = dt / j_vert;
    let dt_j_rot = dt / j_rot;
    let weight = p.vert_mass * p.gravity;
    let pitch_per_rad = p.thread_pitch / TAU;
    let inv_s_screw = 1.0 / s_screw;
    let pp_v = m_vert.pole_pairs;
    let pp_r = m_rot.pole_pairs;
    let kpp_v = p.vert_kpp * pp_v;
    let phi_contact = cam.first_down_crossing(p.y_contact).ok_or_else(|| {
        CoreError::invalid(
            "y_contact",
            p.y_contact,
            "the cam never descends to the contact height",
        )
    })?;
    let t_contact = phi_contact / p.cam_speed;

    // Controllers. The vertical integrator starts holding the weight.
    let g_hold = p.vert_mass * p.gravity * s_screw / kt_v;
    let mut pi_rot = PiController::new(p.rot_kp, p.rot_ki, p.rot_i_lim);
    let mut pi_vert = PiController::new(p.vert_kp, p.vert_ki, p.vert_i_lim);
    pi_vert.integ = g_hold.clamp(-p.vert_i_lim, p.vert_i_lim);

    // States.
    let mut th_v = cam.height(0.0) / s_screw; // vertical motor angle [rad]
    let mut om_v = 0.0;
    let mut th_r = 0.0; // head angle [rad]
    let mut om_r = 0.0;
    let mut th_at_contact = 0.0;
    let mut contact = false;
    let mut om_ref = 0.0;
    let mut tq_f1 = 0.0; // drive torque estimate, filtered
    let mut tq_f2 = 0.0; // after the slowing_latency filter
    let mut triggered = false;
    let mut slowed = false;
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
    let dist_on = p.speed_dist_amp != 0.0;
    let mut iq_v = g_hold;
    let mut acc = [0.0f64; 10];
    let i_runaway = 50.0 * p.rot_i_lim.max(p.vert_i_lim);
    let om_runaway = 100.0 * p.omega_head + 1000.0;

    let mut t = 0.0;
    let mut until_out = out_every;
    for k in 0..=n_steps {
        if k > 0 {
            t = k as f64 * dt;
            // --- vertical reference and controllers (cascade P -> PI -> current) ---
            let y_ref = cam.height(p.cam_speed * t);
            let om_e_ref_v = kpp_v * (y_ref * inv_s_screw - th_v);
            let iq_ref_v = pi_vert.update(om_e_ref_v - pp_v * om_v, dt);

            // --- rotational reference generator ---
            let rotating = t >= p.t_rot_start;
            if !contact && t >= t_contact {
                contact = true;
                th_at_contact = th_r;
            }
            if contact && !triggered && tq_f2 >= p.t_slow {
                triggered = true;
                t_trigger = t;
                tq_at_trigger = tq_f2;
            }
            if triggered && !slowed && t >= t_trigger + p.slowing_delay {
                slowed = true;
                t_slowing = t;
            }
            let target = if !rotating {
                0.0
            } else if slowed {
                p.omega_closure
            } else {
                p.omega_head
            };
            om_ref += (target - om_ref).clamp(-ramp_step, ramp_step);
            let om_meas = if dist_on {
                om_r + p.speed_dist_amp
                    * (TAU * p.speed_dist_freq * t
                        + p.speed_dist_per_rev * th_r
                        + p.speed_dist_phase)
                        .sin()
            } else {
                om_r
            };
            let iq_ref_r = pi_rot.update(pp_r * (om_ref - om_meas), dt);

            // --- current loops and motor torques ---
            let [(iq_r, id_r), (iq_v_new, id_v_new)] =
                cl.step([iq_ref_r, iq_ref_v], [th_r, th_v], [om_r, om_v]);
            iq_v = iq_v_new;
            let t_shaft = p.kt_scale * m_rot.torque(iq_r, id_r);
            let t_vert = m_vert.torque(iq_v, id_v_new);
            let tq_est = p.rot_kt_nominal * iq_r;
            tq_f1 += (tq_est - tq_f1) * b1;
            tq_f2 += (tq_f1 - tq_f2) * b2;

            // --- resistant torque and the head-cap compliance ---
            let y = s_screw * th_v;
            let theta_wrap = if contact { th_r - th_at_contact } else { 0.0 };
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
                omega: om_r,
                theta_wrap,
                f_theta,
                compression,
                contact,
                engaged,
                rotating,
            };
            let mut tau_res = p.alpha * f_theta + effects.spindle_torque(&es, f_ax);
            if rotating && !slowed {
                tau_res += p.rot_t_noload;
            }
            let tau_res = tau_res.max(0.0);

            // --- mechanics (semi-implicit Euler); resistive loads hold instead of reversing ---
            om_v += dt_j_vert * (t_vert + s_screw * (f_ax - weight));
            th_v += dt * om_v;
            let mut om_new = om_r + dt_j_rot * (t_shaft - tau_res);
            let load = if om_new < 0.0 {
                om_new = 0.0;
                t_shaft.clamp(0.0, tau_res)
            } else {
                tau_res
            };
            om_r = om_new;
            th_r += dt * om_r;

            let vals = [
                tq_est,
                t_shaft,
                kt_v * iq_v,
                load,
                iq_ref_r,
                iq_ref_v,
                iq_r,
                iq_v,
                f_ax,
                id_r,
            ];
            for (a, v) in acc.iter_mut().zip(vals) {
                *a += v;
            }
            until_out -= 1;
            if until_out != 0 {
                continue;
            }
            until_out = out_every;
        }
        // --- output row ---
        let n = if k == 0 { 1.0 } else { out_every as f64 };
        if k == 0 {
            acc = [0.0, 0.0, kt_v * iq_v, 0.0, 0.0, g_hold, 0.0, iq_v, 0.0, 0.0];
        }
        let y = s_screw * th_v;
        let om_meas = om_r
            + if dist_on {
                p.speed_dist_amp
                    * (TAU * p.speed_dist_freq * t
                        + p.speed_dist_per_rev * th_r
                        + p.speed_dist_phase)
                        .sin()
            } else {
                0.0
            };
        let row = [
            t,
            y,
            cam.height(p.cam_speed * t),
            s_screw * om_v,
            th_r,
            om_r,
            om_meas,
            if contact { th_r - th_at_contact } else { 0.0 },
            acc[0] / n,
            acc[1] / n,
            acc[2] / n,
            acc[3] / n,
            acc[4] / n,
            acc[5] / n,
            acc[6] / n,
            acc[7] / n,
            om_ref,
            acc[8] / n,
            acc[9] / n,
        ];
        check_row(&row, t, om_runaway, i_runaway)?;
        data.extend_from_slice(&row);
        acc = [0.0; 10];
    }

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
            steps: n_steps as f64,
            wall_time_s: 0.0,
        },
    };
    summarise(&mut out, p, t_contact);
    out.summary.wall_time_s = wall.elapsed().as_secs_f64();
    Ok(out)
}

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
        let k = ((0.01 / p.out_dt).round() as usize).clamp(1, n);
        s.closure_torque_nm = (n - k..n).map(|i| at(i, 11)).sum::<f64>() / k as f64;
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
