//! Several runs in lockstep: lane i of every state is run i. The step is written once,
//! generic over the scalar `T` (simba's `SimdRealField` with `f64` elements): `f64` runs
//! one run, [`LaneF64`] eight. Where a run branches (events, the trigger, the hold, the
//! drive switch-off, the early end, the end of a run) a per-lane mask or a per-lane
//! scalar pass decides; every arithmetic operation on the physics is the one of
//! [`super::time_loop::run`], in the same order, without fused multiply-adds; every
//! transcendental is the same scalar libm call per lane (the disturbance's sine the same
//! polynomial, [`super::sine`]), and the tables (cam,
//! characteristic) are evaluated per lane or, shared by all lanes, in their scalar
//! operations lane-wise. So each lane's results are bit for bit those of the run alone,
//! whatever it shares its lanes with ([`simulate_generic_f64`] runs the same code at
//! `T = f64`).
//!
//! Covered: both fidelities, the plain and the engagement-angle resistant-torque paths,
//! the general path (`FX`: the effect library's axial force through the head-cap
//! compliance, its spindle torques, the thread's speed weakening, each switch a per-lane
//! mask, each sine or exponential the scalar libm call per lane; the torque-constant and
//! inertia scales),
//! the drive switch-off, the early end, resuming from a shared fork, taking each lane's
//! fork before its contact (averaged: several recipes' shared steps at once), the speed-sensor
//! disturbance (its sine the polynomial one of [`super::sine`], all lanes at once, in the
//! operations the scalar loop takes it in). Runs with a data-driven term run alone
//! ([`lane_key`] is `None`).
//!
//! Which compiled copy of the step runs (AVX2+FMA or the baseline) is chosen at run time
//! in [`super::dispatch`].

use super::current::{lag_coeff, motor_params, HysteresisLoop, LagLoop};
pub(crate) use super::dispatch::kernel;
use super::dispatch::{by_switches, PATH_ENG, PATH_FX, PATH_PLAIN};
pub use super::dispatch::{lane_isa, LaneF64, LANES};
use super::events::{first_step_at, NEVER};
use super::output::{check_row, row_ok, summarise, ChannelSums};
use super::sine::{sin1, sin_lanes};
use super::spindle::{axes_independent, torque_path, TorquePath};
use super::time_loop::Fork;
use super::vertical::VerticalAxis;
use super::{prepare, simulate, Fidelity, Loop, RunInputs, SimOutput, Summary, N_OUT, REF_BLOCK};
use crate::control::{PiController, PiPair};
use crate::effects::Effects;
use crate::error::{CoreError, CoreResult};
use crate::params::Params;
use crate::pmsm::{DqLanes, TorquePair};
use crate::tables::{CamProfile, Characteristic};
use crate::transforms::{clamp, park_matrix, rotate_small, Lane, Pair};
use nalgebra::{Scalar, SimdBool, SimdRealField, SimdValue, Vector2, Vector3};
use std::f64::consts::TAU;
use std::time::Instant;

/// The scalar of the lockstep step: f64 lanes with IEEE-exact lane-wise arithmetic.
pub(crate) trait Real: SimdRealField<Element = f64> + Scalar + Lane + Copy {}
impl<T: SimdRealField<Element = f64> + Scalar + Lane + Copy> Real for T {}

/// What runs must share to run in lockstep: the torque path ([`PATH_PLAIN`],
/// [`PATH_ENG`]: the engagement angle, [`PATH_FX`]: the effect library), whether the
/// speed-sensor disturbance is on (`dist`), the step and the output interval. `None`: the
/// run runs alone (a data-driven term).
pub(crate) type LaneKey = (u8, bool, u64, u64);

/// The [`LaneKey`] of a run, if it can run in lockstep.
pub(crate) fn lane_key(inp: &RunInputs) -> Option<LaneKey> {
    let p = &inp.params;
    let dist = p.speed_dist_amp != 0.0;
    let path = match torque_path(p, &Effects::new(p, &inp.dd_coeffs)) {
        TorquePath::Plain => PATH_PLAIN,
        TorquePath::Engagement => PATH_ENG,
        // The data-driven term's ten features stay on the scalar path.
        TorquePath::General if inp.dd_coeffs.iter().any(|c| *c != 0.0) => return None,
        TorquePath::General => PATH_FX,
    };
    let out_every = ((p.out_dt / p.dt).round() as usize).max(1) as u64;
    Some((path, dist, p.dt.to_bits(), out_every))
}

/// A SIMD value whose lane i is `f(i)` for i < n (lanes from n on repeat lane n - 1).
#[inline(always)]
pub(crate) fn gather<T: Real>(n: usize, f: impl Fn(usize) -> f64) -> T {
    let mut v = <T as SimdValue>::splat(f(n - 1));
    for i in 0..n.min(T::LANES) {
        v.replace(i, f(i));
    }
    v
}

/// `f64::max(x, y)` for y = +0 lane for lane, as a compare and a blend (no lane
/// extraction on the step's chain): x where x > 0, else +0, so NaN gives 0 as
/// `f64::max` does. The one case `f64::max` leaves open, x = -0, gives +0; the scalar
/// path's maximum gives the same on this platform (`max0_is_f64_max` checks it), and the
/// resistant torque it clamps is never -0 anyway (alpha f(theta) with alpha > 0 and
/// f(theta) >= 0, plus a positive no-load torque or +0).
#[inline(always)]
fn max0<T: Real>(x: T) -> T {
    let zero = T::zero();
    x.select(x.simd_gt(zero), zero)
}

/// [`clamp`] lane for lane: NaN passes through.
#[inline(always)]
fn clamp_lanes<T: Real>(x: T, lo: T, hi: T) -> T {
    let x = lo.select(x.simd_lt(lo), x);
    hi.select(x.simd_gt(hi), x)
}

/// [`Characteristic::eval`] over lanes that share one characteristic, in its operations:
/// 0 for theta <= 0, Horner from the highest coefficient up to theta_max, the tangent
/// line beyond, each branch's `f64::max(.., 0)` lane for lane.
struct CharLanes<T> {
    /// Coefficients, highest first, splatted.
    rev: Vec<T>,
    theta_max: T,
    f_max: T,
    slope_max: T,
}

impl<T: Real> CharLanes<T> {
    /// The lanes' characteristic if every lane has the same one, bit for bit.
    fn shared(ch: &[&Characteristic]) -> Option<Self> {
        let bits = |c: &Characteristic| {
            let (k, a, b, d) = c.parts();
            (
                k.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                a.to_bits(),
                b.to_bits(),
                d.to_bits(),
            )
        };
        let b0 = bits(ch[0]);
        if !ch[1..].iter().all(|c| bits(c) == b0) {
            return None;
        }
        let (k, theta_max, f_max, slope_max) = ch[0].parts();
        let sp = <T as SimdValue>::splat;
        Some(Self {
            rev: k.iter().rev().map(|c| sp(*c)).collect(),
            theta_max: sp(theta_max),
            f_max: sp(f_max),
            slope_max: sp(slope_max),
        })
    }

    #[inline(always)]
    fn eval(&self, theta: T) -> T {
        let mut acc = self.rev[0];
        for ck in &self.rev[1..] {
            acc = acc * theta + *ck;
        }
        let poly = max0(acc);
        let line = max0(self.f_max + self.slope_max * (theta - self.theta_max));
        let zero = T::zero();
        zero.select(
            theta.simd_le(zero),
            poly.select(theta.simd_le(self.theta_max), line),
        )
    }
}

/// The lanes where `flag` (0 or 1 per lane) is set.
#[inline(always)]
fn on<T: Real>(flag: T) -> T::SimdBool {
    flag.simd_ne(T::zero())
}

/// The speed PI of [`PiPair::update`] for one axis, lane for lane, in the same order.
#[derive(Clone, Copy)]
struct PiLanes<T> {
    kp: T,
    ki: T,
    limit: T,
    neg_limit: T,
    integ: T,
}

impl<T: Real> PiLanes<T> {
    #[inline(always)]
    fn update(&mut self, err: T, dt: T) -> T {
        let kp_err = self.kp * err;
        let u = kp_err + self.integ;
        let zero = T::zero();
        let sat_hi = u.simd_ge(self.limit) & err.simd_gt(zero);
        let sat_lo = u.simd_le(self.neg_limit) & err.simd_lt(zero);
        let integ = clamp_lanes(self.integ + self.ki * err * dt, self.neg_limit, self.limit);
        self.integ = self.integ.select(sat_hi | sat_lo, integ);
        clamp_lanes(kp_err + self.integ, self.neg_limit, self.limit)
    }
}

