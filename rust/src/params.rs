//! The flat, named parameter set of one simulation run, in SI units.
//!
//! Names are the keys the Python config layer sends; an unknown name is an error, so a
//! misspelt key never passes silently. Parameters without a default are required.

use crate::error::{CoreError, CoreResult};

#[derive(Debug, Clone, Copy, PartialEq)]
enum Check {
    /// finite and > 0
    Pos,
    /// finite and >= 0
    NonNeg,
    /// finite
    Fin,
}

const REQUIRED: f64 = f64::NAN;

macro_rules! params {
    ($( $(#[$doc:meta])* $field:ident : $name:literal = $default:expr, $check:ident; )*) => {
        /// All scalar inputs of a run. See each field for its unit.
        #[derive(Debug, Clone, PartialEq)]
        pub struct Params { $( $(#[$doc])* pub $field: f64, )* }

        /// Every parameter name the core accepts, in declaration order.
        pub const PARAM_NAMES: &[&str] = &[$($name),*];

        const DEFAULTS: &[f64] = &[$($default),*];
        const CHECKS: &[Check] = &[$(Check::$check),*];

        impl Params {
            fn slot(&mut self, name: &str) -> Option<&mut f64> {
                match name {
                    $( $name => Some(&mut self.$field), )*
                    _ => None,
                }
            }
            fn values(&self) -> Vec<f64> { vec![$(self.$field),*] }
            fn with_defaults() -> Self {
                let mut it = DEFAULTS.iter();
                Self { $( $field: *it.next().unwrap_or(&REQUIRED), )* }
            }
        }
    };
}

params! {
    /// Rotational motor pole pairs P [-].
    rot_pole_pairs: "rot_pole_pairs" = REQUIRED, Pos;
    /// Rotational motor stator resistance R [ohm].
    rot_r: "rot_R" = REQUIRED, Pos;
    /// Rotational motor d inductance [H].
    rot_l_d: "rot_Ld" = REQUIRED, Pos;
    /// Rotational motor q inductance [H].
    rot_l_q: "rot_Lq" = REQUIRED, Pos;
    /// Rotational motor PM flux linkage [Wb].
    rot_lambda: "rot_lambda" = REQUIRED, Pos;
    /// Rotor inertia of the spindle motor [kg m^2].
    rot_j_motor: "rot_J_motor" = REQUIRED, Pos;
    /// Head inertia beyond the rotor (shaft, head, chuck) [kg m^2].
    rot_j_head: "rot_J_head" = REQUIRED, NonNeg;
    /// No-load torque of the spindle [Nm].
    rot_t_noload: "rot_T_noload" = REQUIRED, NonNeg;
    /// Rotational current limit [A]; sets the closure torque T = K_t i_q.
    rot_i_lim: "rot_I_lim" = REQUIRED, Pos;
    /// Torque constant the drive uses for its torque estimate [Nm/A] (data sheet).
    rot_kt_nominal: "rot_Kt_nominal" = REQUIRED, Pos;
    /// Vertical motor pole pairs [-].
    vert_pole_pairs: "vert_pole_pairs" = REQUIRED, Pos;
    /// Vertical motor resistance [ohm].
    vert_r: "vert_R" = REQUIRED, Pos;
    /// Vertical motor d inductance [H].
    vert_l_d: "vert_Ld" = REQUIRED, Pos;
    /// Vertical motor q inductance [H].
    vert_l_q: "vert_Lq" = REQUIRED, Pos;
    /// Vertical motor PM flux linkage [Wb].
    vert_lambda: "vert_lambda" = REQUIRED, Pos;
    /// Vertical rotor inertia [kg m^2].
    vert_j_motor: "vert_J_motor" = REQUIRED, Pos;
    /// Moving mass on the ball screw [kg].
    vert_mass: "vert_mass" = REQUIRED, Pos;
    /// Ball-screw lead [m/rev]; s = lead / 2 pi.
    vert_lead: "vert_lead" = REQUIRED, Pos;
    /// Vertical current limit [A].
    vert_i_lim: "vert_I_lim" = REQUIRED, Pos;
    /// Vertical drive torque constant for its estimate [Nm/A].
    vert_kt_nominal: "vert_Kt_nominal" = REQUIRED, Pos;
    /// Gravitational acceleration [m/s^2]; the load m g acts on the vertical axis.
    gravity: "gravity" = 9.81, NonNeg;
    /// DC bus voltage; each inverter leg sits at +-V_dc/2 [V].
    v_dc: "V_dc" = REQUIRED, Pos;
    /// Total hysteresis band of the current controller [A]; a leg switches at band/2.
    band: "band" = 0.1, Pos;
    /// Time constant of the ideal current loop of the averaged fidelity [s].
    current_tau: "current_tau" = 1.0e-4, Pos;
    /// Rotational speed PI proportional gain [A/(rad/s electrical)].
    rot_kp: "rot_kp" = REQUIRED, Pos;
    /// Rotational speed PI integral gain [A/rad electrical].
    rot_ki: "rot_ki" = REQUIRED, NonNeg;
    /// Vertical speed PI proportional gain [A/(rad/s electrical)].
    vert_kp: "vert_kp" = REQUIRED, Pos;
    /// Vertical speed PI integral gain [A/rad electrical].
    vert_ki: "vert_ki" = REQUIRED, NonNeg;
    /// Vertical P position gain on electrical angle [1/s] (seed: 1100).
    vert_kpp: "vert_kpp" = 1100.0, Pos;
    /// Filter of the drive torque estimate used by the slowing logic [s].
    torque_filter: "torque_filter" = 1.0e-3, NonNeg;
    /// Rate limit of the rotational speed reference [rad/s^2]; 0 gives the seed's steps.
    rot_ref_ramp: "rot_ref_ramp" = 0.0, NonNeg;
    /// Integration step [s].
    dt: "dt" = REQUIRED, Pos;
    /// End of the simulated time [s].
    t_end: "t_end" = REQUIRED, Pos;
    /// Output sample period [s].
    out_dt: "out_dt" = 1.0e-3, Pos;
    /// Cam angular speed Omega [rad/s].
    cam_speed: "cam_speed" = REQUIRED, Pos;
    /// Head speed G Omega after rotation start [rad/s].
    omega_head: "omega_head" = REQUIRED, Pos;
    /// Closure (reduced) speed [rad/s].
    omega_closure: "omega_closure" = REQUIRED, NonNeg;
    /// Slowing torque [Nm]: above it, after contact, the reference drops to closure speed.
    t_slow: "T_slow" = REQUIRED, Pos;
    /// Rotation start time, from cam angle 0 [s].
    t_rot_start: "t_rot_start" = REQUIRED, NonNeg;
    /// Contact height of the cap on the thread [m].
    y_contact: "y_contact" = REQUIRED, Fin;
    /// Thread pitch p [m/turn].
    thread_pitch: "thread_pitch" = REQUIRED, Pos;
    /// Torque-load rate alpha (eq. 6.1) [-].
    alpha: "alpha" = 1.0, NonNeg;
    /// Wrap angle after contact at which the thread engages [rad].
    theta_eng: "theta_eng" = 0.0, NonNeg;
    /// End of the measured range of f(theta) [rad]; linear extrapolation beyond it.
    poly_theta_max: "poly_theta_max" = REQUIRED, Pos;
    /// Speed-sensor disturbance amplitude [rad/s] (the controller sees it).
    speed_dist_amp: "speed_dist_amp" = 0.0, NonNeg;
    /// Disturbance frequency in time [Hz].
    speed_dist_freq: "speed_dist_freq" = 0.0, NonNeg;
    /// Disturbance harmonic in head angle [cycles/rev].
    speed_dist_per_rev: "speed_dist_per_rev" = 0.0, NonNeg;
    /// Disturbance phase [rad].
    speed_dist_phase: "speed_dist_phase" = 0.0, Fin;
    /// Drive switch-off: once the head has been held stalled this long after slowing, the
    /// spindle drive is disabled (speed and i_q references 0) [s]; 0 keeps the seed's
    /// reference, which never returns to zero.
    stall_release: "stall_release" = 0.0, NonNeg;
    /// Early end of a run [s]: once the spindle axis has settled for good after the head
    /// stopped (its whole state unchanged from one step to the next, no event pending),
    /// the run ends this long later instead of at `t_end`. 0 (the default) runs to
    /// `t_end`. It must be 0 or at least 0.03 s + 2 out_dt, so that the closure-torque
    /// plateau and the stall test of the summary see the same rows as a full run. Only
    /// the averaged fidelity settles, and only without the speed disturbance and with
    /// the spindle independent of the vertical axis (no axial_load, no
    /// data-driven compression term); otherwise the run goes to `t_end`. What an ended
    /// run's summary covers is documented on [`crate::model::Summary`].
    end_after_stop_s: "end_after_stop_s" = 0.0, NonNeg;
    /// Effect axial_load: axial stiffness of the head-cap compliance [N/m].
    top_load_k: "top_load_k" = 0.0, NonNeg;
    /// Effect top_load_friction (needs axial_load): friction coefficient times effective
    /// radius [m]; mu_r F on the spindle while the thread is engaged.
    top_load_mu_r: "top_load_mu_r" = 0.0, NonNeg;
    /// Effect compression_friction (needs axial_load): friction coefficient times
    /// effective radius [m]; mu_c k (z_cap - y)+ on the spindle while the thread is
    /// engaged, the friction of the axial force beyond its preload.
    top_load_mu_c: "top_load_mu_c" = 0.0, NonNeg;
    /// Effect thread_speed_weakening: the fraction s [-] by which the cap's torque
    /// alpha f(theta) falls at high head speed; the resistant torque gains
    /// -s (1 - exp(-omega / omega_w)) alpha f(theta) while the thread is engaged (0: off).
    thread_weak_s: "thread_weak_s" = 0.0, NonNeg;
    /// Effect thread_speed_weakening: the speed omega_w over which the cap's torque falls
    /// [rad/s].
    thread_weak_omega: "thread_weak_omega" = 1.0, Pos;
    /// Effect axial_load: preload of the head spring, acting from contact [N].
    top_load_preload: "top_load_preload" = 0.0, NonNeg;
    /// Effect viscous_friction: b [Nm s/rad].
    viscous_b: "viscous_b" = 0.0, NonNeg;
    /// Effect coulomb_friction: T_c [Nm], while the head turns.
    coulomb_t: "coulomb_T" = 0.0, NonNeg;
    /// Effect coulomb_friction, its Stribeck part: the extra friction at rest T_S [Nm],
    /// fading with the head speed as T_S exp(-omega / omega_S) (velocity weakening).
    stribeck_t: "stribeck_T" = 0.0, NonNeg;
    /// Effect coulomb_friction: the Stribeck speed omega_S [rad/s].
    stribeck_omega: "stribeck_omega" = 1.0, Pos;
    /// Effect angle_periodic_torque: amplitude [Nm].
    periodic_amp: "periodic_amp" = 0.0, NonNeg;
    /// Effect angle_periodic_torque: harmonic [cycles/rev of the head].
    periodic_harmonic: "periodic_harmonic" = 1.0, Pos;
    /// Effect angle_periodic_torque: phase [rad].
    periodic_phase: "periodic_phase" = 0.0, Fin;
    /// Effect engaged_viscous_friction: b_e [Nm s/rad], b_e omega while the thread is
    /// engaged.
    engaged_viscous_b: "engaged_viscous_b" = 0.0, NonNeg;
    /// Effect engaged_friction: dry friction T_e [Nm] while the thread is engaged
    /// (independent of the axial force).
    engaged_coulomb_t: "engaged_coulomb_T" = 0.0, NonNeg;
    /// Effect engagement_periodic_torque: amplitude A [Nm] of
    /// m + A sin(k (theta_wrap - theta_eng) + phi) while the thread is engaged.
    eng_periodic_amp: "eng_periodic_amp" = 0.0, NonNeg;
    /// Effect engagement_periodic_torque: harmonic k [cycles/rev of the head].
    eng_periodic_harmonic: "eng_periodic_harmonic" = 1.0, Pos;
    /// Effect engagement_periodic_torque: phase phi [rad] at the engagement.
    eng_periodic_phase: "eng_periodic_phase" = 0.0, Fin;
    /// Effect engagement_periodic_torque: mean part m [Nm].
    eng_periodic_mean: "eng_periodic_mean" = 0.0, NonNeg;
    /// Effect slowing_latency: pure delay between the trigger and the speed change [s].
    slowing_delay: "slowing_delay" = 0.0, NonNeg;
    /// Effect slowing_latency: extra first-order filter on the trigger torque [s].
    slowing_filter: "slowing_filter" = 0.0, NonNeg;
    /// Effect torque_constant_scale: real K_t over nominal [-].
    kt_scale: "kt_scale" = 1.0, Pos;
    /// Effect inertia_scale: real spindle inertia over nominal [-].
    inertia_scale: "inertia_scale" = 1.0, Pos;
}

impl Params {
    /// Builds a parameter set from (name, value) pairs, checking names and ranges.
    pub fn from_pairs<'a, I>(pairs: I) -> CoreResult<Self>
    where
        I: IntoIterator<Item = (&'a str, f64)>,
    {
        let mut p = Self::with_defaults();
        let mut given = vec![false; PARAM_NAMES.len()];
        for (name, value) in pairs {
            match p.slot(name) {
                Some(slot) => *slot = value,
                None => {
                    return Err(CoreError::UnknownParameter {
                        name: name.to_string(),
                    })
                }
            }
            if let Some(i) = PARAM_NAMES.iter().position(|n| *n == name) {
                given[i] = true;
            }
        }
        for (i, name) in PARAM_NAMES.iter().enumerate() {
            if DEFAULTS[i].is_nan() && !given[i] {
                return Err(CoreError::MissingParameter {
                    name: name.to_string(),
                });
            }
        }
        p.validate()?;
        Ok(p)
    }

    /// The bits of every parameter, in [`PARAM_NAMES`] order (an exact comparison).
    pub fn bits(&self) -> Vec<u64> {
        self.values().into_iter().map(f64::to_bits).collect()
    }

    /// Sets one parameter by its name (no range check: [`Params::validate`] does that).
    pub fn set(&mut self, name: &str, value: f64) -> CoreResult<()> {
        match self.slot(name) {
            Some(slot) => {
                *slot = value;
                Ok(())
            }
            None => Err(CoreError::UnknownParameter {
                name: name.to_string(),
            }),
        }
    }

    /// Range checks on every parameter, then the cross-parameter checks.
    pub fn validate(&self) -> CoreResult<()> {
        for ((name, v), check) in PARAM_NAMES.iter().zip(self.values()).zip(CHECKS) {
            let ok = match check {
                Check::Pos => v.is_finite() && v > 0.0,
                Check::NonNeg => v.is_finite() && v >= 0.0,
                Check::Fin => v.is_finite(),
            };
            if !ok {
                let reason = match check {
                    Check::Pos => "must be finite and > 0",
                    Check::NonNeg => "must be finite and >= 0",
                    Check::Fin => "must be finite",
                };
                return Err(CoreError::invalid(name, v, reason));
            }
        }
        if self.out_dt < self.dt {
            return Err(CoreError::invalid("out_dt", self.out_dt, "must be >= dt"));
        }
        if self.t_end < self.out_dt {
            return Err(CoreError::invalid("t_end", self.t_end, "must be >= out_dt"));
        }
        if self.t_end / self.dt > 2.0e9 {
            return Err(CoreError::invalid(
                "dt",
                self.dt,
                "too many steps for t_end",
            ));
        }
        // The output table holds t_end / out_dt rows of 19 channels; cap it at 5e6 rows
        // (about 760 MB) so a bad request is an error, not an aborted allocation.
        if self.t_end / self.out_dt > 5.0e6 {
            return Err(CoreError::invalid(
                "out_dt",
                self.out_dt,
                "too many output rows for t_end (max 5e6)",
            ));
        }
        if self.end_after_stop_s != 0.0 && self.end_after_stop_s < 0.03 + 2.0 * self.out_dt {
            return Err(CoreError::invalid(
                "end_after_stop_s",
                self.end_after_stop_s,
                "must be 0 (off) or >= 0.03 s + 2 out_dt",
            ));
        }
        if self.omega_closure > self.omega_head {
            return Err(CoreError::invalid(
                "omega_closure",
                self.omega_closure,
                "must not exceed omega_head",
            ));
        }
        Ok(())
    }

    /// The check of the switching fidelity: one step of the steepest current slope must stay
    /// inside half the band, or the hysteresis loop cannot hold the band.
    pub fn check_switching_step(&self) -> CoreResult<()> {
        let l_min = self
            .rot_l_d
            .min(self.rot_l_q)
            .min(self.vert_l_d)
            .min(self.vert_l_q);
        let di_step = self.v_dc * self.dt / l_min;
        if self.dt > 1.0e-6 + 1e-15 || di_step > 0.5 * self.band {
            return Err(CoreError::invalid(
                "dt",
                self.dt,
                &format!(
                    "too coarse for the switching fidelity: need dt <= 1 us and V_dc dt / L = {di_step:.4} A <= band/2 = {:.4} A",
                    0.5 * self.band
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_name_is_rejected() {
        let e = Params::from_pairs([("rot_RR", 1.0)]).unwrap_err();
        assert_eq!(
            e,
            CoreError::UnknownParameter {
                name: "rot_RR".into()
            }
        );
    }

    #[test]
    fn missing_required_is_named() {
        let e = Params::from_pairs([]).unwrap_err();
        assert_eq!(
            e,
            CoreError::MissingParameter {
                name: "rot_pole_pairs".into()
            }
        );
    }

    #[test]
    fn early_end_is_off_or_long_enough() {
        let mut p = Params::with_defaults();
        for (i, name) in PARAM_NAMES.iter().enumerate() {
            if DEFAULTS[i].is_nan() {
                p.set(name, 1.0).unwrap();
            }
        }
        (p.dt, p.t_end, p.out_dt, p.omega_closure) = (1.0e-4, 2.0, 1.0e-3, 0.5);
        for (v, ok) in [
            (0.0, true),
            (0.032, true),
            (0.5, true),
            (0.031, false),
            (0.01, false),
        ] {
            p.end_after_stop_s = v;
            match p.validate() {
                Ok(()) => assert!(ok, "{v} accepted"),
                Err(CoreError::InvalidParameter { name, .. }) => {
                    assert!(!ok && name == "end_after_stop_s", "{v} refused as {name}")
                }
                Err(e) => panic!("{e}"),
            }
        }
        assert!(p.set("end_after_stop_s", 0.04).is_ok() && p.end_after_stop_s == 0.04);
        assert!(matches!(
            p.set("end_after_stop", 0.04),
            Err(CoreError::UnknownParameter { .. })
        ));
    }

    #[test]
    fn names_are_unique() {
        let mut v: Vec<_> = PARAM_NAMES.to_vec();
        v.sort();
        v.dedup();
        assert_eq!(v.len(), PARAM_NAMES.len());
        assert_eq!(DEFAULTS.len(), PARAM_NAMES.len());
        assert_eq!(CHECKS.len(), PARAM_NAMES.len());
    }
}
