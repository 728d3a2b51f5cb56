//! The effect library: physical terms the seed's model lacks, each switched on by its own
//! parameters (all default to "off"). `diagnose` fits them; nothing here post-corrects
//! outputs.
//!
//! Spindle torques from here join the resistant torque and obey its resistive-only hold
//! logic. `axial_load` makes the axial force of the head on the cap, which loads the
//! vertical axis and makes no spindle torque by itself; `top_load_friction` is the
//! friction mu_r F that this force causes on the engaged thread (so it needs
//! `axial_load`: without it F = 0), and `compression_friction` the friction mu_c k x of
//! its compression part alone, the force beyond the preload. `engaged_viscous_friction`, `engaged_friction` and
//! `engagement_periodic_torque` act only while the thread is engaged; the last is locked
//! to the engagement angle, where `angle_periodic_torque` is locked to contact.
//! `thread_speed_weakening` takes a part of the cap's own torque alpha f(theta) away at
//! speed (the thread friction falls with the sliding speed; the tester's curves were
//! taken at 6 rpm).
//! `slowing_latency`, `torque_constant_scale` and `inertia_scale` act inside the model
//! loop (reference generator, motor torque, inertia).

use crate::params::Params;

/// Names of the features of `data_driven_term`, in coefficient order. The resistant
/// torque gains sum_k c_k phi_k [Nm] after contact.
pub const DATA_DRIVEN_FEATURES: &[&str] = &[
    "omega",       // head speed [rad/s]
    "sign_omega",  // sign of the head speed [-]
    "omega_sq",    // head speed squared [rad^2/s^2]
    "f_theta",     // characteristic torque at the wrap angle [Nm]
    "theta_wrap",  // wrap angle since contact [rad]
    "sin_theta",   // sin(theta_wrap)
    "cos_theta",   // cos(theta_wrap)
    "sin_2theta",  // sin(2 theta_wrap)
    "cos_2theta",  // cos(2 theta_wrap)
    "compression", // head below the thread-driven cap height [m]
];

/// The state an effect may look at, per step.
#[derive(Debug, Clone, Copy)]
pub struct EffectState {
    /// Head speed [rad/s], >= 0.
    pub omega: f64,
    /// Wrap angle since contact [rad].
    pub theta_wrap: f64,
    /// alpha-free characteristic f(theta_wrap - theta_eng) [Nm].
    pub f_theta: f64,
    /// Compression of the head-cap compliance [m], >= 0.
    pub compression: f64,
    /// Whether the cap is in contact (t >= t_contact).
    pub contact: bool,
    /// Whether the thread is engaged (theta_wrap >= theta_eng).
    pub engaged: bool,
    /// Whether the spindle has started turning (t >= t_rot_start).
    pub rotating: bool,
}

/// Precomputed effect switches and coefficients of one run.
#[derive(Debug, Clone)]
pub struct Effects {
    top_load_k: f64,
    top_load_mu_r: f64,
    top_load_mu_c: f64,
    top_load_preload: f64,
    viscous_b: f64,
    coulomb_t: f64,
    stribeck_t: f64,
    stribeck_omega: f64,
    periodic_amp: f64,
    periodic_k: f64,
    periodic_phase: f64,
    engaged_viscous_b: f64,
    engaged_coulomb_t: f64,
    eng_periodic_amp: f64,
    eng_periodic_k: f64,
    eng_periodic_phase: f64,
    eng_periodic_mean: f64,
    weak_s: f64,
    weak_omega: f64,
    alpha: f64,
    theta_eng: f64,
    dd: Vec<f64>,
    any_dd: bool,
}

impl Effects {
    pub fn new(p: &Params, dd_coeffs: &[f64]) -> Self {
        let mut dd = vec![0.0; DATA_DRIVEN_FEATURES.len()];
        for (d, c) in dd.iter_mut().zip(dd_coeffs) {
            *d = *c;
        }
        let any_dd = dd.iter().any(|c| *c != 0.0);
        Self {
            top_load_k: p.top_load_k,
            top_load_mu_r: p.top_load_mu_r,
            top_load_mu_c: p.top_load_mu_c,
            top_load_preload: p.top_load_preload,
            viscous_b: p.viscous_b,
            coulomb_t: p.coulomb_t,
            stribeck_t: p.stribeck_t,
            stribeck_omega: p.stribeck_omega,
            periodic_amp: p.periodic_amp,
            periodic_k: p.periodic_harmonic,
            periodic_phase: p.periodic_phase,
            engaged_viscous_b: p.engaged_viscous_b,
            engaged_coulomb_t: p.engaged_coulomb_t,
            eng_periodic_amp: p.eng_periodic_amp,
            eng_periodic_k: p.eng_periodic_harmonic,
            eng_periodic_phase: p.eng_periodic_phase,
            eng_periodic_mean: p.eng_periodic_mean,
            weak_s: p.thread_weak_s,
            weak_omega: p.thread_weak_omega,
            alpha: p.alpha,
            theta_eng: p.theta_eng,
            dd,
            any_dd,
        }
    }