/// A current loop over lanes: per axis (rotational, vertical) the i_q reference, rotor
/// angle and speed in, (i_q, i_d) out.
pub(crate) trait LaneLoop<T: Real>: Sized {
    /// The scalar loop a run starts with (or resumes from).
    type Scalar: Clone;
    const ZERO_ID: bool;
    const SETTLES: bool;
    /// Whether this loop's lockstep kernel runs with AVX-512 on a CPU that has it
    /// ([`super::dispatch::kernel`]); otherwise with AVX2 at most. Measured side by side
    /// (`benches/bench_core.py`, AMD Zen 4, session 25, two A/B series): the hysteresis
    /// lanes 1.24x and 1.65x faster with AVX-512 than with AVX2; the lag lanes +4 %
    /// without effects and -11 % with them, inside this machine's noise (the same code
    /// differed by up to 20 % between runs), so they stay on AVX2.
    const AVX512: bool;
    fn gather(loops: &[Self::Scalar]) -> Self;
    /// Returns ([i_q rot, i_q vert], [i_d rot, i_d vert]) [A].
    fn step(&mut self, iq_ref: [T; 2], theta_m: [T; 2], omega_m: [T; 2]) -> ([T; 2], [T; 2]);
    /// Leg toggles of lane `i`, [rot, vert].
    fn toggles(&self, i: usize) -> [u64; 2];
    /// The rotational lane's state (compared step to step by the early end).
    fn rot_state(&self) -> T;
    /// Lane `i` as its scalar loop, `like` being the loop it started as (its constants);
    /// None where a lane's loop cannot be taken out (then no fork is taken in lanes).
    fn lane(&self, i: usize, like: &Self::Scalar) -> Option<Self::Scalar>;
}

/// The forks of a lockstep prefix ([`run_lanes`] with `forks`), one per lane: None for a
/// lane that has no step before contact to fork at, or ended before it.
pub(crate) type Forks<S> = Vec<Option<Box<Fork<S>>>>;

/// [`LagLoop`] over lanes.
pub(crate) struct LagLanes<T> {
    a: [T; 2],
    iq: [T; 2],
}

impl<T: Real> LaneLoop<T> for LagLanes<T> {
    type Scalar = LagLoop;
    const ZERO_ID: bool = true;
    const SETTLES: bool = true;
    const AVX512: bool = false;
    fn gather(l: &[LagLoop]) -> Self {
        let n = l.len();
        Self {
            a: [gather(n, |i| l[i].a.rot()), gather(n, |i| l[i].a.vert())],
            iq: [gather(n, |i| l[i].iq.rot()), gather(n, |i| l[i].iq.vert())],
        }
    }
    #[inline(always)]
    fn step(&mut self, iq_ref: [T; 2], _th: [T; 2], _om: [T; 2]) -> ([T; 2], [T; 2]) {
        #[allow(clippy::needless_range_loop)] // the two axes, indexed alike
        for x in 0..2 {
            self.iq[x] = self.iq[x] + (iq_ref[x] - self.iq[x]) * self.a[x];
        }
        (self.iq, [T::zero(); 2])
    }
    fn toggles(&self, _i: usize) -> [u64; 2] {
        [0, 0]
    }
    #[inline(always)]
    fn rot_state(&self) -> T {
        self.iq[0]
    }
    fn lane(&self, i: usize, like: &LagLoop) -> Option<LagLoop> {
        Some(LagLoop {
            a: like.a,
            iq: Pair::new(self.iq[0].extract(i), self.iq[1].extract(i)),
        })
    }
}

/// One axis of [`HystLanes`]: the phasor, the three legs (+1 or -1, the sign of the leg
/// voltage), the dq currents as a nalgebra `Vector2` [i_q, i_d], and the constants of
/// its inverter and exact R-L step ([`DqLanes`]).
pub(crate) struct HystAxis<T> {
    stepper: DqLanes<T>,
    pole_pairs: T,
    half_band: T,
    neg_half_band: T,
    v_scale: T,
    c: T,
    s: T,
    theta_e_last: T,
    legs: Vector3<T>,
    i: Vector2<T>,
    /// Leg toggles so far per lane, counted in f64 (exact below 2^53).
    toggles: T,
}

impl<T: Real> HystAxis<T> {
    fn gather(l: &[HysteresisLoop], x: usize) -> Self {
        let n = l.len();
        let ax = |f: fn(&HysteresisLoop, usize) -> f64| -> T { gather(n, |i| f(&l[i], x)) };
        let leg =
            |ph: usize| -> T { gather(n, |i| if l[i].legs[ph].0[x] != 0 { -1.0 } else { 1.0 }) };
        Self {
            stepper: DqLanes {
                l_d: ax(|h, x| h.stepper.l_d.0[x]),
                l_q: ax(|h, x| h.stepper.l_q.0[x]),
                lambda: ax(|h, x| h.stepper.lambda.0[x]),
                inv_r: ax(|h, x| h.stepper.inv_r.0[x]),
                e: Vector2::new(ax(|h, x| h.stepper.e_q.0[x]), ax(|h, x| h.stepper.e_d.0[x])),
            },
            pole_pairs: ax(|h, x| h.pole_pairs.0[x]),
            half_band: ax(|h, x| h.half_band.0[x]),
            neg_half_band: ax(|h, x| h.neg_half_band.0[x]),
            v_scale: ax(|h, x| h.v_scale.0[x]),
            c: ax(|h, x| h.c.0[x]),
            s: ax(|h, x| h.s.0[x]),
            theta_e_last: ax(|h, x| h.theta_e_last.0[x]),
            legs: Vector3::new(leg(0), leg(1), leg(2)),
            i: Vector2::new(ax(|h, x| h.i_q.0[x]), ax(|h, x| h.i_d.0[x])),
            toggles: ax(|h, x| h.neg_toggles[x].wrapping_neg() as f64),
        }
    }

    /// The phasor re-synchronised (sin_cos) in the lanes of `jumps` or all (`resync`),
    /// rotated by the small angle in the others, as `HysteresisLoop::advance_phasor`.
    #[cold]
    #[inline(never)]
    fn resync_phasor(&mut self, theta_e: T, delta: T, jumps: u64, resync: bool) {
        for i in 0..T::LANES {
            let (s, c) = if resync || (jumps >> i) & 1 != 0 {
                theta_e.extract(i).sin_cos()
            } else {
                let (c, s) = rotate_small(self.c.extract(i), self.s.extract(i), delta.extract(i));
                (s, c)
            };
            self.s.replace(i, s);
            self.c.replace(i, c);
        }
    }

    /// One step: the phasor at theta_e = P theta_m, the legs under hysteresis, Park of the
    /// leg voltages and the exact R-L step; returns [i_q, i_d] [A].
    #[inline(always)]
    fn step(&mut self, iq_ref: T, theta_m: T, omega_m: T, resync: bool) -> Vector2<T> {
        let theta_e = self.pole_pairs * theta_m;
        let delta = theta_e - self.theta_e_last;
        // !(|delta| < 0.05): a jump, or NaN on the first step.
        let jump = !delta.simd_abs().simd_lt(<T as SimdValue>::splat(0.05));
        if resync || jump.any() {
            self.resync_phasor(theta_e, delta, jump.bitmask(), resync);
        } else {
            (self.c, self.s) = rotate_small(self.c, self.s, delta);
        }
        self.theta_e_last = theta_e;
        // Rows (cos, sin) of the three phase angles (phase_trig).
        let p = park_matrix(self.c, self.s);
        // Per phase: the error i_x* - i_x against the band picks the leg (above band/2:
        // +V_dc/2, below -band/2: -V_dc/2, else hold).
        let one = T::one();
        let neg = -one;
        for ph in 0..3 {
            let i_x = self.i[0] * p[(0, ph)] + self.i[1] * p[(1, ph)];
            let err = iq_ref * p[(0, ph)] - i_x;
            let old = self.legs[ph].simd_lt(T::zero());
            let down = (old & !err.simd_gt(self.half_band)) | err.simd_lt(self.neg_half_band);
            self.toggles += one.select(down ^ old, T::zero());
            self.legs[ph] = neg.select(down, one);
        }
        // Park of the legs: v = P legs = sum over the phases a, b, c of column x leg, in
        // that order (the scalar sum's order), then the scale 2/3 V_dc/2. Written as
        // column sums: nalgebra's general product is a call the step cannot afford (it
        // spills every live register around it).
        let v =
            p.column(0) * self.legs[0] + p.column(1) * self.legs[1] + p.column(2) * self.legs[2];
        self.i = self
            .stepper
            .step(self.i, v * self.v_scale, self.pole_pairs * omega_m);
        self.i
    }
}

/// [`HysteresisLoop`] over lanes, the two axes as two [`HystAxis`].
pub(crate) struct HystLanes<T> {
    rot: HystAxis<T>,
    vert: HystAxis<T>,
    k: u32,
}

