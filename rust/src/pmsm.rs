//! Permanent-magnet synchronous machine in the rotor dq frame (seed eq. 3.13, 3.17).
//!
//! v_q = R i_q + L_q di_q/dt + omega_e L_d i_d + omega_e lambda
//! v_d = R i_d + L_d di_d/dt - omega_e L_q i_q
//! T   = 1.5 P [lambda + (L_d - L_q) i_d] i_q

use crate::error::{CoreError, CoreResult};
use crate::transforms::{Lane, Pair};
use nalgebra::{SimdRealField, Vector2};

/// Electrical data of one PMSM. SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PmsmParams {
    /// Pole pairs P [-].
    pub pole_pairs: f64,
    /// Stator resistance R [ohm].
    pub r: f64,
    /// d-axis inductance L_d [H].
    pub l_d: f64,
    /// q-axis inductance L_q [H].
    pub l_q: f64,
    /// Permanent-magnet flux linkage lambda [Wb].
    pub lambda: f64,
}

impl PmsmParams {
    pub fn validate(&self, prefix: &str) -> CoreResult<()> {
        let checks = [
            ("pole_pairs", self.pole_pairs),
            ("R", self.r),
            ("Ld", self.l_d),
            ("Lq", self.l_q),
            ("lambda", self.lambda),
        ];
        for (n, v) in checks {
            if !(v.is_finite() && v > 0.0) {
                return Err(CoreError::invalid(
                    &format!("{prefix}_{n}"),
                    v,
                    "must be finite and > 0",
                ));
            }
        }
        Ok(())
    }

    /// Torque constant K_t = 1.5 P lambda [Nm/A] for i_d = 0.
    #[inline(always)]
    pub fn k_t(&self) -> f64 {
        1.5 * self.pole_pairs * self.lambda
    }

    /// Electromagnetic torque, eq. 3.17 [Nm].
    #[inline(always)]
    pub fn torque(&self, i_q: f64, i_d: f64) -> f64 {
        1.5 * self.pole_pairs * (self.lambda + (self.l_d - self.l_q) * i_d) * i_q
    }
}

/// Eq. 3.17 for both axes with its per-run constants, lanes [rotational, vertical]:
/// T = c_1 [lambda + dL i_d] i_q with c_1 = 1.5 P [-] and dL = L_d - L_q [H], the
/// operations of [`PmsmParams::torque`] in the same order, so the values are identical.
#[derive(Debug, Clone, Copy)]
pub struct TorquePair {
    /// 1.5 P [-].
    pub(crate) c_1: Pair,
    /// lambda [Wb].
    pub(crate) lambda: Pair,
    /// L_d - L_q [H].
    pub(crate) d_l: Pair,
    /// K_t = 1.5 P lambda [Nm/A].
    pub(crate) k_t: Pair,
    /// L_d == L_q on both axes: the reluctance term (L_d - L_q) i_d is an exact zero for
    /// finite i_d, so T = K_t i_q bit for bit.
    pub(crate) non_salient: bool,
}

impl TorquePair {
    pub fn new(rot: &PmsmParams, vert: &PmsmParams) -> Self {
        let d_l = Pair::new(rot.l_d - rot.l_q, vert.l_d - vert.l_q);
        Self {
            c_1: Pair::new(1.5 * rot.pole_pairs, 1.5 * vert.pole_pairs),
            lambda: Pair::new(rot.lambda, vert.lambda),
            d_l,
            k_t: Pair::new(rot.k_t(), vert.k_t()),
            non_salient: d_l == Pair::ZERO,
        }
    }

    /// T at i_d = 0 [Nm]: K_t i_q, equal to [`PmsmParams::torque`]`(i_q, 0.0)`.
    #[inline(always)]
    pub fn at_zero_id(&self, i_q: Pair) -> Pair {
        self.k_t * i_q
    }

    /// T(i_q, i_d) [Nm], equal to [`PmsmParams::torque`] per lane. The salience test is
    /// constant over a run and the finiteness test nearly so (predicted branches): they
    /// take the reluctance term off the current -> torque chain of non-salient machines.
    /// A non-finite i_d takes the full formula, so a diverging run still shows NaN.
    #[inline(always)]
    pub fn torque(&self, i_q: Pair, i_d: Pair) -> Pair {
        if self.non_salient && i_d.abs().lt(Pair::splat(f64::INFINITY)).all() {
            self.k_t * i_q
        } else {
            self.c_1 * (self.lambda + self.d_l * i_d) * i_q
        }
    }
}

