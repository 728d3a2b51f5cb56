//! Amplitude-invariant Park/Clarke transforms (seed eq. 3.14), in the seed's convention:
//! the q axis is projected on cos(theta_e), the d axis on sin(theta_e).

/// sqrt(3)/2
pub const SQRT3_2: f64 = 0.866_025_403_784_438_6;

/// cos and sin of the three phase angles theta_e, theta_e - 2pi/3, theta_e + 2pi/3,
/// from (cos theta_e, sin theta_e).
#[inline(always)]
pub fn phase_trig(c: f64, s: f64) -> ([f64; 3], [f64; 3]) {
    let cb = -0.5 * c + SQRT3_2 * s; // cos(theta - 2pi/3)
    let cc = -0.5 * c - SQRT3_2 * s; // cos(theta + 2pi/3)
    let sb = -0.5 * s - SQRT3_2 * c; // sin(theta - 2pi/3)
    let sc = -0.5 * s + SQRT3_2 * c; // sin(theta + 2pi/3)
    ([c, cb, cc], [s, sb, sc])
}

/// abc -> (q, d), amplitude invariant, eq. 3.14. The zero-sequence part drops out.
#[inline(always)]
pub fn park(abc: [f64; 3], c: f64, s: f64) -> (f64, f64) {
    let (cs, ss) = phase_trig(c, s);
    let q = (2.0 / 3.0) * (cs[0] * abc[0] + cs[1] * abc[1] + cs[2] * abc[2]);
    let d = (2.0 / 3.0) * (ss[0] * abc[0] + ss[1] * abc[1] + ss[2] * abc[2]);
    (q, d)
}

/// (q, d) -> abc, the inverse of [`park`] for balanced sets.
#[inline(always)]
pub fn inverse_park(q: f64, d: f64, c: f64, s: f64) -> [f64; 3] {
    let (cs, ss) = phase_trig(c, s);
    [
        q * cs[0] + d * ss[0],
        q * cs[1] + d * ss[1],
        q * cs[2] + d * ss[2],
    ]
}

/// Rotates the unit phasor (c, s) by a small angle `delta` [rad] with a 4th-order series,
/// so the time loop needs no sin/cos call. The caller re-synchronises periodically.
#[inline(always)]
pub fn rotate_small(c: f64, s: f64, delta: f64) -> (f64, f64) {
    let d2 = delta * delta;
    let cd = 1.0 - d2 * (0.5 - d2 / 24.0);
    let sd = delta * (1.0 - d2 / 6.0);
    (c * cd - s * sd, s * cd + c * sd)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn park_round_trip() {
        for k in 0..50 {
            let th = -3.0 + 0.37 * k as f64;
            let (c, s) = (th.cos(), th.sin());
            let (q, d) = (1.3 - 0.05 * k as f64, -0.4 + 0.02 * k as f64);
            let abc = inverse_park(q, d, c, s);
            assert!((abc[0] + abc[1] + abc[2]).abs() < 1e-12, "balanced");
            let (q2, d2) = park(abc, c, s);
            assert!((q - q2).abs() < 1e-12 && (d - d2).abs() < 1e-12);
        }
    }

    #[test]
    fn amplitude_invariant() {
        // A balanced set of amplitude A aligned with the q axis gives q = A, d = 0.
        let a = 2.5;
        let th: f64 = 0.7;
        let abc = [
            a * th.cos(),
            a * (th - 2.0 * std::f64::consts::PI / 3.0).cos(),
            a * (th + 2.0 * std::f64::consts::PI / 3.0).cos(),
        ];
        let (q, d) = park(abc, th.cos(), th.sin());
        assert!((q - a).abs() < 1e-12 && d.abs() < 1e-12);
    }

    #[test]
    fn small_rotation_matches_trig() {
        let (mut c, mut s) = (1.0, 0.0);
        let delta = 1e-3;
        for _ in 0..4096 {
            (c, s) = rotate_small(c, s, delta);
        }
        let th = 4096.0 * delta;
        assert!((c - th.cos()).abs() < 1e-10 && (s - th.sin()).abs() < 1e-10);
    }
}