impl<T: Real> LaneLoop<T> for HystLanes<T> {
    type Scalar = HysteresisLoop;
    const ZERO_ID: bool = false;
    const SETTLES: bool = false;
    const AVX512: bool = true;
    fn gather(l: &[HysteresisLoop]) -> Self {
        Self {
            rot: HystAxis::gather(l, 0),
            vert: HystAxis::gather(l, 1),
            k: l[0].k,
        }
    }

    #[inline(always)]
    fn step(&mut self, iq_ref: [T; 2], theta_m: [T; 2], omega_m: [T; 2]) -> ([T; 2], [T; 2]) {
        self.k = self.k.wrapping_add(1);
        let resync = self.k & 4095 == 0;
        let r = self.rot.step(iq_ref[0], theta_m[0], omega_m[0], resync);
        let v = self.vert.step(iq_ref[1], theta_m[1], omega_m[1], resync);
        ([r[0], v[0]], [r[1], v[1]])
    }
    fn toggles(&self, i: usize) -> [u64; 2] {
        [
            self.rot.toggles.extract(i) as u64,
            self.vert.toggles.extract(i) as u64,
        ]
    }
    fn rot_state(&self) -> T {
        <T as SimdValue>::splat(f64::NAN)
    }
    fn lane(&self, _i: usize, _like: &HysteresisLoop) -> Option<HysteresisLoop> {
        None // the switching prefix forks on the scalar path
    }
}

/// One run of a lockstep group: its inputs, tables and initial current loop.
pub(crate) struct LaneRun<'a, S> {
    pub inp: &'a RunInputs,
    pub cam: &'a CamProfile,
    pub charac: &'a Characteristic,
    pub cl: S,
}

/// The per-run constants and scalar state of a lane (what the step reads per lane).
struct LaneCtl<'a> {
    inp: &'a RunInputs,
    cam: &'a CamProfile,
    charac: &'a Characteristic,
    n: i64,
    n_rows: usize,
    t_contact: f64,
    k_rot: i64,
    k_contact: i64,
    k_slow: i64,
    next_event: i64,
    rotating: bool,
    contact: bool,
    slowed: bool,
    armed: bool,
    triggered: bool,
    released: bool,
    held_from: i64,
    release_steps: i64,
    t_trigger: f64,
    t_slowing: f64,
    tq_at_trigger: f64,
    early: bool,
    early_steps: i64,
    k_end: i64,
    /// The step the lane forks after (`forks`): the one before contact; NEVER otherwise.
    k_fork: i64,
    settled_from: [u64; 7],
    steps_done: i64,
    i_runaway: f64,
    om_runaway: f64,
    data: Vec<f64>,
    rows_done: usize,
    done: bool,
    /// Leg toggles [rot, vert] when the run ended.
    toggles: [u64; 2],
    err: Option<CoreError>,
}

/// The soonest step `at` gives of the lanes still running (NEVER if none is).
fn soonest(ctl: &[LaneCtl], at: impl Fn(&LaneCtl) -> i64) -> i64 {
    ctl.iter()
        .filter(|c| !c.done)
        .map(at)
        .min()
        .unwrap_or(NEVER)
}

/// The characteristic f(arg) of the lanes in contact (0 elsewhere): all lanes at once
/// where they share one, else lane by lane.
#[inline(always)]
fn char_lanes<T: Real>(
    shared: &Option<CharLanes<T>>,
    ctl: &[LaneCtl],
    arg: T,
    in_contact: T::SimdBool,
) -> T {
    if let Some(ch) = shared {
        return ch.eval(arg).select(in_contact, T::zero());
    }
    let mut f = T::zero();
    for (i, c) in ctl.iter().enumerate() {
        if c.contact {
            f.replace(i, c.charac.eval(arg.extract(i)));
        }
    }
    f
}

/// The general path's per-lane constants ([`run_lanes`] with `FX`): the torque-constant
/// scale, the cap geometry, the effect library's coefficients (named as in
/// [`Effects`]) and its constant switches as 0/1 lanes (`m_*`).
struct FxLanes<T> {
    kt_scale: T,
    y_contact: T,
    pitch_per_rad: T,
    k: T,
    preload: T,
    mu_r: T,
    mu_c: T,
    coulomb: T,
    viscous: T,
    stribeck_t: T,
    stribeck_omega: T,
    eng_t: T,
    eng_b: T,
    ep_amp: T,
    ep_k: T,
    ep_phase: T,
    ep_mean: T,
    p_amp: T,
    p_k: T,
    p_phase: T,
    weak_s: T,
    weak_omega: T,
    m_stribeck: T,
    m_eng_fric: T,
    m_eng_per: T,
    m_per: T,
    m_mu_c: T,
    m_weak: T,
}

impl<T: Real> FxLanes<T> {
    /// [`Effects::spindle_torque`] lane for lane [Nm], in its operations and order: each
    /// `tau += x` of a lane whose condition holds is an add, a lane whose condition fails
    /// keeps its value (a select, so no +0 is added where the scalar path adds nothing);
    /// each exponential and sine is the scalar libm call of the lanes that need it.
    /// `omega`: head speed [rad/s]; `wrap`: theta_wrap [rad]; `arg`: theta_wrap -
    /// theta_eng [rad]; `f_ax`: axial force [N]; `compression`: of the head-cap
    /// compliance [m]; `af`: the cap's torque alpha f(theta_wrap - theta_eng) [Nm];
    /// `(rotating, contact, engaged)` masks; `switches`: whether any lane has a dry or
    /// viscous friction, a top-load friction, a compression friction, the Stribeck,
    /// engaged-friction, thread-weakening, engagement-periodic and contact-periodic switch
    /// on (a term no lane has adds exactly +0 or nothing: see [`run_lanes`]); `nl` live
    /// lanes.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn spindle_torque(
        &self,
        omega: T,
        wrap: T,
        arg: T,
        (f_ax, compression, af): (T, T, T),
        (rotating, contact, engaged): (T::SimdBool, T::SimdBool, T::SimdBool),
        switches: (bool, bool, bool, bool, bool, bool, bool, bool),
        nl: usize,
    ) -> T {
        let (any_dry, any_mu, any_mu_c, any_st, any_ef, any_weak, any_ep, any_p) = switches;
        let zero = T::zero();
        let per_lane = |m: T::SimdBool, f: &dyn Fn(usize) -> f64| -> T {
            let mut v = zero;
            for i in 0..nl {
                if (m.bitmask() >> i) & 1 == 1 {
                    v.replace(i, f(i));
                }
            }
            v
        };
        let mut tau = zero;
        if any_dry {
            tau = (tau + (self.coulomb + self.viscous * omega)).select(rotating, tau);
        }
        if any_st {
            let m = rotating & on(self.m_stribeck);
            let e = per_lane(m, &|i| {
                (-omega.extract(i) / self.stribeck_omega.extract(i)).exp()
            });
            tau = (tau + self.stribeck_t * e).select(m, tau);
        }
        if any_mu {
            tau = (tau + self.mu_r * f_ax).select(engaged, tau);
        }
        if any_mu_c {
            let m = engaged & on(self.m_mu_c);
            tau = (tau + self.mu_c * (self.k * compression)).select(m, tau);
        }
        if any_ef {
            let m = engaged & on(self.m_eng_fric);
            tau = (tau + (self.eng_t + self.eng_b * omega)).select(m, tau);
        }
        if any_weak {
            // s expm1(-omega / omega_w) (alpha f) [Nm] (thread_speed_weakening).
            let m = engaged & on(self.m_weak);
            let e = per_lane(m, &|i| {
                (-omega.extract(i) / self.weak_omega.extract(i)).exp_m1()
            });
            tau = (tau + self.weak_s * e * af).select(m, tau);
        }
        if any_ep {
            let m = engaged & on(self.m_eng_per);
            let x = self.ep_k * arg + self.ep_phase;
            let sn = per_lane(m, &|i| x.extract(i).sin());
            tau = (tau + (self.ep_mean + self.ep_amp * sn)).select(m, tau);
        }
        if any_p {
            let m = contact & on(self.m_per);
            let x = self.p_k * wrap + self.p_phase;
            let sn = per_lane(m, &|i| x.extract(i).sin());
            tau = (tau + self.p_amp * sn).select(m, tau);
        }
        tau
    }
}

/// Runs up to `T::LANES` runs in lockstep, each exactly as [`super::simulate`] runs it
/// (or, given `resume`, as its group's runs continue from the shared fork). The runs share
/// [`lane_key`]. A run's `wall_time_s` is the group's time loop divided among its runs
/// (plus the shared steps of a fork).
///
/// `forks` (without `resume`): each lane stops after the step before its contact, as the
/// scalar time loop asked to fork does, and its state goes into `forks[i]`, the same state
/// bit for bit (the cached cam reference block aside, left to be looked up again: it is a
/// function of the step alone); the runs' results are not built and an empty Vec is
/// returned.
#[inline(always)]
pub(crate) fn run_lanes<
    T: Real,
    L: LaneLoop<T>,
    const ENG: bool,
    const DIST: bool,
    const FX: bool,