/// Precomputed exact-exponential integrator of the dq equations for a fixed step `dt`.
///
/// Over one step the applied voltages and the speed-coupling terms are held; the R-L part
/// is integrated exactly: i(t+dt) = i_ss + (i - i_ss) exp(-R dt / L). This makes the
/// locked-rotor step response exact for any dt.
#[derive(Debug, Clone, Copy)]
pub struct DqStepper {
    pub m: PmsmParams,
    e_d: f64,
    e_q: f64,
    inv_r: f64,
}

impl DqStepper {
    pub fn new(m: PmsmParams, dt: f64) -> Self {
        Self {
            m,
            e_d: (-m.r * dt / m.l_d).exp(),
            e_q: (-m.r * dt / m.l_q).exp(),
            inv_r: 1.0 / m.r,
        }
    }

    /// Advances (i_q, i_d) [A] by one step under (v_q, v_d) [V] at electrical speed
    /// omega_e [rad/s].
    #[inline(always)]
    pub fn step(&self, i_q: f64, i_d: f64, v_q: f64, v_d: f64, omega_e: f64) -> (f64, f64) {
        let m = &self.m;
        let iq_ss = (v_q - omega_e * (m.l_d * i_d + m.lambda)) * self.inv_r;
        let id_ss = (v_d + omega_e * m.l_q * i_q) * self.inv_r;
        (
            iq_ss + (i_q - iq_ss) * self.e_q,
            id_ss + (i_d - id_ss) * self.e_d,
        )
    }
}

/// The exact R-L step of [`DqStepper::step`] on nalgebra vectors, generic over the
/// scalar (f64, or a SIMD type whose lanes are runs), in the same operations and order:
/// i = [i_q, i_d] [A], i_ss = [v_q - omega_e (L_d i_d + lambda), v_d + omega_e L_q i_q] / R,
/// i(t + dt) = i_ss + (i - i_ss) .* [exp(-R dt / L_q), exp(-R dt / L_d)].
#[derive(Debug, Clone, Copy)]
pub struct DqLanes<T> {
    /// L_d [H].
    pub l_d: T,
    /// L_q [H].
    pub l_q: T,
    /// lambda [Wb].
    pub lambda: T,
    /// 1 / R [1/ohm].
    pub inv_r: T,
    /// [exp(-R dt / L_q), exp(-R dt / L_d)] [-].
    pub e: Vector2<T>,
}

impl<T: SimdRealField + Copy> DqLanes<T> {
    /// Advances i = [i_q, i_d] [A] by one step under v = [v_q, v_d] [V] at electrical
    /// speed omega_e [rad/s].
    #[inline(always)]
    pub fn step(&self, i: Vector2<T>, v: Vector2<T>, omega_e: T) -> Vector2<T> {
        let i_ss = Vector2::new(
            (v[0] - omega_e * (self.l_d * i[1] + self.lambda)) * self.inv_r,
            (v[1] + omega_e * self.l_q * i[0]) * self.inv_r,
        );
        i_ss + (i - i_ss).component_mul(&self.e)
    }
}

impl DqLanes<f64> {
    pub fn new(s: &DqStepper) -> Self {
        Self {
            l_d: s.m.l_d,
            l_q: s.m.l_q,
            lambda: s.m.lambda,
            inv_r: s.inv_r,
            e: Vector2::new(s.e_q, s.e_d),
        }
    }
}

/// [`DqStepper`] for both axes, lanes [rotational, vertical]: lane for lane the
/// operations of [`DqStepper::step`].
#[derive(Debug, Clone, Copy)]
pub struct DqPair {
    pub(crate) l_d: Pair,
    pub(crate) l_q: Pair,
    pub(crate) lambda: Pair,
    pub(crate) inv_r: Pair,
    pub(crate) e_d: Pair,
    pub(crate) e_q: Pair,
}

impl DqPair {
    pub fn new(rot: &DqStepper, vert: &DqStepper) -> Self {
        let p = |f: fn(&DqStepper) -> f64| Pair::new(f(rot), f(vert));
        Self {
            l_d: p(|x| x.m.l_d),
            l_q: p(|x| x.m.l_q),
            lambda: p(|x| x.m.lambda),
            inv_r: p(|x| x.inv_r),
            e_d: p(|x| x.e_d),
            e_q: p(|x| x.e_q),
        }
    }

