//! Controllers: the speed PI with clamping and anti-windup, the P position loop, and the
//! symmetric-optimum design of section 3.4.

use crate::transforms::{clamp, Pair};

/// Speed PI controller with output clamp and conditional-integration anti-windup.
///
/// Input: electrical speed error [rad/s]; output: q-axis current reference [A].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PiController {
    /// Proportional gain K_ps [A/(rad/s)].
    pub kp: f64,
    /// Integral gain K_is [A/rad].
    pub ki: f64,
    /// Output limit [A] (symmetric).
    pub limit: f64,
    /// Integrator state [A].
    pub integ: f64,
}

impl PiController {
    pub fn new(kp: f64, ki: f64, limit: f64) -> Self {
        Self {
            kp,
            ki,
            limit,
            integ: 0.0,
        }
    }

    /// One controller update over `dt` [s]; returns the clamped output.
    ///
    /// The integrator stops when the output is saturated and the error would drive it
    /// further into saturation, and it is itself bounded by the limit.
    #[inline(always)]
    pub fn update(&mut self, err: f64, dt: f64) -> f64 {
        let u = self.kp * err + self.integ;
        let sat_hi = u >= self.limit && err > 0.0;
        let sat_lo = u <= -self.limit && err < 0.0;
        if !(sat_hi || sat_lo) {
            self.integ = clamp(self.integ + self.ki * err * dt, -self.limit, self.limit);
        }
        clamp(self.kp * err + self.integ, -self.limit, self.limit)
    }
}

/// The speed PIs of both axes side by side, lanes [rotational, vertical]: lane for lane
/// the operations of [`PiController::update`], without branches (the anti-windup hold is
/// a lane mask), so the two controllers cost one pass of two-wide instructions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PiPair {
    /// K_ps [A/(rad/s)].
    pub(crate) kp: Pair,
    /// K_is [A/rad].
    pub(crate) ki: Pair,
    /// Output limit [A].
    pub(crate) limit: Pair,
    /// -limit [A].
    pub(crate) neg_limit: Pair,
    /// Integrator states [A].
    pub integ: Pair,
}

impl PiPair {
    pub fn new(rot: &PiController, vert: &PiController) -> Self {
        Self {
            kp: Pair::new(rot.kp, vert.kp),
            ki: Pair::new(rot.ki, vert.ki),
            limit: Pair::new(rot.limit, vert.limit),
            neg_limit: Pair::new(-rot.limit, -vert.limit),
            integ: Pair::new(rot.integ, vert.integ),
        }
    }

    /// One update of both controllers over `dt` [s]; returns the clamped outputs [A].
    #[inline(always)]
    pub fn update(&mut self, err: Pair, dt: Pair) -> Pair {
        let kp_err = self.kp * err;
        let u = kp_err + self.integ;
        let zero = Pair::ZERO;
        let sat_hi = u.ge(self.limit).and(err.gt(zero));
        let sat_lo = u.le(self.neg_limit).and(err.lt(zero));
        let integ = (self.integ + self.ki * err * dt).clamp(self.neg_limit, self.limit);
        self.integ = Pair::select(sat_hi.or(sat_lo), self.integ, integ);
        (kp_err + self.integ).clamp(self.neg_limit, self.limit)
    }
}

/// Inputs of the symmetric-optimum design (seed section 3.4).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SoDesign {
    /// Torque constant K_t [Nm/A].
    pub k_t: f64,
    /// Total inertia J seen by the motor [kg m^2].
    pub inertia: f64,
    /// Pole pairs P; the loop runs on electrical speed, so H_omega = P.
    pub pole_pairs: f64,
    /// Closed current-loop gain K_i [-] (1 for an ideal current sensor, H_c = 1).
    pub k_i: f64,
    /// Current-loop time constant T_i [s].
    pub t_i: f64,
    /// Speed-measurement time constant T_omega [s].
    pub t_omega: f64,
}

/// Symmetric-optimum PI gains: K_ps = 4 / (9 K_g T_wi), K_is = 1 / (27 K_g T_wi^2),
/// with K_g = K_i K_m K_t H_omega / T_m = K_i K_t P / J (K_m = 1/B_t, T_m = J/B_t; B_t
/// cancels) and T_wi = T_omega + T_i. Returns (K_ps [A/(rad/s)], K_is [A/rad]).
pub fn design_speed_pi(d: &SoDesign) -> (f64, f64) {
    let k_g = d.k_i * d.k_t * d.pole_pairs / d.inertia;
    let t_wi = d.t_omega + d.t_i;
    (4.0 / (9.0 * k_g * t_wi), 1.0 / (27.0 * k_g * t_wi * t_wi))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn anti_windup_recovers_quickly() {
        let mut pi = PiController::new(0.1, 100.0, 2.0);
        for _ in 0..10_000 {
            pi.update(1000.0, 1e-4); // deep saturation
        }
        assert!(pi.integ <= 2.0 + 1e-12);
        // Error reverses: output must leave saturation at once, not after unwinding.
        let u = pi.update(-30.0, 1e-4);
        assert!(u < 2.0, "u = {u}");
    }

    #[test]
    fn pair_matches_two_scalar_controllers() {
        let mut r = PiController::new(0.3, 0.025, 2.1);
        let mut v = PiController::new(0.24, 201.0, 8.0);
        v.integ = 1.3;
        let mut pair = PiPair::new(&r, &v);
        let dt = 5e-5;
        for k in 0..20_000 {
            // Errors that drive both into and out of saturation, both signs.
            let x = k as f64 * 1e-3;
            let (er, ev) = (
                400.0 * x.sin() + 30.0 * (7.0 * x).cos(),
                90.0 * (3.0 * x).sin(),
            );
            let out = pair.update(Pair::new(er, ev), Pair::new(dt, dt));
            assert_eq!(out.rot().to_bits(), r.update(er, dt).to_bits());
            assert_eq!(out.vert().to_bits(), v.update(ev, dt).to_bits());
            assert_eq!(pair.integ, Pair::new(r.integ, v.integ));
        }
    }

    #[test]
    fn so_design_closed_form() {
        let d = SoDesign {
            k_t: 0.9,
            inertia: 3.1e-4,
            pole_pairs: 5.0,
            k_i: 1.0,
            t_i: 1e-4,
            t_omega: 0.0,
        };
        let (kp, ki) = design_speed_pi(&d);
        let k_g = 0.9 * 5.0 / 3.1e-4;
        assert!((kp - 4.0 / (9.0 * k_g * 1e-4)).abs() < 1e-12);
        assert!((ki - 1.0 / (27.0 * k_g * 1e-8)).abs() / ki < 1e-12);
        // The PI zero sits at 4/(9 T) * 27 T^2 / 1 ... i.e. K_is/K_ps = 1/(12 T_wi).
        assert!((ki / kp - 1.0 / (12.0 * 1e-4)).abs() / (ki / kp) < 1e-12);
    }
}