>(
    runs: Vec<LaneRun<'_, L::Scalar>>,
    resume: Option<&Fork<L::Scalar>>,
    mut forks: Option<&mut Forks<L::Scalar>>,
) -> Vec<CoreResult<SimOutput>> {
    let wall = Instant::now();
    let nl = runs.len();
    let forking = forks.is_some() && resume.is_none();
    if let Some(f) = forks.as_deref_mut() {
        f.clear();
        f.resize_with(nl, || None);
    }
    debug_assert!(nl >= 1 && nl <= T::LANES);
    let p0 = &runs[0].inp.params;
    let dt = p0.dt;
    let out_every = ((p0.out_dt / dt).round() as usize).max(1);
    let out_every_k = out_every as i64;
    let dtt = <T as SimdValue>::splat(dt);

    // Per-lane constants, each computed as the scalar time loop computes it.
    let mut ctl: Vec<LaneCtl> = Vec::with_capacity(nl);
    let mut vaxes = Vec::with_capacity(nl);
    let mut torques = Vec::with_capacity(nl);
    let mut pis = Vec::with_capacity(nl);
    let mut loops = Vec::with_capacity(nl);
    // The contact angle of the lane before, kept while the next lane has the same cam
    // table and contact height (a contact group's lanes): the same search, the same bits.
    let mut crossing: Option<(&CamProfile, u64, Option<f64>)> = None;
    for r in &runs {
        let p = &r.inp.params;
        let (m_rot, m_vert) = motor_params(p);
        torques.push(TorquePair::new(&m_rot, &m_vert));
        let vax = VerticalAxis::new(p, &m_vert);
        let n_steps = (p.t_end / dt).round() as usize;
        let n = n_steps as i64;
        let phi = match crossing {
            Some((cam, y, phi))
                if (std::ptr::eq(cam, r.cam) || cam.same_table(r.cam))
                    && y == p.y_contact.to_bits() =>
            {
                phi
            }
            _ => r.cam.first_down_crossing(p.y_contact),
        };
        crossing = Some((r.cam, p.y_contact.to_bits(), phi));
        let t_contact = match phi {
            Some(phi) => phi / p.cam_speed,
            None => f64::NAN,
        };
        let err = t_contact.is_nan().then(|| {
            CoreError::invalid(
                "y_contact",
                p.y_contact,
                "the cam never descends to the contact height",
            )
        });
        let pi_rot = PiController::new(p.rot_kp, p.rot_ki, p.rot_i_lim);
        let mut pi_vert = PiController::new(p.vert_kp, p.vert_ki, p.vert_i_lim);
        pi_vert.integ = clamp(vax.g_hold, -p.vert_i_lim, p.vert_i_lim);
        pis.push(PiPair::new(&pi_rot, &pi_vert));
        let k_rot = first_step_at(dt, p.t_rot_start, 1, n);
        let k_contact = first_step_at(dt, t_contact, 1, n);
        let release_steps = if p.stall_release > 0.0 {
            ((p.stall_release / dt).ceil() as i64).max(1)
        } else {
            NEVER
        };
        let early_steps = (p.end_after_stop_s / dt).ceil();
        let early = p.end_after_stop_s > 0.0
            && L::SETTLES
            && axes_independent(p, &r.inp.dd_coeffs)
            && early_steps < n as f64;
        let n_rows = n_steps / out_every + 1;
        let k_fork = if forking && k_contact != NEVER && k_contact > 1 {
            k_contact - 1
        } else {
            NEVER
        };
        ctl.push(LaneCtl {
            inp: r.inp,
            cam: r.cam,
            charac: r.charac,
            n,
            n_rows,
            t_contact,
            k_rot,
            k_contact,
            k_slow: NEVER,
            next_event: k_rot.min(k_contact),
            rotating: false,
            contact: false,
            slowed: false,
            armed: false,
            triggered: false,
            released: false,
            held_from: NEVER,
            release_steps,
            t_trigger: f64::NAN,
            t_slowing: f64::NAN,
            tq_at_trigger: f64::NAN,
            early,
            early_steps: if early { early_steps as i64 } else { NEVER },
            k_end: NEVER,
            k_fork,
            settled_from: [0; 7],
            steps_done: n,
            i_runaway: 50.0 * p.rot_i_lim.max(p.vert_i_lim),
            om_runaway: 100.0 * p.omega_head + 1000.0,
            // Filled row by row (rows a run does not reach stay unallocated: an early end
            // touches only the pages of its rows).
            data: super::tables_pool::table(n_rows * N_OUT),
            rows_done: 0,
            // A lane asked to fork that has no step to fork at takes no part.
            done: err.is_some() || (forking && k_fork == NEVER),
            toggles: [0, 0],
            err,
        });
        vaxes.push(vax);
        loops.push(r.cl.clone());
    }
    let g = |f: &dyn Fn(&RunInputs) -> f64| -> T { gather(nl, |i| f(ctl[i].inp)) };
    let vax = VerticalAxis::<T>::gather(&vaxes);
    let pp_r = g(&|inp| inp.params.rot_pole_pairs);
    let dt_j_rot = g(&|inp| {
        dt / ((inp.params.rot_j_motor + inp.params.rot_j_head) * inp.params.inertia_scale)
    });
    let t_slow = g(&|inp| inp.params.t_slow);
    let alpha = g(&|inp| inp.params.alpha);
    let t_noload = g(&|inp| inp.params.rot_t_noload);
    let kt_nom = g(&|inp| inp.params.rot_kt_nominal);
    let theta_eng = g(&|inp| inp.params.theta_eng);
    // The general path's constants per lane (FX), as `Effects::new` and the scalar loop
    // take them from the parameters; each constant switch of `Effects::spindle_torque` a
    // 0/1 lane, and whether any lane has it on.
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    let fx = FxLanes::<T> {
        kt_scale: g(&|inp| inp.params.kt_scale),
        y_contact: g(&|inp| inp.params.y_contact),
        pitch_per_rad: g(&|inp| inp.params.thread_pitch / TAU),
        k: g(&|inp| inp.params.top_load_k),
        preload: g(&|inp| inp.params.top_load_preload),
        mu_r: g(&|inp| inp.params.top_load_mu_r),
        mu_c: g(&|inp| inp.params.top_load_mu_c),
        coulomb: g(&|inp| inp.params.coulomb_t),
        viscous: g(&|inp| inp.params.viscous_b),
        stribeck_t: g(&|inp| inp.params.stribeck_t),
        stribeck_omega: g(&|inp| inp.params.stribeck_omega),
        eng_t: g(&|inp| inp.params.engaged_coulomb_t),
        eng_b: g(&|inp| inp.params.engaged_viscous_b),
        ep_amp: g(&|inp| inp.params.eng_periodic_amp),
        ep_k: g(&|inp| inp.params.eng_periodic_harmonic),
        ep_phase: g(&|inp| inp.params.eng_periodic_phase),
        ep_mean: g(&|inp| inp.params.eng_periodic_mean),
        p_amp: g(&|inp| inp.params.periodic_amp),
        p_k: g(&|inp| inp.params.periodic_harmonic),
        p_phase: g(&|inp| inp.params.periodic_phase),
        weak_s: g(&|inp| inp.params.thread_weak_s),
        weak_omega: g(&|inp| inp.params.thread_weak_omega),
        m_stribeck: g(&|inp| flag(inp.params.stribeck_t != 0.0)),
        m_eng_fric: g(&|inp| {
            flag(inp.params.engaged_viscous_b != 0.0 || inp.params.engaged_coulomb_t != 0.0)
        }),
        m_eng_per: g(&|inp| {
            flag(inp.params.eng_periodic_amp != 0.0 || inp.params.eng_periodic_mean != 0.0)
        }),
        m_per: g(&|inp| flag(inp.params.periodic_amp != 0.0)),
        m_mu_c: g(&|inp| flag(inp.params.top_load_mu_c != 0.0)),
        m_weak: g(&|inp| flag(inp.params.thread_weak_s != 0.0)),
    };
    let any = |f: &dyn Fn(&Params) -> bool| ctl.iter().any(|c| f(&c.inp.params));
    let fx_stribeck = FX && any(&|p| p.stribeck_t != 0.0);
    let fx_eng_fric = FX && any(&|p| p.engaged_viscous_b != 0.0 || p.engaged_coulomb_t != 0.0);
    let fx_eng_per = FX && any(&|p| p.eng_periodic_amp != 0.0 || p.eng_periodic_mean != 0.0);
    let fx_per = FX && any(&|p| p.periodic_amp != 0.0);
    let fx_weak = FX && any(&|p| p.thread_weak_s != 0.0);
    // Blocks no lane needs are skipped where they add exactly nothing: the axial force
    // is preload + k x compression = +0 with both zero (compression >= 0), mu_r x F = +0
    // with mu_r = 0 (F >= 0), T_c + b omega = +0 with both zero (omega >= 0), and a +0
    // added to the effect torque leaves it as it is (that torque is >= +0 until the
    // thread weakening and the periodic terms, which come after, so never -0).
    let fx_axial = FX && any(&|p| p.top_load_k != 0.0 || p.top_load_preload != 0.0);
    let fx_mu = fx_axial && any(&|p| p.top_load_mu_r != 0.0);
    let fx_mu_c = fx_axial && any(&|p| p.top_load_mu_c != 0.0);
    let fx_dry = FX && any(&|p| p.coulomb_t != 0.0 || p.viscous_b != 0.0);
    let b1 = g(&|inp| lag_coeff(dt, inp.params.torque_filter));
    let b2 = g(&|inp| lag_coeff(dt, inp.params.slowing_filter));
    let ramp = g(&|inp| {
        if inp.params.rot_ref_ramp > 0.0 {
            inp.params.rot_ref_ramp * dt
        } else {
            f64::INFINITY
        }
    });
    let neg_ramp = -ramp;
    // The speed-sensor disturbance amp sin(TAU f t + per_rev theta + phase), per lane, in
    // the scalar loop's operations: (TAU f) t + per_rev theta, + phase.
    let dist_w = g(&|inp| TAU * inp.params.speed_dist_freq);
    let dist_pr = g(&|inp| inp.params.speed_dist_per_rev);
    let dist_ph = g(&|inp| inp.params.speed_dist_phase);
    let dist_amp = g(&|inp| inp.params.speed_dist_amp);
    // The last argument's bits and its disturbance per lane (see the scalar loop).
    let mut dist_bits = vec![f64::NAN.to_bits(); nl];
    let mut dist_val = T::zero();
    let charac = CharLanes::<T>::shared(&ctl.iter().map(|c| c.charac).collect::<Vec<_>>());
    let tq_c1: [T; 2] = [0, 1].map(|x| gather(nl, |i| torques[i].c_1.0[x]));
    let tq_lambda: [T; 2] = [0, 1].map(|x| gather(nl, |i| torques[i].lambda.0[x]));
    let tq_dl: [T; 2] = [0, 1].map(|x| gather(nl, |i| torques[i].d_l.0[x]));
    let tq_kt: [T; 2] = [0, 1].map(|x| gather(nl, |i| torques[i].k_t.0[x]));
    let pi_of = |x: usize, integ: &dyn Fn(usize) -> f64| PiLanes::<T> {
        kp: gather(nl, |i| pis[i].kp.0[x]),
        ki: gather(nl, |i| pis[i].ki.0[x]),
        limit: gather(nl, |i| pis[i].limit.0[x]),
        neg_limit: gather(nl, |i| pis[i].neg_limit.0[x]),
        integ: gather(nl, integ),
    };

    // States [rot, vert] per lane.
    let mut th: [T; 2] = [
        T::zero(),
        gather(nl, |i| ctl[i].cam.height(0.0) / vaxes[i].s_screw),
    ];
    let mut om = [T::zero(); 2];
    let mut th_at_contact = T::zero();
    let mut om_ref = T::zero();
    let mut target = T::zero();
    let mut tq_f1 = T::zero();
    let mut tq_f2 = T::zero();
    // Flags as 0/1 lanes: contact, "rotating and not slowed", triggered, released.
    let mut f_contact = T::zero();
    let mut f_noload = T::zero();
    let mut f_triggered = T::zero();
    let mut f_released = T::zero();
    let mut f_rotating = T::zero();
    let mut pi_r = pi_of(0, &|i| pis[i].integ.0[0]);
    let mut pi_v = pi_of(1, &|i| pis[i].integ.0[1]);
    let mut cl: L;
    // Sums of the mean channels: est rot/vert, shaft, load, i_q refs, i_q, i_d rot.
    let zero = T::zero();
    // ... and the axial force (FX).
    let mut sums = [zero; 10];
    let mut until_out = out_every;
    let mut k_start = 1;
    let mut wall_before = 0.0;
    if let Some(f) = resume {
        for c in ctl.iter_mut() {
            let keep = (f.rows * N_OUT).min(c.n_rows * N_OUT);
            c.data.extend_from_slice(&f.data[..keep]);
            c.rows_done = f.rows;
            (c.t_trigger, c.t_slowing, c.tq_at_trigger) =
                (f.t_trigger, f.t_slowing, f.tq_at_trigger);
            (c.k_slow, c.next_event) = (f.k_slow, f.next_event);
            (c.rotating, c.contact, c.slowed, c.armed) = (f.rotating, f.contact, f.slowed, f.armed);
            (c.triggered, c.held_from, c.released) = (f.triggered, f.held_from, f.released);
        }
        k_start = f.k + 1;
        wall_before = f.wall_s;
        th = [
            <T as SimdValue>::splat(f.th.rot()),
            <T as SimdValue>::splat(f.th.vert()),
        ];
        om = [
            <T as SimdValue>::splat(f.om.rot()),
            <T as SimdValue>::splat(f.om.vert()),
        ];
        th_at_contact = <T as SimdValue>::splat(f.th_at_contact);
        (om_ref, target) = (
            <T as SimdValue>::splat(f.om_ref),
            <T as SimdValue>::splat(f.target),
        );
        (tq_f1, tq_f2) = (
            <T as SimdValue>::splat(f.tq_f1),
            <T as SimdValue>::splat(f.tq_f2),
        );
        pi_r.integ = <T as SimdValue>::splat(f.pi.integ.rot());
        pi_v.integ = <T as SimdValue>::splat(f.pi.integ.vert());
        let cls: Vec<L::Scalar> = (0..nl).map(|_| f.cl.clone()).collect();
        cl = L::gather(&cls);
        let s = f.acc.folded();
        sums = [
            s[0].rot(),
            s[0].vert(),
            s[1].rot(),
            s[1].vert(),
            s[2].rot(),
            s[2].vert(),
            s[3].rot(),
            s[3].vert(),
            s[4].vert(),
            s[4].rot(),
        ]
        .map(<T as SimdValue>::splat);
        until_out = f.until_out;
        dist_bits.fill(f.dist_last.0);
        dist_val = <T as SimdValue>::splat(f.dist_last.1);
    } else {
        cl = L::gather(&loops);
        // The first row (k = 0) shows the initial state.
        for (i, c) in ctl.iter_mut().enumerate() {
            if c.done {
                continue;
            }
            let v = &vaxes[i];
            let th_v = c.cam.height(0.0) / v.s_screw;
            let y0 = c.cam.height(0.0);
            let s0 = [
                0.0,
                v.k_t * v.g_hold,
                0.0,
                0.0,
                0.0,
                v.g_hold,
                0.0,
                v.g_hold,
                0.0,
                0.0,
            ];
            let row = row_of(
                0.0,
                &s0.map(|x| x / 1.0),
                [0.0, th_v],
                [
                    0.0,
                    0.0,
                    measured_speed::<DIST>(&c.inp.params, 0.0, 0.0, 0.0),
                ],
                [v.s_screw, y0, 0.0, 0.0],
            );
            push_row(c, &row, 0.0);
        }
    }
    for (i, c) in ctl.iter_mut().enumerate() {
        let on = |b: bool| if b { 1.0 } else { 0.0 };
        f_contact.replace(i, on(c.contact));
        f_noload.replace(i, on(c.rotating && !c.slowed));
        f_triggered.replace(i, on(c.triggered));
        f_released.replace(i, on(c.released));
        f_rotating.replace(i, on(c.rotating));
    }
    let mut next_any = soonest(&ctl, |c| c.next_event);
    let k_last = ctl
        .iter()
        .filter(|c| !c.done)
        .map(|c| c.n)
        .max()
        .unwrap_or(0);
    // The cam reference depends on the cam table and speed alone.
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let cam0 = (
        bits(&ctl[0].inp.cam_angle),
        bits(&ctl[0].inp.cam_height),
        ctl[0].inp.params.cam_speed.to_bits(),
    );
    let shared_cam = ctl[1..].iter().all(|c| {
        c.inp.params.cam_speed.to_bits() == cam0.2
            && bits(&c.inp.cam_angle) == cam0.0
            && bits(&c.inp.cam_height) == cam0.1
    });
    let mut y_ref_blk = [zero; REF_BLOCK];
    let mut ref_i = REF_BLOCK;
    let mut armed_any = ctl.iter().any(|c| !c.done && c.armed);
    let mut release_any = ctl
        .iter()
        .any(|c| !c.done && c.slowed && !c.released && c.release_steps != NEVER);
    let early_any = ctl.iter().any(|c| c.early);
    let mut next_end = soonest(&ctl, |c| c.n);
    let mut next_fork = soonest(&ctl, |c| c.k_fork);

    macro_rules! lane_bits {
        ($i:expr) => {
            [
                om_ref.extract($i),
                pi_r.integ.extract($i),
                cl.rot_state().extract($i),
                th[0].extract($i),
                om[0].extract($i),
                tq_f1.extract($i),
                tq_f2.extract($i),
            ]
            .map(f64::to_bits)
        };
    }

    for k in k_start..=k_last {
        if early_any && until_out == 1 {
            for (i, c) in ctl.iter_mut().enumerate() {
                if c.early && !c.done && c.k_end == NEVER {
                    c.settled_from = lane_bits!(i);
                }
            }
        }
        // --- rotational reference generator: events, per lane ---
        if k == next_any {
            for (i, c) in ctl.iter_mut().enumerate() {
                if c.done || c.next_event != k {
                    continue;
                }
                if k == c.k_rot {
                    c.rotating = true;
                }
                if k == c.k_contact {
                    c.contact = true;
                    th_at_contact.replace(i, th[0].extract(i));
                    c.armed = !c.triggered;
                }
                if k == c.k_slow {
                    c.slowed = true;
                    c.t_slowing = k as f64 * dt;
                }
                c.next_event = [c.k_rot, c.k_contact, c.k_slow]
                    .into_iter()
                    .filter(|&e| e > k)
                    .min()
                    .unwrap_or(NEVER);
                let p = &c.inp.params;
                target.replace(
                    i,
                    if !c.rotating {
                        0.0
                    } else if c.slowed {
                        p.omega_closure
                    } else {
                        p.omega_head
                    },
                );
                f_contact.replace(i, if c.contact { 1.0 } else { 0.0 });
                f_noload.replace(i, if c.rotating && !c.slowed { 1.0 } else { 0.0 });
                f_rotating.replace(i, if c.rotating { 1.0 } else { 0.0 });
            }
            armed_any = ctl.iter().any(|c| !c.done && c.armed);
            release_any = ctl
                .iter()
                .any(|c| !c.done && c.slowed && !c.released && c.release_steps != NEVER);
            next_any = soonest(&ctl, |c| c.next_event);
        }
        if armed_any && tq_f2.simd_ge(t_slow).any() {
            for (i, c) in ctl.iter_mut().enumerate() {
                let tq = tq_f2.extract(i);
                // The scalar test `tq_f2 >= t_slow` (false for NaN).
                let fires = tq >= c.inp.params.t_slow;
                if c.done || !c.armed || !fires {
                    continue;
                }
                let p = &c.inp.params;
                c.armed = false;
                c.triggered = true;
                f_triggered.replace(i, 1.0);
                c.t_trigger = k as f64 * dt;
                c.tq_at_trigger = tq;
                c.k_slow = first_step_at(dt, c.t_trigger + p.slowing_delay, k, c.n);
                if c.k_slow == k {
                    c.slowed = true;
                    c.t_slowing = c.t_trigger;
                    if c.rotating {
                        target.replace(i, p.omega_closure);
                    }
                    f_noload.replace(i, 0.0);
                } else {
                    c.next_event = c.next_event.min(c.k_slow);
                }
            }
            armed_any = ctl.iter().any(|c| !c.done && c.armed);
            release_any = ctl
                .iter()
                .any(|c| !c.done && c.slowed && !c.released && c.release_steps != NEVER);
            next_any = soonest(&ctl, |c| c.next_event);
        }
        om_ref += clamp_lanes(target - om_ref, neg_ramp, ramp);

        // --- vertical reference (a block ahead, per lane) and position loop ---
        if ref_i == REF_BLOCK {
            for (j, r) in y_ref_blk.iter_mut().enumerate() {
                if shared_cam {
                    // One lookup for all lanes: the same table, the same cam speed.
                    let c = &ctl[0];
                    let cs = c.inp.params.cam_speed;
                    *r = <T as SimdValue>::splat(c.cam.height(cs * ((k + j as i64) as f64 * dt)));
                    continue;
                }
                for (i, c) in ctl.iter().enumerate() {
                    let cs = c.inp.params.cam_speed;
                    r.replace(i, c.cam.height(cs * ((k + j as i64) as f64 * dt)));
                }
                for i in nl..T::LANES {
                    r.replace(i, r.extract(nl - 1));
                }
            }
            ref_i = 0;
        }
        let y_ref = y_ref_blk[ref_i];
        ref_i += 1;
        let om_e_ref_v = vax.omega_e_ref(y_ref, th[1]);

        // --- speed PIs -> i_q references; a switched-off spindle drive has none ---
        let om_meas = if DIST {
            let arg = dist_w * <T as SimdValue>::splat(k as f64 * dt) + dist_pr * th[0] + dist_ph;
            // The sines of all lanes at once (four per call, sine::sin_lanes) when any
            // lane's argument changed; a lane whose argument repeats bit for bit (a held
            // or not yet turning head under an angle-periodic disturbance) gets the same
            // bits again, so the kept values stand where none changed.
            let mut changed = false;
            for (i, last) in dist_bits.iter_mut().enumerate() {
                let a = arg.extract(i).to_bits();
                changed |= a != *last;
                *last = a;
            }
            if changed {
                dist_val = dist_amp * sin_lanes(arg);
            }
            om[0] + dist_val
        } else {
            om[0]
        };
        let iq_ref_r = pi_r.update(pp_r * (om_ref - om_meas), dtt);
        let iq_ref_v = pi_v.update(om_e_ref_v - vax.pole_pairs * om[1], dtt);
        let rel = on(f_released);
        pi_r.integ = zero.select(rel, pi_r.integ);
        let iq_ref_r = zero.select(rel, iq_ref_r);

        // --- current loops and motor torques ---
        let (iq, id) = cl.step([iq_ref_r, iq_ref_v], th, om);
        let tq: [T; 2] = if L::ZERO_ID {
            [tq_kt[0] * iq[0], tq_kt[1] * iq[1]]
        } else {
            // Eq. 3.17 per axis, written out (an array map is not always inlined).
            [
                tq_c1[0] * (tq_lambda[0] + tq_dl[0] * id[0]) * iq[0],
                tq_c1[1] * (tq_lambda[1] + tq_dl[1] * id[1]) * iq[1],
            ]
        };
        // The torque-constant scale (FX): [k_t,scale, 1] x [T_rot, T_vert], 1 x T being T.
        let tq = if FX { [fx.kt_scale * tq[0], tq[1]] } else { tq };
        let t_shaft = tq[0];
        let est = [kt_nom * iq[0], vax.k_t * iq[1]];
        let trig = on(f_triggered);
        let f1 = tq_f1 + (est[0] - tq_f1) * b1;
        let f2 = tq_f2 + (f1 - tq_f2) * b2;
        tq_f1 = tq_f1.select(trig, f1);
        tq_f2 = tq_f2.select(trig, f2);

        // --- resistant torque: alpha f(theta_wrap - theta_eng) + no-load, >= 0 ---
        let mut f_theta = zero;
        let in_contact = on(f_contact);
        // theta_wrap - theta_eng (the engagement and general paths) or theta_wrap. Before
        // contact theta_wrap is taken as th - 0: every use of it is masked by contact (or
        // by the engagement, which needs contact), as the scalar path's 0 is.
        let wrap = th[0] - th_at_contact;
        let arg = if FX || ENG { wrap - theta_eng } else { wrap };
        if in_contact.any() {
            f_theta = char_lanes(&charac, &ctl, arg, in_contact);
        }
        let mut f_ax = zero;
        let mut tau_fx = zero;
        if FX {
            // The scalar general path: the head-cap compression and the axial force, the
            // effect torques.
            let mut compression = zero;
            if fx_axial {
                let y = vax.s_screw * th[1];
                let cap = max0(fx.y_contact - fx.pitch_per_rad * max0(arg));
                compression = max0(cap - y);
                f_ax = (fx.preload + fx.k * compression).select(in_contact, zero);
            }
            let engaged = in_contact & wrap.simd_ge(theta_eng);
            let flags = (on(f_rotating), in_contact, engaged);
            let switches = (
                fx_dry,
                fx_mu,
                fx_mu_c,
                fx_stribeck,
                fx_eng_fric,
                fx_weak,
                fx_eng_per,
                fx_per,
            );
            let forces = (f_ax, compression, alpha * f_theta);
            tau_fx = fx.spindle_torque(om[0], wrap, arg, forces, flags, switches, nl);
        }
        let tau = if FX {
            alpha * f_theta + tau_fx
        } else if ENG {
            alpha * f_theta + zero
        } else {
            alpha * f_theta
        };
        let tau = (tau + t_noload).select(on(f_noload), tau);
        let tau_res = max0(tau);

        // --- mechanics (semi-implicit Euler); resistive loads hold instead of reversing ---
        let om_new_r = om[0] + dt_j_rot * (tq[0] - tau_res);
        let load_v = if FX {
            vax.neg_load_torque(f_ax)
        } else {
            vax.neg_gravity_torque
        };
        let om_new_v = om[1] + vax.dt_j * (tq[1] - load_v);
        let hold = om_new_r.simd_lt(zero);
        om = [zero.select(hold, om_new_r), om_new_v];
        let load = clamp_lanes(t_shaft, zero, tau_res).select(hold, tau_res);
        th = [th[0] + dtt * om[0], th[1] + dtt * om[1]];
        if release_any {
            for (i, c) in ctl.iter_mut().enumerate() {
                if c.done || !c.slowed || c.released || c.release_steps == NEVER {
                    continue;
                }
                if om[0].extract(i) == 0.0 {
                    if c.held_from == NEVER {
                        c.held_from = k;
                    } else if k - c.held_from >= c.release_steps {
                        c.released = true;
                        f_released.replace(i, 1.0);
                        target.replace(i, 0.0);
                        om_ref.replace(i, 0.0);
                    }
                } else {
                    c.held_from = NEVER;
                }
            }
        }

        // --- channel sums, and a row every out_every steps ---
        let add = [
            est[0], est[1], t_shaft, load, iq_ref_r, iq_ref_v, iq[0], iq[1], id[0],
        ];
        for (s, x) in sums
            .iter_mut()
            .zip(add)
            .take(if L::ZERO_ID { 8 } else { 9 })
        {
            *s += x;
        }
        if FX {
            sums[9] += f_ax;
        }
        until_out -= 1;
        if until_out == 0 {
            until_out = out_every;
            let t = k as f64 * dt;
            // The channel means, all lanes at once (the scalar path's divisions, lane-wise).
            let n_avg = <T as SimdValue>::splat(out_every as f64);
            let mut means = sums;
            for m in means.iter_mut() {
                *m /= n_avg;
            }
            for (i, c) in ctl.iter_mut().enumerate() {
                if c.done || k > c.n {
                    continue;
                }
                let s: [f64; 10] = [
                    means[0].extract(i),
                    means[1].extract(i),
                    means[2].extract(i),
                    means[3].extract(i),
                    means[4].extract(i),
                    means[5].extract(i),
                    means[6].extract(i),
                    means[7].extract(i),
                    means[8].extract(i),
                    means[9].extract(i),
                ];
                let wrap = if c.contact {
                    th[0].extract(i) - th_at_contact.extract(i)
                } else {
                    0.0
                };
                let row = row_of(
                    t,
                    &s,
                    [th[0].extract(i), th[1].extract(i)],
                    [
                        om[0].extract(i),
                        om[1].extract(i),
                        if DIST {
                            // The scalar row's (TAU f) t + per_rev theta + phase. Its sine
                            // goes into the step's cache: without a time term the next
                            // step's argument is this one.
                            let a = dist_w.extract(i) * t
                                + dist_pr.extract(i) * th[0].extract(i)
                                + dist_ph.extract(i);
                            if a.to_bits() != dist_bits[i] {
                                dist_bits[i] = a.to_bits();
                                dist_val.replace(i, dist_amp.extract(i) * sin1(a));
                            }
                            om[0].extract(i) + dist_val.extract(i)
                        } else {
                            om[0].extract(i) + 0.0
                        },
                    ],
                    [vaxes[i].s_screw, y_ref.extract(i), wrap, om_ref.extract(i)],
                );
                if !push_row(c, &row, t) {
                    continue;
                }
                if c.early {
                    if k == c.k_end {
                        c.steps_done = k;
                        c.done = true;
                        c.toggles = cl.toggles(i);
                        continue;
                    }
                    // A disturbance that reads the time keeps the lane moving until the
                    // drive is off (as in the scalar loop).
                    let dist_in_time = DIST && c.inp.params.speed_dist_freq != 0.0;
                    if c.k_end == NEVER
                        && c.next_event == NEVER
                        && (!dist_in_time || c.released)
                        && lane_bits!(i) == c.settled_from
                    {
                        let k_e = k.saturating_add(c.early_steps);
                        c.k_end = k_e
                            .div_euclid(out_every_k)
                            .saturating_add(i64::from(k_e.rem_euclid(out_every_k) != 0))
                            .saturating_mul(out_every_k)
                            .min(c.n);
                    }
                }
            }
            sums = [zero; 10];
        }
        // A lane asked to fork stops after the step before its contact, with its state
        // as the scalar loop's fork holds it (`time_loop::run`, `k == k_fork`).
        if k == next_fork {
            if let Some(out) = forks.as_deref_mut() {
                for (i, c) in ctl.iter_mut().enumerate() {
                    if c.done || c.k_fork != k {
                        continue;
                    }
                    let Some(cl_i) = cl.lane(i, &loops[i]) else {
                        c.done = true;
                        continue;
                    };
                    let x = |v: T| v.extract(i);
                    let pair = |a: T, b: T| Pair::new(a.extract(i), b.extract(i));
                    let mut pi = pis[i];
                    pi.integ = pair(pi_r.integ, pi_v.integ);
                    let mut data = std::mem::take(&mut c.data);
                    data.truncate(c.rows_done * N_OUT);
                    out[i] = Some(Box::new(Fork {
                        k,
                        wall_s: wall.elapsed().as_secs_f64() / nl as f64,
                        rows: c.rows_done,
                        data,
                        th: pair(th[0], th[1]),
                        om: pair(om[0], om[1]),
                        th_at_contact: x(th_at_contact),
                        om_ref: x(om_ref),
                        tq_f1: x(tq_f1),
                        tq_f2: x(tq_f2),
                        t_trigger: c.t_trigger,
                        t_slowing: c.t_slowing,
                        tq_at_trigger: c.tq_at_trigger,
                        k_slow: c.k_slow,
                        next_event: c.next_event,
                        rotating: c.rotating,
                        contact: c.contact,
                        slowed: c.slowed,
                        armed: c.armed,
                        triggered: c.triggered,
                        target: x(target),
                        held_from: c.held_from,
                        released: c.released,
                        pi,
                        cl: cl_i,
                        // The scalar sums' layout: [est], [shaft, load], [i_q refs],
                        // [i_q], [axial force, i_d rot].
                        acc: ChannelSums::new([
                            pair(sums[0], sums[1]),
                            pair(sums[2], sums[3]),
                            pair(sums[4], sums[5]),
                            pair(sums[6], sums[7]),
                            pair(sums[9], sums[8]),
                        ]),
                        until_out,
                        // A cache: a function of the step alone, looked up again.
                        y_ref_blk: [0.0; REF_BLOCK],
                        ref_i: REF_BLOCK,
                        dist_last: (dist_bits[i], x(dist_val)),
                    }));
                    c.done = true;
                }
            }
            next_fork = soonest(&ctl, |c| c.k_fork);
            if ctl.iter().all(|c| c.done) {
                break;
            }
        }
        // A lane ends on its last step, or ended on a row (early end, divergence).
        if k >= next_end || until_out == out_every {
            let mut all_done = true;
            for (i, c) in ctl.iter_mut().enumerate() {
                if !c.done && k >= c.n {
                    c.done = true;
                    c.toggles = cl.toggles(i);
                }
                all_done &= c.done;
            }
            if all_done {
                break;
            }
            next_end = soonest(&ctl, |c| c.n);
        }
    }

    if forking {
        return Vec::new();
    }
    let wall_s = wall.elapsed().as_secs_f64() / nl as f64;
    ctl.into_iter()
        .map(|c| {
            if let Some(e) = c.err {
                return Err(e);
            }
            let p = &c.inp.params;
            let mut data = c.data;
            let n_rows = if c.steps_done < c.n {
                (c.steps_done / out_every_k) as usize + 1
            } else {
                c.n_rows
            };
            // As many rows as the run has; any it did not write are zeros.
            data.resize(n_rows * N_OUT, 0.0);
            let toggles = c.toggles;
            let mut out = SimOutput {
                n_rows,
                n_cols: N_OUT,
                data,
                summary: Summary {
                    final_wrap_angle_rad: f64::NAN,
                    closure_time_s: f64::NAN,
                    closure_torque_nm: f64::NAN,
                    t_contact_s: c.t_contact,
                    t_trigger_s: c.t_trigger,
                    t_slowing_s: c.t_slowing,
                    t_stop_s: f64::NAN,
                    cycle_time_s: f64::NAN,
                    peak_rot_torque_nm: 0.0,
                    peak_vert_torque_nm: 0.0,
                    slowing_torque_at_trigger_nm: c.tq_at_trigger,
                    max_vert_error_capping_m: 0.0,
                    switching_freq_rot_hz: toggles[0] as f64 / (6.0 * p.t_end),
                    switching_freq_vert_hz: toggles[1] as f64 / (6.0 * p.t_end),
                    stalled: 0.0,
                    steps: c.steps_done as f64,
                    wall_time_s: 0.0,
                },
            };
            summarise(&mut out, p, c.t_contact);
            out.summary.wall_time_s = wall_before + wall_s;
            Ok(out)
        })
        .collect()
}

