//! The current loops and the inverter, both axes side by side in [`Pair`] lanes
//! [rotational, vertical]: the ideal loop of the averaged fidelity (a first-order lag of
//! i_q towards its reference) and the switching fidelity's per-phase hysteresis control of
//! a two-level inverter feeding the dq PMSM equations (seed eq. 3.13, section 3.3).

use crate::params::Params;
use crate::pmsm::{DqPair, DqStepper, PmsmParams};
use crate::transforms::{phase_trig, rotate_small, Lane, Mask, Pair};

/// A current loop advances the q/d currents of both axes by one step, lanes
/// [rotational, vertical].
pub(crate) trait CurrentLoop: Clone {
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
pub(crate) struct LagLoop {
    pub(crate) a: Pair,
    pub(crate) iq: Pair,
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
pub(crate) struct HysteresisLoop {
    pub(crate) stepper: DqPair,
    pub(crate) pole_pairs: Pair,
    /// band/2 [A].
    pub(crate) half_band: Pair,
    /// -band/2 [A].
    pub(crate) neg_half_band: Pair,
    /// 2/3 * V_dc/2: Park of the leg voltages +-V_dc/2 (the zero sequence drops out).
    pub(crate) v_scale: Pair,
    /// (cos, sin) theta_e.
    pub(crate) c: Pair,
    pub(crate) s: Pair,
    pub(crate) theta_e_last: Pair,
    /// Leg states per phase: the mask is set where the leg sits at -V_dc/2.
    pub(crate) legs: [Mask; 3],
    pub(crate) i_q: Pair,
    pub(crate) i_d: Pair,
    /// Toggle counts per axis, as wrapping sums of the (all-ones = -1) change masks.
    pub(crate) neg_toggles: [u64; 2],
    pub(crate) k: u32,
}

impl HysteresisLoop {
    pub(crate) fn new(m: [PmsmParams; 2], dt: f64, band: f64, v_dc: f64, i_q0: Pair) -> Self {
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

pub(crate) fn motor_params(p: &Params) -> (PmsmParams, PmsmParams) {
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

#[inline(always)]
pub(crate) fn lag_coeff(dt: f64, tau: f64) -> f64 {
    if tau <= 0.0 {
        1.0
    } else {
        1.0 - (-dt / tau).exp()
    }
}
