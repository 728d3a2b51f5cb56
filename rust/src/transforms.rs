//! Amplitude-invariant Park/Clarke transforms (seed eq. 3.14), in the seed's convention:
//! the q axis is projected on cos(theta_e), the d axis on sin(theta_e); the small-angle
//! rotation of the (cos, sin) phasor; and [`Pair`], two f64 lanes that carry the
//! rotational and the vertical axis side by side through the time loop.
//!
//! The phasor functions are generic over [`Lane`] (f64 or [`Pair`]): a pair runs lane for
//! lane exactly the scalar operations, so both axes advance in one pass (the compiler
//! emits two-wide SSE2 / NEON instructions for them) with the scalar results bit for bit.

use nalgebra::{Matrix2x3, SimdRealField, Vector2, Vector3};
use simba::simd::{AutoF64x4, AutoF64x8, WideF64x4};
use std::ops::{Add, Div, Mul, Neg, Sub};

/// sqrt(3)/2
pub const SQRT3_2: f64 = 0.866_025_403_784_438_6;

/// A number type the phasor formulas run on: f64, or [`Pair`] lane for lane.
pub trait Lane:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self>
{
    /// The constant `x` in every lane.
    fn splat(x: f64) -> Self;
}

impl Lane for f64 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
}

/// Four runs in lockstep (simba's `AutoSimd`): lane-wise IEEE arithmetic.
impl Lane for AutoF64x4 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        <AutoF64x4 as nalgebra::SimdValue>::splat(x)
    }
}

/// Eight runs in lockstep (simba's `AutoSimd`): lane-wise IEEE arithmetic.
impl Lane for AutoF64x8 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        <AutoF64x8 as nalgebra::SimdValue>::splat(x)
    }
}

/// Four runs in lockstep (simba's `WideF64x4`: AVX or two SSE2 registers): lane-wise
/// IEEE arithmetic, masks as blend operands.
impl Lane for WideF64x4 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        <WideF64x4 as nalgebra::SimdValue>::splat(x)
    }
}

/// Two f64 lanes, [rotational axis, vertical axis]. Arithmetic is lane for lane, IEEE
/// exact as in scalar code.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(16))]
pub struct Pair(pub [f64; 2]);

/// Per-lane comparison result: all bits set (true) or clear (false).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(C, align(16))]
pub struct Mask(pub [u64; 2]);

macro_rules! lanewise {
    ($tr:ident, $f:ident, $op:tt) => {
        impl $tr for Pair {
            type Output = Pair;
            #[inline(always)]
            fn $f(self, o: Pair) -> Pair {
                Pair([self.0[0] $op o.0[0], self.0[1] $op o.0[1]])
            }
        }
    };
}
lanewise!(Add, add, +);
lanewise!(Sub, sub, -);
lanewise!(Mul, mul, *);
lanewise!(Div, div, /);

impl Neg for Pair {
    type Output = Pair;
    #[inline(always)]
    fn neg(self) -> Pair {
        Pair([-self.0[0], -self.0[1]])
    }
}

impl Lane for Pair {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        Pair([x, x])
    }
}

#[inline(always)]
fn mask_of(b: bool) -> u64 {
    if b {
        !0
    } else {
        0
    }
}

/// Rust's `f64::clamp` without its `lo <= hi` assertion (the callers' bounds are ordered
/// by construction): NaN passes through.
#[inline(always)]
pub fn clamp(x: f64, lo: f64, hi: f64) -> f64 {
    let x = if x < lo { lo } else { x };
    if x > hi {
        hi
    } else {
        x
    }
}

impl Pair {
    pub const ZERO: Pair = Pair([0.0, 0.0]);