/// One output row of a lane, as the scalar loop's `emit` builds it. `m`: the channel
/// means, each sum divided by the rows' step count (est rot, est vert, shaft, load, i_q ref rot/vert,
/// i_q rot/vert, i_d rot, axial force: 0 / n_avg off the general path); `om`: [rot, vert, the rotational speed sensor's reading];
/// `geo`: [s_screw, y_ref, wrap angle, om_ref].
#[inline(always)]
fn row_of(t: f64, m: &[f64; 10], th: [f64; 2], om: [f64; 3], geo: [f64; 4]) -> [f64; N_OUT] {
    let [s_screw, y_ref, wrap, om_ref] = geo;
    [
        t,
        s_screw * th[1],
        y_ref,
        s_screw * om[1],
        th[0],
        om[0],
        om[2],
        wrap,
        m[0],
        m[2],
        m[1],
        m[3],
        m[4],
        m[5],
        m[6],
        m[7],
        om_ref,
        m[9],
        m[8],
    ]
}

/// The speed sensor's reading at time `t` of a head at angle `th` and speed `om`, as the
/// scalar loop's row computes it (with its disturbance, or `om + 0`).
#[inline(always)]
fn measured_speed<const DIST: bool>(p: &Params, t: f64, th: f64, om: f64) -> f64 {
    if DIST {
        let arg = TAU * p.speed_dist_freq * t + p.speed_dist_per_rev * th + p.speed_dist_phase;
        om + p.speed_dist_amp * sin1(arg)
    } else {
        om + 0.0
    }
}