    /// Advances (i_q, i_d) [A] of both axes by one step under (v_q, v_d) [V] at
    /// electrical speeds omega_e [rad/s].
    #[inline(always)]
    pub fn step(&self, i_q: Pair, i_d: Pair, v_q: Pair, v_d: Pair, omega_e: Pair) -> (Pair, Pair) {
        let iq_ss = (v_q - omega_e * (self.l_d * i_d + self.lambda)) * self.inv_r;
        let id_ss = (v_d + omega_e * self.l_q * i_q) * self.inv_r;
        (
            iq_ss + (i_q - iq_ss) * self.e_q,
            id_ss + (i_d - id_ss) * self.e_d,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn motor() -> PmsmParams {
        PmsmParams {
            pole_pairs: 5.0,
            r: 6.0,
            l_d: 0.03,
            l_q: 0.03,
            lambda: 0.12,
        }
    }

    #[test]
    fn torque_constant() {
        let m = motor();
        assert!((m.torque(2.0, 0.0) - 1.5 * 5.0 * 0.12 * 2.0).abs() < 1e-12);
        assert!((m.k_t() - 0.9).abs() < 1e-12);
    }

    #[test]
    fn pairs_match_the_scalar_machine() {
        let a = motor();
        let b = PmsmParams {
            pole_pairs: 4.0,
            r: 4.5,
            l_d: 0.02,
            l_q: 0.03,
            lambda: 0.1,
        };
        let (sa, sb) = (DqStepper::new(a, 1e-6), DqStepper::new(b, 1e-6));
        let dq = DqPair::new(&sa, &sb);
        let tq = TorquePair::new(&a, &b);
        let (mut ia, mut ib) = ((0.1, -0.2), (1.5, 0.3));
        for k in 0..1000 {
            let v = (k % 7) as f64 * 40.0 - 120.0;
            let om = 150.0 - 0.3 * k as f64;
            let (q, d) = dq.step(
                Pair::new(ia.0, ib.0),
                Pair::new(ia.1, ib.1),
                Pair::new(v, -v),
                Pair::new(0.5 * v, 30.0),
                Pair::new(om, 2.0 * om),
            );
            ia = sa.step(ia.0, ia.1, v, 0.5 * v, om);
            ib = sb.step(ib.0, ib.1, -v, 30.0, 2.0 * om);
            assert_eq!((q, d), (Pair::new(ia.0, ib.0), Pair::new(ia.1, ib.1)));
            let t = tq.torque(q, d);
            assert_eq!(t, Pair::new(a.torque(ia.0, ia.1), b.torque(ib.0, ib.1)));
        }
        // Non-salient on both axes: the K_t i_q shortcut is the same value.
        let tq = TorquePair::new(&a, &a);
        let (q, d) = (Pair::new(1.7, -0.4), Pair::new(0.3, -2.5));
        let t = tq.torque(q, d);
        assert_eq!(t, Pair::new(a.torque(1.7, 0.3), a.torque(-0.4, -2.5)));
        assert!(tq.torque(q, Pair::new(f64::NAN, 0.0)).rot().is_nan());
    }

    #[test]
    fn nalgebra_step_is_the_scalar_step() {
        let s = DqStepper::new(motor(), 1e-6);
        let n = DqLanes::new(&s);
        let (mut i, mut iv) = ((0.3, -0.1), Vector2::new(0.3, -0.1));
        for k in 0..500 {
            let (v, om) = ((k % 5) as f64 * 50.0 - 100.0, 40.0 + 0.1 * k as f64);
            i = s.step(i.0, i.1, v, -0.3 * v, om);
            iv = n.step(iv, Vector2::new(v, -0.3 * v), om);
            assert_eq!(
                (i.0.to_bits(), i.1.to_bits()),
                (iv[0].to_bits(), iv[1].to_bits())
            );
        }
    }

    #[test]
    fn validation_names_parameter() {
        let mut m = motor();
        m.l_q = 0.0;
        let e = m.validate("rot").unwrap_err();
        assert!(matches!(e, CoreError::InvalidParameter { ref name, .. } if name == "rot_Lq"));
    }
}
