//! The sine of the speed-sensor disturbance, A sin(2 pi f t + n theta + phi), written
//! once for one argument and evaluated lane for lane, so a lockstep step takes the sines of
//! its eight lanes in a few vector instructions instead of eight libm calls.
//!
//! The method is the textbook one: x is reduced by a multiple q of pi/2 (q = round(|x|
//! 2/pi)), in three parts of pi/2 (Cody-Waite: 33 + 33 + 53 bits, the products q P1 and
//! q P2 exact for q < 2^20), and sin or cos of the remainder r in [-pi/4, pi/4] (which
//! one, and the sign, from q mod 4 and the sign of x) is a minimax polynomial: the
//! degree-13 odd and degree-12 even ones of Cephes (S. L. Moshier), each constant written as the shortest decimal of its double, as in
//! the Python reference (`capper_tune.twin.reference_sine`). Every step is a plain
//! IEEE operation (no fused multiply-add: the baseline kernel has none), so a run alone
//! ([`sin1`]) and the same run in lockstep lanes ([`sin_lanes`]), in either kernel, take
//! the same bits, and so does the plain-Python reference, which takes the same
//! polynomial (`capper_tune.twin.reference_sine`). Against libm's `sin` it differs by a
//! unit or two in the last place at most (`sine_is_libm_to_a_few_ulp` bounds it, 2 ulp of
//! 1 over |x| <= [`REDUCED_MAX`]): a run with the disturbance differs from one with libm's
//! sine by rounding (1e-11 relative in the fit's metrics of test 6). Beyond
//! [`REDUCED_MAX`] every path takes libm's sine, lane by lane.

use super::lanes::Real;
use std::f64::consts::FRAC_2_PI;

/// The largest |x| [rad] the polynomial sine takes; beyond it, libm's (a disturbance of
/// 1 kHz reaches 2 pi 1e3 t = 12,566 rad at t = 2 s). Below it q < 2^16.
pub const REDUCED_MAX: f64 = 1.0e5;

/// pi/2 in three parts: P1 and P2 of 33 significant bits each, P3 the rest rounded
/// (P1 + P2 + P3 is pi/2 to 1e-37).
const P1: f64 = 1.5707963267341256;
const P2: f64 = 6.077100506303966e-11;
const P3: f64 = 2.0222662487959506e-21;
/// 1.5 2^52: y + SHIFT - SHIFT rounds y to the nearest integer (ties to even) for
/// |y| < 2^51, and the low bits of y + SHIFT are that integer.
const SHIFT: f64 = 6755399441055744.0;
/// sin r = r + r^3 S(r^2), highest coefficient first.
const S: [f64; 6] = [
    1.5896230157654656e-10,
    -2.5050747762857807e-8,
    2.7557313621385722e-6,
    -1.984126982958954e-4,
    8.333333333322118e-3,
    -1.666666666666663e-1,
];
/// cos r = 1 - r^2/2 + r^4 C(r^2), highest coefficient first.
const C: [f64; 6] = [
    -1.1358536521387682e-11,
    2.087570084197473e-9,
    -2.755731417929674e-7,
    2.4801587288851704e-5,
    -1.3888888888873056e-3,
    4.1666666666666595e-2,
];

/// Horner's scheme, highest coefficient first.
#[inline(always)]
fn horner(c: &[f64; 6], z: f64) -> f64 {
    let mut acc = c[0];
    for ck in &c[1..] {
        acc = acc * z + *ck;
    }
    acc
}

/// The polynomial sine of one argument with |x| <= [`REDUCED_MAX`] (or NaN, which gives
/// NaN).
#[inline(always)]
fn sin_reduced(x: f64) -> f64 {
    let xa = x.abs();
    let t = xa * FRAC_2_PI + SHIFT;
    let q = t - SHIFT;
    let quadrant = t.to_bits();
    let r = ((xa - q * P1) - q * P2) - q * P3;
    let z = r * r;
    let sin_r = r + r * z * horner(&S, z);
    let cos_r = (1.0 - 0.5 * z) + z * z * horner(&C, z);
    let v = if quadrant & 1 != 0 { cos_r } else { sin_r };
    // sin(x) = sign(x) (-1)^(q/2 rounded down) [sin r or cos r]
    let flip = ((quadrant >> 1) ^ (x.to_bits() >> 63)) & 1;
    f64::from_bits(v.to_bits() ^ (flip << 63))
}