/// Checks a row and stores it; false (the lane ended with its error) if it diverged.
fn push_row(c: &mut LaneCtl, row: &[f64; N_OUT], t: f64) -> bool {
    if !row_ok(row, c.om_runaway, c.i_runaway) {
        if let Err(e) = check_row(row, t, c.om_runaway, c.i_runaway) {
            c.err = Some(e);
            c.done = true;
            return false;
        }
    }
    if c.data.len() + N_OUT <= c.n_rows * N_OUT {
        c.data.extend_from_slice(row);
    }
    c.rows_done += 1;
    true
}

/// Runs up to [`LANES`] inputs that share a [`lane_key`] in lockstep, each result exactly
/// that of [`simulate`] (but `wall_time_s`). `force_base`: the baseline kernel whatever
/// the CPU. Inputs that fail their checks give their error; a single valid input, or
/// inputs that do not share a key or are more than [`LANES`], run one at a time.
pub fn simulate_lanes(
    inputs: &[&RunInputs],
    fidelity: Fidelity,
    force_base: bool,
) -> Vec<CoreResult<SimOutput>> {
    let mut out: Vec<Option<CoreResult<SimOutput>>> = inputs.iter().map(|_| None).collect();
    let mut prepared = Vec::with_capacity(inputs.len());
    for (i, inp) in inputs.iter().enumerate() {
        match prepare(inp, fidelity) {
            Ok(x) => prepared.push((i, x)),
            Err(e) => out[i] = Some(Err(e)),
        }
    }
    let key = prepared.first().and_then(|(i, _)| lane_key(inputs[*i]));
    let shared = prepared.iter().all(|(i, _)| lane_key(inputs[*i]) == key);
    if prepared.len() == 1 || !shared || prepared.len() > LANES {
        // Alone: a single run, or runs that cannot share lanes.
        for (i, _) in &prepared {
            out[*i] = Some(simulate(inputs[*i], fidelity));
        }
    } else if let Some(key) = key {
        let idx: Vec<usize> = prepared.iter().map(|(i, _)| *i).collect();
        let results = match fidelity {
            Fidelity::Averaged => {
                let runs = prepared
                    .iter()
                    .filter_map(|(i, (cam, charac, l))| match l {
                        Loop::Lag(l) => Some(LaneRun {
                            inp: inputs[*i],
                            cam,
                            charac,
                            cl: l.clone(),
                        }),
                        Loop::Hysteresis(_) => None,
                    })
                    .collect::<Vec<_>>();
                kernel::<LagLanes<LaneF64>>(runs, None, None, (key.0, key.1), force_base)
            }
            Fidelity::Switching => {
                let runs = prepared
                    .iter()
                    .filter_map(|(i, (cam, charac, l))| match l {
                        Loop::Hysteresis(l) => Some(LaneRun {
                            inp: inputs[*i],
                            cam,
                            charac,
                            cl: (**l).clone(),
                        }),
                        Loop::Lag(_) => None,
                    })
                    .collect::<Vec<_>>();
                kernel::<HystLanes<LaneF64>>(runs, None, None, (key.0, key.1), force_base)
            }
        };
        for (i, r) in idx.into_iter().zip(results) {
            out[i] = Some(r);
        }
    }
    out.into_iter()
        .zip(inputs)
        .map(|(o, inp)| o.unwrap_or_else(|| simulate(inp, fidelity)))
        .collect()
}

