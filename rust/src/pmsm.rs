//! Permanent-magnet synchronous machine in the rotor dq frame (seed eq. 3.13, 3.17).
//!
//! v_q = R i_q + L_q di_q/dt + omega_e L_d i_d + omega_e lambda
//! v_d = R i_d + L_d di_d/dt - omega_e L_q i_q
//! T   = 1.5 P [lambda + (L_d - L_q) i_d] i_q

use crate::error::{CoreError, CoreResult};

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
    fn validation_names_parameter() {
        let mut m = motor();
        m.l_q = 0.0;
        let e = m.validate("rot").unwrap_err();
        assert!(matches!(e, CoreError::InvalidParameter { ref name, .. } if name == "rot_Lq"));
    }
}
