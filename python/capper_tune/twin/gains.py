"""Speed-PI design by the symmetric optimum (seed section 3.4), evaluated by the core:
K_ps = 4 / (9 K_g T_wi), K_is = 1 / (27 K_g T_wi^2).
"""

from __future__ import annotations

from capper_tune import _core

__all__ = ["design_speed_pi"]



def design_speed_pi(
    k_t: float, inertia: float, pole_pairs: float, t_i: float, t_omega: float, k_i: float = 1.0
) -> tuple[float, float]:
    """Symmetric-optimum speed PI (seed section 3.4), computed in the core.

    Parameters
    ----------
    k_t : torque constant [Nm/A]
    inertia : total inertia on the motor [kg m^2]
    pole_pairs : P; the loop runs on electrical speed (H_omega = P)
    t_i : current-loop time constant [s]
    t_omega : speed-measurement time constant [s]
    k_i : closed current-loop gain [-]

    Returns
    -------
    (K_ps [A/(rad/s)], K_is [A/rad]): K_ps = 4/(9 K_g T_wi), K_is = 1/(27 K_g T_wi^2),
    K_g = K_i K_t P / J, T_wi = T_omega + T_i.
    """
    return _core.design_speed_pi(k_t, inertia, pole_pairs, t_i, t_omega, k_i)