/// One run through the lockstep step at `T = f64` (one lane, plain scalar code): the
/// generic step's own check against the scalar time loop. Runs without a [`lane_key`]
/// run the scalar time loop.
pub fn simulate_generic_f64(inp: &RunInputs, fidelity: Fidelity) -> CoreResult<SimOutput> {
    let Some(key) = lane_key(inp) else {
        return simulate(inp, fidelity);
    };
    let (cam, charac, l) = prepare(inp, fidelity)?;
    let (cam, charac) = (&cam, &charac);
    let mut out = match l {
        Loop::Lag(cl) => {
            let runs = vec![LaneRun {
                inp,
                cam,
                charac,
                cl,
            }];
            by_switches!(
                key.0,
                key.1,
                run_lanes::<f64, LagLanes<f64>>(runs, None, None)
            )
        }
        Loop::Hysteresis(cl) => {
            let runs = vec![LaneRun {
                inp,
                cam,
                charac,
                cl: *cl,
            }];
            by_switches!(
                key.0,
                key.1,
                run_lanes::<f64, HystLanes<f64>>(runs, None, None)
            )
        }
    };
    out.pop().unwrap_or_else(|| simulate(inp, fidelity))
}

/// Splits a batch into work items: lockstep chunks of up to [`LANES`] inputs that share a
/// [`lane_key`] (in input order), and single inputs that run alone. Each item lists input
/// indices.
pub(crate) fn lane_chunks(inputs: &[&RunInputs], lanes: usize) -> Vec<Vec<usize>> {
    let mut items = Vec::new();
    let mut open: Vec<(LaneKey, Vec<usize>)> = Vec::new();
    for (i, inp) in inputs.iter().enumerate() {
        match lane_key(inp).filter(|_| lanes > 1) {
            None => items.push(vec![i]),
            Some(key) => match open.iter_mut().find(|(k, _)| *k == key) {
                Some((_, v)) => {
                    v.push(i);
                    if v.len() == lanes {
                        items.push(std::mem::take(v));
                    }
                }
                None => open.push((key, vec![i])),
            },
        }
    }
    items.extend(open.into_iter().map(|(_, v)| v).filter(|v| !v.is_empty()));
    items
}