    #[inline(always)]
    pub fn new(rot: f64, vert: f64) -> Self {
        Pair([rot, vert])
    }
    /// The rotational lane.
    #[inline(always)]
    pub fn rot(self) -> f64 {
        self.0[0]
    }
    /// The vertical lane.
    #[inline(always)]
    pub fn vert(self) -> f64 {
        self.0[1]
    }
    #[inline(always)]
    pub fn abs(self) -> Pair {
        Pair([self.0[0].abs(), self.0[1].abs()])
    }
    /// Lane-wise [`clamp`].
    #[inline(always)]
    pub fn clamp(self, lo: Pair, hi: Pair) -> Pair {
        Pair([
            clamp(self.0[0], lo.0[0], hi.0[0]),
            clamp(self.0[1], lo.0[1], hi.0[1]),
        ])
    }
    #[inline(always)]
    pub fn gt(self, o: Pair) -> Mask {
        Mask([mask_of(self.0[0] > o.0[0]), mask_of(self.0[1] > o.0[1])])
    }
    #[inline(always)]
    pub fn ge(self, o: Pair) -> Mask {
        Mask([mask_of(self.0[0] >= o.0[0]), mask_of(self.0[1] >= o.0[1])])
    }
    #[inline(always)]
    pub fn lt(self, o: Pair) -> Mask {
        Mask([mask_of(self.0[0] < o.0[0]), mask_of(self.0[1] < o.0[1])])
    }
    #[inline(always)]
    pub fn le(self, o: Pair) -> Mask {
        Mask([mask_of(self.0[0] <= o.0[0]), mask_of(self.0[1] <= o.0[1])])
    }
    /// Lane-wise `if m { a } else { b }`.
    #[inline(always)]
    pub fn select(m: Mask, a: Pair, b: Pair) -> Pair {
        let f = |m: u64, a: f64, b: f64| f64::from_bits((a.to_bits() & m) | (b.to_bits() & !m));
        Pair([f(m.0[0], a.0[0], b.0[0]), f(m.0[1], a.0[1], b.0[1])])
    }
    /// Lane-wise x * (-1 where `m` is set, +1 elsewhere): a sign flip, exact.
    #[inline(always)]
    pub fn flip(self, m: Mask) -> Pair {
        let f = |x: f64, m: u64| f64::from_bits(x.to_bits() ^ (m & (1 << 63)));
        Pair([f(self.0[0], m.0[0]), f(self.0[1], m.0[1])])
    }
}

impl Mask {
    pub const NONE: Mask = Mask([0, 0]);

    #[inline(always)]
    pub fn and(self, o: Mask) -> Mask {
        Mask([self.0[0] & o.0[0], self.0[1] & o.0[1]])
    }
    #[inline(always)]
    pub fn or(self, o: Mask) -> Mask {
        Mask([self.0[0] | o.0[0], self.0[1] | o.0[1]])
    }
    /// `self & !o`.
    #[inline(always)]
    pub fn and_not(self, o: Mask) -> Mask {
        Mask([self.0[0] & !o.0[0], self.0[1] & !o.0[1]])
    }
    #[inline(always)]
    pub fn xor(self, o: Mask) -> Mask {
        Mask([self.0[0] ^ o.0[0], self.0[1] ^ o.0[1]])
    }
    #[inline(always)]
    pub fn any(self) -> bool {
        (self.0[0] | self.0[1]) != 0
    }
    #[inline(always)]
    pub fn all(self) -> bool {
        (self.0[0] & self.0[1]) == !0
    }
    #[inline(always)]
    pub fn lane(self, i: usize) -> bool {
        self.0[i] != 0
    }
}

/// cos and sin of the three phase angles theta_e, theta_e - 2pi/3, theta_e + 2pi/3,
/// from (cos theta_e, sin theta_e).
#[inline(always)]
pub fn phase_trig<T: Lane>(c: T, s: T) -> ([T; 3], [T; 3]) {
    let (h, k) = (T::splat(-0.5), T::splat(SQRT3_2));
    let cb = h * c + k * s; // cos(theta - 2pi/3)
    let cc = h * c - k * s; // cos(theta + 2pi/3)
    let sb = h * s - k * c; // sin(theta - 2pi/3)
    let sc = h * s + k * c; // sin(theta + 2pi/3)
    ([c, cb, cc], [s, sb, sc])
}

/// The Park rows of the three phases, generic over the scalar (f64, or a SIMD type whose
/// lanes are runs): row q is (cos theta_a, cos theta_b, cos theta_c), row d the sines,
/// theta_a = theta_e, theta_b,c = theta_e -+ 2pi/3, from (cos, sin) theta_e by
/// [`phase_trig`]. `P x` sums the phases in order a, b, c; (2/3) P is the amplitude-
/// invariant abc -> (q, d) of eq. 3.14 and P^T its inverse for balanced sets.
#[inline(always)]
pub fn park_matrix<T: Lane + nalgebra::Scalar>(c: T, s: T) -> Matrix2x3<T> {
    let (cs, ss) = phase_trig(c, s);
    Matrix2x3::new(cs[0], cs[1], cs[2], ss[0], ss[1], ss[2])
}

