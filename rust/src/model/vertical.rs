//! The vertical axis: a moving mass on a ball screw driven by its PMSM, y = s theta_m
//! with s = lead / 2 pi [m/rad], under gravity; the cam reference y_ref(Omega t) becomes
//! the motor angle y_ref / s, and a P loop on the electrical angle feeds the speed PI.
//!
//! Generic over the scalar: `f64` for one run, or a SIMD type whose lanes are runs
//! ([`crate::model::lanes`]); every operation is the scalar one, lane for lane.

use crate::params::Params;
use crate::pmsm::PmsmParams;
use std::f64::consts::TAU;

/// The per-run constants of the vertical axis.
#[derive(Debug, Clone, Copy)]
pub(crate) struct VerticalAxis<T> {
    /// Screw lead per radian s = lead / 2 pi [m/rad].
    pub s_screw: T,
    /// 1 / s [rad/m].
    pub inv_s_screw: T,
    /// dt / (J_motor + m s^2) [s/(kg m^2)].
    pub dt_j: T,
    /// Weight m g [N].
    pub weight: T,
    /// Screw torque of gravity alone, s (0 - m g) [Nm], sign turned: the vertical load
    /// without effects.
    pub neg_gravity_torque: T,
    /// Position-loop gain on the electrical angle, K_pp P [1/s].
    pub kpp_e: T,
    /// Pole pairs P [-].
    pub pole_pairs: T,
    /// The i_q that holds the weight, m g s / K_t [A].
    pub g_hold: T,
    /// K_t = 1.5 P lambda [Nm/A].
    pub k_t: T,
}

impl VerticalAxis<f64> {
    pub fn new(p: &Params, m: &PmsmParams) -> Self {
        let s_screw = p.vert_lead / TAU;
        let j_vert = p.vert_j_motor + p.vert_mass * s_screw * s_screw;
        let weight = p.vert_mass * p.gravity;
        let k_t = m.k_t();
        Self {
            s_screw,
            inv_s_screw: 1.0 / s_screw,
            dt_j: p.dt / j_vert,
            weight,
            neg_gravity_torque: -(s_screw * (0.0 - weight)),
            kpp_e: p.vert_kpp * m.pole_pairs,
            pole_pairs: m.pole_pairs,
            g_hold: weight * s_screw / k_t,
            k_t,
        }
    }
}

impl<T: super::lanes::Real> VerticalAxis<T> {
    /// The constants of several runs, lane i from `axes[i]`.
    pub fn gather(axes: &[VerticalAxis<f64>]) -> Self {
        let g = |f: fn(&VerticalAxis<f64>) -> f64| -> T {
            super::lanes::gather(axes.len(), |i| f(&axes[i]))
        };
        Self {
            s_screw: g(|a| a.s_screw),
            inv_s_screw: g(|a| a.inv_s_screw),
            dt_j: g(|a| a.dt_j),
            weight: g(|a| a.weight),
            neg_gravity_torque: g(|a| a.neg_gravity_torque),
            kpp_e: g(|a| a.kpp_e),
            pole_pairs: g(|a| a.pole_pairs),
            g_hold: g(|a| a.g_hold),
            k_t: g(|a| a.k_t),
        }
    }

    /// The P position loop: electrical speed reference omega_e,ref = K_pp P (y_ref / s -
    /// theta_m) [rad/s], from the cam reference y_ref [m] and the motor angle [rad].
    #[inline(always)]
    pub fn omega_e_ref(&self, y_ref: T, theta_m: T) -> T {
        self.kpp_e * (y_ref * self.inv_s_screw - theta_m)
    }

    /// The screw torque of the axial force F_ax [N] and gravity, sign turned,
    /// -(s (F_ax - m g)) [Nm] (added to the motor torque as t + x == t - (-x)).
    #[inline(always)]
    pub fn neg_load_torque(&self, f_ax: T) -> T {
        -(self.s_screw * (f_ax - self.weight))
    }
}