    /// Every effect of the library is off: the axial force and the extra spindle torque
    /// are exact zeros.
    pub fn all_off(&self) -> bool {
        self.top_load_k == 0.0
            && self.top_load_mu_r == 0.0
            && self.top_load_mu_c == 0.0
            && self.top_load_preload == 0.0
            && self.viscous_b == 0.0
            && self.coulomb_t == 0.0
            && self.stribeck_t == 0.0
            && self.periodic_amp == 0.0
            && self.weak_s == 0.0
            && !self.engaged_friction_on()
            && !self.eng_periodic_on()
            && !self.any_dd
    }

    /// `engaged_viscous_friction` or `engaged_friction` is on.
    #[inline(always)]
    fn engaged_friction_on(&self) -> bool {
        self.engaged_viscous_b != 0.0 || self.engaged_coulomb_t != 0.0
    }

    /// `engagement_periodic_torque` is on (its amplitude or its mean part).
    #[inline(always)]
    fn eng_periodic_on(&self) -> bool {
        self.eng_periodic_amp != 0.0 || self.eng_periodic_mean != 0.0
    }

    /// Axial force of the head on the cap [N] (axial_load): the head spring's
    /// preload once the head touches the cap, plus its stiffness times the compression.
    #[inline(always)]
    pub fn axial_force(&self, compression: f64, contact: bool) -> f64 {
        if contact {
            self.top_load_preload + self.top_load_k * compression
        } else {
            0.0
        }
    }

    /// Extra resistant torque on the spindle [Nm] (may be negative for the periodic term;
    /// the caller clamps the total resistant torque at zero).
    #[inline(always)]
    pub fn spindle_torque(&self, s: &EffectState, f_axial: f64) -> f64 {
        let mut tau = 0.0;
        if s.rotating {
            tau += self.coulomb_t + self.viscous_b * s.omega;
            if self.stribeck_t != 0.0 {
                // Stribeck: friction rises towards rest, T_S exp(-omega / omega_S); at rest it
                // is the breakaway torque the hold logic resists with.
                tau += self.stribeck_t * (-s.omega / self.stribeck_omega).exp();
            }
        }
        if s.contact {
            if s.engaged {
                // The axial force loads the engaged thread flanks (top_load_friction).
                tau += self.top_load_mu_r * f_axial;
                if self.top_load_mu_c != 0.0 {
                    // mu_c k (z_cap - y)+ [Nm]: the friction of the compression force
                    // alone, the axial force beyond its preload (compression_friction).
                    tau += self.top_load_mu_c * (self.top_load_k * s.compression);
                }
                if self.engaged_friction_on() {
                    // T_e + b_e omega [Nm]: friction of the engaged thread.
                    tau += self.engaged_coulomb_t + self.engaged_viscous_b * s.omega;
                }
                if self.weak_s != 0.0 {
                    // -s (1 - exp(-omega / omega_w)) alpha f(theta) [Nm]: the cap's torque
                    // as the tester took it at rest, falling by up to s at speed
                    // (thread_speed_weakening); 1 - exp(-x) as -expm1(-x).
                    tau += self.weak_s
                        * (-s.omega / self.weak_omega).exp_m1()
                        * (self.alpha * s.f_theta);
                }
                if self.eng_periodic_on() {
                    // m + A sin(k (theta_wrap - theta_eng) + phi) [Nm], locked to the
                    // engagement.
                    tau += self.eng_periodic_mean
                        + self.eng_periodic_amp
                            * (self.eng_periodic_k * (s.theta_wrap - self.theta_eng)
                                + self.eng_periodic_phase)
                                .sin();
                }
            }
            if self.periodic_amp != 0.0 {
                tau += self.periodic_amp
                    * (self.periodic_k * s.theta_wrap + self.periodic_phase).sin();
            }
            if self.any_dd {
                tau += self.data_driven(s);
            }
        }
        tau
    }

    fn data_driven(&self, s: &EffectState) -> f64 {
        let th = s.theta_wrap;
        let phi = [
            s.omega,
            if s.omega > 0.0 { 1.0 } else { 0.0 },
            s.omega * s.omega,
            s.f_theta,
            th,
            th.sin(),
            th.cos(),
            (2.0 * th).sin(),
            (2.0 * th).cos(),
            s.compression,
        ];
        phi.iter().zip(&self.dd).map(|(a, b)| a * b).sum()
    }
}

/// Height of the cap driven by the thread [m]: it sits at the contact height until the
/// thread engages, then descends one pitch per turn, down to the neck ring at 0.
/// `pitch_per_rad` is p / 2 pi [m/rad].
#[inline(always)]
pub fn cap_height(y_contact: f64, pitch_per_rad: f64, theta_wrap: f64, theta_eng: f64) -> f64 {
    (y_contact - pitch_per_rad * (theta_wrap - theta_eng).max(0.0)).max(0.0)
}