#[cfg(test)]
mod tests {
    use super::*;
    use simba::simd::AutoF64x4;

    #[test]
    fn lane_helpers_are_the_scalar_ones() {
        let x = AutoF64x4::from([f64::NAN, -3.0, 0.5, 7.0]);
        let c = clamp_lanes(
            x,
            <AutoF64x4 as Lane>::splat(-1.0),
            <AutoF64x4 as Lane>::splat(1.0),
        );
        let want = [f64::NAN, -3.0, 0.5, 7.0].map(|v| clamp(v, -1.0, 1.0));
        for (i, w) in want.iter().enumerate() {
            assert_eq!(c.extract(i).to_bits(), w.to_bits());
        }
    }

    #[test]
    fn max0_is_f64_max() {
        let xs = [
            -0.0,
            0.0,
            f64::NAN,
            -2.0,
            3.0,
            1e-310,
            -1e-310,
            f64::INFINITY,
        ];
        for w in xs.chunks(4) {
            let v: [f64; 4] = w.try_into().unwrap();
            let m = max0(AutoF64x4::from(v));
            for (i, x) in v.iter().enumerate() {
                let want = std::hint::black_box(*x).max(0.0).to_bits();
                assert_eq!(m.extract(i).to_bits(), want, "{x}");
            }
        }
    }
}