/// abc -> (q, d) [same unit], amplitude invariant, eq. 3.14: (2/3) P abc. The
/// zero-sequence part drops out.
#[inline(always)]
pub fn park_dq<T: SimdRealField + Lane>(abc: &Vector3<T>, c: T, s: T) -> Vector2<T> {
    park_matrix(c, s) * abc * <T as Lane>::splat(2.0 / 3.0)
}

/// (q, d) -> abc, the inverse of [`park_dq`] for balanced sets: P^T dq.
#[inline(always)]
pub fn inverse_park_dq<T: SimdRealField + Lane>(dq: &Vector2<T>, c: T, s: T) -> Vector3<T> {
    park_matrix(c, s).transpose() * dq
}

/// [`park_dq`] on plain f64 values: (q, d).
#[inline(always)]
pub fn park(abc: [f64; 3], c: f64, s: f64) -> (f64, f64) {
    let dq = park_dq(&Vector3::from(abc), c, s);
    (dq[0], dq[1])
}

/// [`inverse_park_dq`] on plain f64 values.
#[inline(always)]
pub fn inverse_park(q: f64, d: f64, c: f64, s: f64) -> [f64; 3] {
    inverse_park_dq(&Vector2::new(q, d), c, s).into()
}

/// Rotates the unit phasor (c, s) by a small angle `delta` [rad] with a 4th-order series,
/// so the time loop needs no sin/cos call. The caller re-synchronises periodically.
///
/// cos delta = 1 - d2 (1/2 - d2/24), sin delta = delta (1 - d2/6), d2 = delta^2. Both
/// quotients come from one division: d2/24 = (d2/3)/8 and d2/6 = (d2/3)/2 exactly,
/// since scaling by a power of two commutes with rounding (the subnormal range, where it
/// need not, is far below the rounding of the 1/2 and 1 they are taken from).
#[inline(always)]
pub fn rotate_small<T: Lane>(c: T, s: T, delta: T) -> (T, T) {
    let d2 = delta * delta;
    let d2_3 = d2 / T::splat(3.0);
    let cd = T::splat(1.0) - d2 * (T::splat(0.5) - d2_3 * T::splat(0.125));
    let sd = delta * (T::splat(1.0) - d2_3 * T::splat(0.5));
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
    fn one_division_gives_both_quotients() {
        // d2/24 == (d2/3)/8 and d2/6 == (d2/3)/2 bit for bit over the range rotate_small
        // sees (|delta| < 0.05), on a log-uniform spread of d2.
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        for _ in 0..200_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let u = (x >> 11) as f64 / (1u64 << 53) as f64;
            let d2 = 0.0025 * 10f64.powf(-40.0 * u) * (1.0 + u);
            let d2_3 = d2 / 3.0;
            assert_eq!((d2 / 24.0).to_bits(), (d2_3 * 0.125).to_bits(), "d2 {d2:e}");
            assert_eq!((d2 / 6.0).to_bits(), (d2_3 * 0.5).to_bits(), "d2 {d2:e}");
        }
    }

    #[test]
    fn pair_lanes_are_the_scalar_results() {
        let (c, s) = (0.3f64, 0.8f64);
        let (c2, s2) = (-0.6f64, 0.1f64);
        let (d, d2) = (1.3e-4, -2.7e-3);
        let (pc, ps) = rotate_small(Pair::new(c, c2), Pair::new(s, s2), Pair::new(d, d2));
        assert_eq!((pc.rot(), ps.rot()), rotate_small(c, s, d));
        assert_eq!((pc.vert(), ps.vert()), rotate_small(c2, s2, d2));
        let (cs, ss) = phase_trig(Pair::new(c, c2), Pair::new(s, s2));
        let (cs0, ss0) = phase_trig(c, s);
        for x in 0..3 {
            assert_eq!((cs[x].rot(), ss[x].rot()), (cs0[x], ss0[x]));
        }
        let m = Pair::new(1.0, -1.0).lt(Pair::ZERO);
        assert_eq!(Pair::new(2.0, 3.0).flip(m), Pair::new(2.0, -3.0));
        assert_eq!(
            Pair::select(m, Pair::new(1.0, 2.0), Pair::new(3.0, 4.0)),
            Pair::new(3.0, 2.0)
        );
        assert!(clamp(f64::NAN, -1.0, 1.0).is_nan());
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