/// sin(x) [-] of one argument x [rad], in the operations of [`sin_lanes`].
#[inline]
pub fn sin1(x: f64) -> f64 {
    if x.abs() <= REDUCED_MAX || x.is_nan() {
        sin_reduced(x)
    } else {
        x.sin()
    }
}

/// sin(x) [-] of every lane of x [rad], lane for lane [`sin1`]: the polynomial in all
/// lanes at once, libm's sine in a lane beyond [`REDUCED_MAX`].
#[inline(always)]
pub(crate) fn sin_lanes<T: Real>(x: T) -> T {
    let mut out = x;
    let mut far = false;
    for i in 0..T::LANES {
        let xi = x.extract(i);
        far |= xi.abs() > REDUCED_MAX;
        out.replace(i, sin_reduced(xi));
    }
    if far {
        for i in 0..T::LANES {
            out.replace(i, sin1(x.extract(i)));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::lanes::LaneF64;
    use nalgebra::SimdValue;

    /// Distance in units in the last place between two finite doubles of the same sign,
    /// or across zero through the subnormals.
    fn ulps(a: f64, b: f64) -> u64 {
        let key = |x: f64| {
            let i = x.to_bits() as i64;
            if i < 0 {
                i64::MIN - i
            } else {
                i
            }
        };
        key(a).abs_diff(key(b))
    }

    /// The polynomial sine is libm's to 2 ulp of 1 (|Δ| <= 2 2^-52, with |sin| <= 1) on
    /// 400,000 arguments over the disturbance's range, and to 2 ulp of the value itself
    /// where |x| < 1 (measured on 8 million: 1 and 2); an odd function; NaN for NaN and infinities.
    #[test]
    fn sine_is_libm_to_a_few_ulp() {
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut worst_abs = 0.0f64;
        let mut worst_ulp = 0u64;
        for k in 0..400_000 {
            let span = [1.0, 10.0, 1.0e3, REDUCED_MAX][k % 4];
            let x = (2.0 * next() - 1.0) * span;
            let (s, l) = (sin1(x), x.sin());
            worst_abs = worst_abs.max((s - l).abs());
            if x.abs() < 1.0 {
                worst_ulp = worst_ulp.max(ulps(s, l));
            }
            assert_eq!(sin1(-x).to_bits(), (-s).to_bits(), "odd at {x}");
        }
        eprintln!("sine vs libm: worst abs {worst_abs:e} ({:.2} x eps), worst ulp for abs(x) < 1: {worst_ulp}", worst_abs / f64::EPSILON);
        assert!(
            worst_abs <= 2.0 * f64::EPSILON,
            "worst |sin - libm| = {worst_abs:e}"
        );
        assert!(worst_ulp <= 2, "worst ulp for |x| < 1: {worst_ulp}");
        assert!(worst_abs > 0.0, "it is not libm's sine (nothing to bound)");
        for x in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            assert!(sin1(x).is_nan(), "sin({x}) = {}", sin1(x));
        }
        assert_eq!(sin1(0.0).to_bits(), 0.0f64.to_bits());
        // 2/pi is the double the Python reference writes as 0.6366197723675814
        assert_eq!(FRAC_2_PI.to_bits(), 0x3FE4_5F30_6DC9_C883);
        assert_eq!(sin1(2.0e5), 2.0e5f64.sin(), "beyond the reduction: libm's");
        // the quadrants: sin at k pi/2 + 0.1 against the exact values' neighbourhood
        for k in -8..8 {
            let x = k as f64 * std::f64::consts::FRAC_PI_2 + 0.1;
            assert!(
                (sin1(x) - x.sin()).abs() <= 2.0 * f64::EPSILON,
                "quadrant {k}"
            );
        }
    }

    /// Lane i of the eight-lane sine is sin1 of lane i, bit for bit, whatever the other
    /// lanes hold (reduced, beyond the reduction, NaN).
    #[test]
    fn lanes_are_sin1_bit_for_bit() {
        let xs = [0.3, -2.5e4, 7.0e5, f64::NAN, 1.0e-300, 3.0, -0.0, 99_999.0];
        let mut x = <LaneF64 as SimdValue>::splat(0.0);
        for (i, v) in xs.iter().enumerate() {
            x.replace(i, *v);
        }
        let s = sin_lanes(x);
        for (i, v) in xs.iter().enumerate() {
            assert_eq!(s.extract(i).to_bits(), sin1(*v).to_bits(), "lane {i} ({v})");
        }
        assert_eq!(sin_lanes(0.3f64).to_bits(), sin1(0.3).to_bits());
    }
}
