//! The spindle (rotational) axis: which resistant-torque path a run needs, and whether
//! the two axes are independent.

use crate::effects::Effects;
use crate::params::Params;

/// Whether a run needs the general resistant-torque path: any effect of the library on,
/// an engagement angle, or a torque-constant scale. Off (the common case, every fit's
/// base model), the time loop is compiled without that code: the axial force and the
/// effect torques are exact zeros there, theta - 0 is theta and 1 * T is T, so both paths
/// give the same values.
pub(crate) fn needs_effects(p: &Params, effects: &Effects) -> bool {
    !effects.all_off() || p.theta_eng != 0.0 || p.kt_scale != 1.0
}

/// The resistant-torque path of a run: `Plain` (see [`needs_effects`]), `Engagement`
/// (the general path's values where an engagement angle is all it needs: a sweep's
/// draws), or `General`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum TorquePath {
    Plain,
    Engagement,
    General,
}

pub(crate) fn torque_path(p: &Params, effects: &Effects) -> TorquePath {
    if !needs_effects(p, effects) {
        TorquePath::Plain
    } else if effects.all_off() && p.kt_scale == 1.0 {
        TorquePath::Engagement
    } else {
        TorquePath::General
    }
}

/// Whether the two axes are independent of each other: no axial force (axial_load
/// off: the force is 0 + 0 x compression = 0) and no data-driven term on the compression
/// (which reads the head height). Then the spindle's lane never reads the vertical one,
/// and the vertical lane never reads the spindle's.
pub(crate) fn axes_independent(p: &Params, dd_coeffs: &[f64]) -> bool {
    let i_comp = crate::effects::DATA_DRIVEN_FEATURES.len() - 1;
    p.top_load_k == 0.0
        && p.top_load_preload == 0.0
        && dd_coeffs.get(i_comp).is_none_or(|c| *c == 0.0)
}
