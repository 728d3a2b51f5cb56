//! The time loop: one fixed step advances both axes (reference generator, speed PIs,
//! current loops, motor torques, resistant torque, mechanics), compiled per constant
//! switch of a run; the state a run forks at before contact and resumes from.

use super::current::{lag_coeff, motor_params, CurrentLoop};
use super::events::{first_step_at, NEVER};
use super::output::{check_row, lane_bits, row_ok, summarise, ChannelSums};
use super::sine::sin1;
use super::spindle::{axes_independent, torque_path, TorquePath};
use super::vertical::VerticalAxis;
use super::{RunInputs, SimOutput, Summary, N_OUT, REF_BLOCK};
use crate::control::{PiController, PiPair};
use crate::effects::{cap_height, EffectState, Effects};
use crate::error::{CoreError, CoreResult};
use crate::pmsm::TorquePair;
use crate::tables::{CamProfile, Characteristic};
use crate::transforms::{clamp, Lane, Pair};
use std::f64::consts::TAU;
use std::time::Instant;

/// One run's time loop in the instruction set chosen for this CPU at run time
/// ([`super::dispatch::scalar_kernel`]): the same source compiled for AVX2 or the
/// baseline, the same results bit for bit.
pub(crate) fn dispatch<L: CurrentLoop>(
    inp: &RunInputs,
    cam: &CamProfile,
    charac: &Characteristic,
    cl: L,
    resume: Option<&Fork<L>>,
    fork: bool,
) -> CoreResult<Ran<L>> {
    super::dispatch::scalar_kernel(inp, cam, charac, cl, resume, fork, false)
}

/// Picks the time loop compiled for the run's constant switches (effects, speed-sensor
/// disturbance). Inlined into each kernel of [`super::dispatch::scalar_kernel`], so that
/// the loop is compiled for that kernel's instruction set.
#[inline(always)]
pub(crate) fn by_switches<L: CurrentLoop>(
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
pub(crate) fn unreachable_fork() -> CoreResult<SimOutput> {
    Err(CoreError::InvalidTable {
        name: "fork".into(),
        reason: "internal: a run forked unasked".into(),
    })
}

/// What [`run`] gives: the finished run, or (asked to fork) its state at the step before
/// contact.
pub(crate) enum Ran<L> {
    Done(SimOutput),
    Forked(Box<Fork<L>>),
}

/// Every state of the time loop after step `k`, and the rows so far: a run resumes from
/// it as if it had run those steps itself.
#[derive(Clone)]
pub(crate) struct Fork<L> {
    pub(crate) k: i64,
    pub(crate) wall_s: f64,
    pub(crate) rows: usize,
    pub(crate) data: Vec<f64>,
    pub(crate) th: Pair,
    pub(crate) om: Pair,
    pub(crate) th_at_contact: f64,
    pub(crate) om_ref: f64,
    pub(crate) tq_f1: f64,
    pub(crate) tq_f2: f64,
    pub(crate) t_trigger: f64,
    pub(crate) t_slowing: f64,
    pub(crate) tq_at_trigger: f64,
    pub(crate) k_slow: i64,
    pub(crate) next_event: i64,
    pub(crate) rotating: bool,
    pub(crate) contact: bool,
    pub(crate) slowed: bool,
    pub(crate) armed: bool,
    pub(crate) triggered: bool,
    pub(crate) target: f64,
    pub(crate) held_from: i64,
    pub(crate) released: bool,
    pub(crate) pi: PiPair,
    pub(crate) cl: L,
    pub(crate) acc: ChannelSums,
    pub(crate) until_out: usize,
    pub(crate) y_ref_blk: [f64; REF_BLOCK],
    pub(crate) ref_i: usize,
    pub(crate) dist_last: (u64, f64),
}

/// The time loop. `FX`: the general resistant torque with the effect library (see
/// [`needs_effects`]); `DIST`: the speed-sensor disturbance is on; `ENG` (without `FX`):
/// the engagement angle is the only thing that needs the general path.
///
/// `resume`: continue from a [`Fork`] of a run with the same parameters up to contact
/// (see [`simulate_group`]) instead of from the start. `fork`: stop after the step before
/// contact and return the state (only where contact comes after step 1).
#[inline(always)]
pub(crate) fn run<L: CurrentLoop, const FX: bool, const DIST: bool, const ENG: bool>(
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
    let vax = VerticalAxis::new(p, &m_vert);
    let s_screw = vax.s_screw; // [m/rad]
    let j_rot = (p.rot_j_motor + p.rot_j_head) * p.inertia_scale;
    let kt_v = vax.k_t;
    let dt_j_vert = vax.dt_j;
    let dt_j_rot = dt / j_rot;
    let neg_gravity_torque = vax.neg_gravity_torque;
    let dt_j = Pair::new(dt_j_rot, dt_j_vert);
    let kt_scale = Pair::new(p.kt_scale, 1.0);
    let pitch_per_rad = p.thread_pitch / TAU;
    let pp_v = vax.pole_pairs;
    let pp_r = m_rot.pole_pairs;
    let cam_speed = p.cam_speed;
    let (t_rot_start, t_slow, slowing_delay) = (p.t_rot_start, p.t_slow, p.slowing_delay);
    let (omega_head, omega_closure) = (p.omega_head, p.omega_closure);
    let (alpha, t_noload) = (p.alpha, p.rot_t_noload);
    // [K_t,nom, K_t,vert]: the drive torque estimate and the vertical one, from i_q.
    let kt_est = Pair::new(p.rot_kt_nominal, kt_v);
    let dist_arg = |t: f64, th_r: f64| {
        TAU * p.speed_dist_freq * t + p.speed_dist_per_rev * th_r + p.speed_dist_phase
    };
    let dist = |t: f64, th_r: f64| p.speed_dist_amp * sin1(dist_arg(t, th_r));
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
    let g_hold = vax.g_hold;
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

    // Filled row by row: the pages of rows a run does not reach (an early end, a fork)
    // are never touched.
    let mut data = super::tables_pool::table(n_rows * N_OUT);
    let mut until_out = out_every;
    // Vertical reference y_ref(Omega t) [m] of the steps ahead.
    let mut y_ref_blk = [0.0f64; REF_BLOCK];
    let mut ref_i = REF_BLOCK;
    let mut k_start = 1;
    let mut rows_before = 0;
    let mut wall_before = 0.0;
    let mut acc_resumed = None;
    if let Some(f) = resume {
        let keep = (f.rows * N_OUT).min(n_rows * N_OUT);
        data.extend_from_slice(&f.data[..keep]);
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
        if data.len() < n_rows * N_OUT {
            data.extend_from_slice(&row);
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
        let om_e_ref_v = vax.omega_e_ref(y_ref, th.vert());
        let om_meas = if DIST {
            let arg = dist_arg(k as f64 * dt, th.rot());
            if arg.to_bits() != dist_last.0 {
                dist_last = (arg.to_bits(), p.speed_dist_amp * sin1(arg));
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
            vax.neg_load_torque(f_ax)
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
        (steps_done / out_every_k) as usize + 1
    } else {
        n_rows
    };
    // As many rows as the run has; any it did not write are zeros.
    data.resize(n_rows * N_OUT, 0.0);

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
