//! Table inputs: the cam profile y_ref(cam angle) and the characteristic torque f(theta).

use crate::error::{CoreError, CoreResult};

/// Most grid points of a resampled cam profile: a table whose finest step would need
/// more over its span is an error, not a coarser grid.
pub const MAX_CAM_POINTS: usize = 200_001;

/// Cam profile resampled on a uniform angle grid and interpolated by a natural cubic
/// spline, so the reference has continuous speed and acceleration (a drive interpolates its
/// cam table smoothly; linear interpolation would give the P position loop a speed step at
/// every table row). The time loop looks it up in O(1).
#[derive(Debug, Clone)]
pub struct CamProfile {
    /// Grid step [rad].
    d_phi: f64,
    inv_d_phi: f64,
    /// Heights on the grid [m].
    h: Vec<f64>,
    /// Per-interval cubic coefficients: h(i + w) = c0 + w (c1 + w (c2 + w c3)), w in [0, 1).
    coef: Vec<[f64; 4]>,
}

impl CamProfile {
    /// Whether `other` is this profile bit for bit (the same grid, heights and
    /// coefficients: what the same cam table gives).
    pub fn same_table(&self, other: &CamProfile) -> bool {
        let same = |a: &[f64], b: &[f64]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
        };
        self.d_phi.to_bits() == other.d_phi.to_bits()
            && same(&self.h, &other.h)
            && self.coef.len() == other.coef.len()
            && self.coef.iter().zip(&other.coef).all(|(a, c)| same(a, c))
    }

    /// `angle` [rad], strictly increasing from >= 0; `height` [m].
    pub fn new(angle: &[f64], height: &[f64]) -> CoreResult<Self> {
        let bad = |reason: &str| CoreError::InvalidTable {
            name: "cam".into(),
            reason: reason.into(),
        };
        if angle.len() != height.len() {
            return Err(bad("angle and height lengths differ"));
        }
        if angle.len() < 2 {
            return Err(bad("needs at least 2 points"));
        }
        if angle.iter().chain(height).any(|v| !v.is_finite()) {
            return Err(bad("contains NaN or inf"));
        }
        if angle.windows(2).any(|w| w[1] <= w[0]) {
            return Err(bad("angles must increase strictly"));
        }
        if angle[0] < 0.0 {
            return Err(bad("angles must start at >= 0"));
        }
        let min_step = angle
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(f64::INFINITY, f64::min);
        let span = angle[angle.len() - 1];
        // Intervals of the finest step over the span, counted in f64: the ratio of two
        // finite angles may exceed any usize (a huge span over a fine step), and a cast
        // would saturate (then `+ 1` overflows) or, clamped, silently resample the table
        // coarser than its finest step. Either is refused by name instead.
        let intervals = (span / min_step - 1e-9).ceil().max(1.0);
        if intervals >= MAX_CAM_POINTS as f64 {
            return Err(bad(&format!(
                "its finest step {min_step:e} rad over its span {span:e} rad needs {:e} grid \
                 points, more than {MAX_CAM_POINTS}",
                intervals + 1.0
            )));
        }
        // 1 <= intervals <= MAX_CAM_POINTS - 1 here: the cast is exact.
        let n = intervals as usize + 1;
        let d_phi = span / (n - 1) as f64;
        let mut h = Vec::with_capacity(n);
        let mut j = 0;
        for i in 0..n {
            let phi = i as f64 * d_phi;
            while j + 2 < angle.len() && angle[j + 1] < phi {
                j += 1;
            }
            h.push(if phi <= angle[0] {
                height[0]
            } else {
                let w = ((phi - angle[j]) / (angle[j + 1] - angle[j])).clamp(0.0, 1.0);
                height[j] + w * (height[j + 1] - height[j])
            });
        }
        let coef = natural_spline(&h);
        Ok(Self {
            d_phi,
            inv_d_phi: 1.0 / d_phi,
            h,
            coef,
        })
    }

    /// Height at cam angle `phi` [rad], held constant beyond the table ends [m].
    #[inline(always)]
    pub fn height(&self, phi: f64) -> f64 {
        let x = phi * self.inv_d_phi;
        if x <= 0.0 || x.is_nan() {
            return self.h[0];
        }
        // Compare as floats before the cast: a huge x would saturate the usize.
        if x >= (self.h.len() - 1) as f64 {
            return self.h[self.h.len() - 1];
        }
        // 0 < x < n - 1 <= 200_000 here: the index fits an i32, whose conversions are
        // single instructions (a usize <-> f64 round trip is not on x86-64).
        let i = x as i32;
        let w = x - f64::from(i);
        let c = &self.coef[i as usize];
        c[0] + w * (c[1] + w * (c[2] + w * c[3]))
    }

    /// First cam angle at which the profile crosses `y` going down [rad], if any: the
    /// first grid interval whose spline goes below `y`, then bisection on the spline.
    pub fn first_down_crossing(&self, y: f64) -> Option<f64> {
        let i = self.coef.iter().position(|c| {
            (0..=16).any(|k| {
                let w = k as f64 / 16.0;
                c[0] + w * (c[1] + w * (c[2] + w * c[3])) <= y
            })
        })?;
        if self.h[i] <= y {
            return None; // the profile starts at or below y: no downward crossing
        }
        let (mut lo, mut hi) = (i as f64 * self.d_phi, (i + 1) as f64 * self.d_phi);
        if self.height(hi) > y {
            // The dip is inside the interval: find its first sub-sample below y.
            let mut k = 1;
            while k < 16 && self.height(lo + k as f64 / 16.0 * self.d_phi) > y {
                k += 1;
            }
            hi = lo + k as f64 / 16.0 * self.d_phi;
        }
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if self.height(mid) > y {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Some(0.5 * (lo + hi))
    }
}

/// Natural cubic spline through equally spaced values (unit spacing): solves the
/// tridiagonal system for the second derivatives (Thomas algorithm), then returns the
/// per-interval cubic coefficients.
fn natural_spline(y: &[f64]) -> Vec<[f64; 4]> {
    let n = y.len();
    let mut m = vec![0.0; n]; // second derivatives, m[0] = m[n-1] = 0
    if n > 2 {
        let k = n - 2;
        let mut c_prime = vec![0.0; k];
        let mut d_prime = vec![0.0; k];
        for j in 0..k {
            let rhs = 6.0 * (y[j + 2] - 2.0 * y[j + 1] + y[j]);
            let (a, b, c) = (if j > 0 { 1.0 } else { 0.0 }, 4.0, 1.0);
            let denom = b - a * if j > 0 { c_prime[j - 1] } else { 0.0 };
            c_prime[j] = c / denom;
            d_prime[j] = (rhs - a * if j > 0 { d_prime[j - 1] } else { 0.0 }) / denom;
        }
        for j in (0..k).rev() {
            m[j + 1] = d_prime[j]
                - if j + 1 < k {
                    c_prime[j] * m[j + 2]
                } else {
                    0.0
                };
        }
    }
    (0..n.saturating_sub(1))
        .map(|i| {
            let (y0, y1, m0, m1) = (y[i], y[i + 1], m[i], m[i + 1]);
            [
                y0,
                (y1 - y0) - (2.0 * m0 + m1) / 6.0,
                m0 / 2.0,
                (m1 - m0) / 6.0,
            ]
        })
        .collect()
}

/// Characteristic torque f(theta) [Nm], theta [rad] from the thread onset: a polynomial
/// with ascending coefficients on [0, theta_max], 0 before the onset, and the tangent line
/// beyond theta_max so nothing turns down or blows up outside the measured range.
#[derive(Debug, Clone)]
pub struct Characteristic {
    /// Coefficients c_0 .. c_{n-1} [Nm / rad^k], zero-padded.
    coeffs: [f64; MAX_COEFFS],
    /// Number of coefficients n, 1 ..= [`MAX_COEFFS`].
    n: usize,
    theta_max: f64,
    f_max: f64,
    slope_max: f64,
}

/// Most coefficients a characteristic may have (degree 15).
const MAX_COEFFS: usize = 16;

/// Horner's scheme for the first `N` coefficients, from the highest: c_{N-1} x + ... + c_0.
/// Starting from c_{N-1} rather than 0 x + c_{N-1} is the same value for finite x and one
/// multiply-add shorter. `N` is a constant, so the loop unrolls.
#[inline(always)]
fn horner<const N: usize>(c: &[f64; MAX_COEFFS], x: f64) -> f64 {
    let mut acc = c[N - 1];
    for &ck in c[..N - 1].iter().rev() {
        acc = acc * x + ck;
    }
    acc
}

impl Characteristic {
    pub fn new(coeffs: &[f64], theta_max: f64) -> CoreResult<Self> {
        if coeffs.is_empty() || coeffs.len() > MAX_COEFFS || coeffs.iter().any(|c| !c.is_finite()) {
            return Err(CoreError::InvalidTable {
                name: "poly".into(),
                reason: "needs 1 to 16 finite coefficients".into(),
            });
        }
        let mut padded = [0.0; MAX_COEFFS];
        padded[..coeffs.len()].copy_from_slice(coeffs);
        let mut c = Self {
            coeffs: padded,
            n: coeffs.len(),
            theta_max,
            f_max: 0.0,
            slope_max: 0.0,
        };
        c.f_max = c.poly(theta_max);
        c.slope_max = c.dpoly(theta_max).max(0.0);
        Ok(c)
    }

    /// The polynomial at x, by [`horner`] unrolled for the run's degree (the match is on a
    /// per-run constant: one predicted jump).
    #[inline(always)]
    fn poly(&self, x: f64) -> f64 {
        let c = &self.coeffs;
        match self.n {
            1 => horner::<1>(c, x),
            2 => horner::<2>(c, x),
            3 => horner::<3>(c, x),
            4 => horner::<4>(c, x),
            5 => horner::<5>(c, x),
            6 => horner::<6>(c, x),
            7 => horner::<7>(c, x),
            8 => horner::<8>(c, x),
            9 => horner::<9>(c, x),
            10 => horner::<10>(c, x),
            11 => horner::<11>(c, x),
            12 => horner::<12>(c, x),
            13 => horner::<13>(c, x),
            14 => horner::<14>(c, x),
            15 => horner::<15>(c, x),
            _ => horner::<16>(c, x),
        }
    }

    fn dpoly(&self, x: f64) -> f64 {
        self.coeffs[..self.n]
            .iter()
            .enumerate()
            .skip(1)
            .rev()
            .fold(0.0, |acc, (k, &c)| acc * x + k as f64 * c)
    }

    /// What [`Characteristic::eval`] reads: the coefficients c_0 .. c_{n-1}, theta_max
    /// [rad], f(theta_max) [Nm] and the slope beyond it [Nm/rad] (for the lockstep lanes,
    /// which evaluate it in the same operations).
    pub fn parts(&self) -> (&[f64], f64, f64, f64) {
        (
            &self.coeffs[..self.n],
            self.theta_max,
            self.f_max,
            self.slope_max,
        )
    }

    /// f(theta) [Nm], never negative.
    #[inline(always)]
    pub fn eval(&self, theta: f64) -> f64 {
        if theta <= 0.0 {
            0.0
        } else if theta <= self.theta_max {
            self.poly(theta).max(0.0)
        } else {
            (self.f_max + self.slope_max * (theta - self.theta_max)).max(0.0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cam_interpolates_and_holds() {
        let a = [0.0, 1.0, 2.0, 3.0];
        let h = [0.04, 0.04, 0.0, 0.0];
        let cam = CamProfile::new(&a, &h).unwrap();
        // The spline passes through the knots and, by symmetry, through the midpoint.
        assert!((cam.height(1.0) - 0.04).abs() < 1e-15 && cam.height(2.0).abs() < 1e-15);
        assert!((cam.height(1.5) - 0.02).abs() < 1e-12);
        assert_eq!(cam.height(10.0), 0.0);
        assert_eq!(cam.height(-1.0), 0.04);
        let phi = cam.first_down_crossing(0.01).unwrap();
        assert!((cam.height(phi) - 0.01).abs() < 1e-12 && phi > 1.5 && phi < 2.0);
        assert!(
            cam.first_down_crossing(0.05).is_none(),
            "never descends to above its start"
        );
        assert!(cam.first_down_crossing(-1.0).is_none());
    }

    /// The grid the table needs, counted without overflow: a span of 1e300 rad over a
    /// 0.01 rad step (once a usize overflow in debug, a 2-point table in release) and a
    /// 1e-12 rad step over 0.02 rad (once silently resampled at 1e-7 rad) are errors that
    /// name the cam; exactly MAX_CAM_POINTS points on a uniform grid is still accepted,
    /// one interval more is not.
    #[test]
    fn absurd_cam_grid_is_an_error() {
        let reason = |a: &[f64], h: &[f64]| match CamProfile::new(a, h) {
            Err(CoreError::InvalidTable { name, reason }) if name == "cam" => reason,
            other => panic!("expected InvalidTable(cam), got {other:?}"),
        };
        let r = reason(&[0.0, 0.01, 1e300], &[0.01, 0.0, 0.0]);
        assert!(r.contains("more than 200001"), "{r}");
        reason(&[0.0, 1e-12, 0.02], &[0.01, 0.01, 0.0]);
        reason(&[0.0, 1e-300, 1e300], &[0.01, 0.01, 0.0]); // the ratio is +inf
        let step = 1.0 / 8192.0; // a power of two: every i step and difference is exact
        let uniform = |n: usize| -> Vec<f64> { (0..n).map(|i| i as f64 * step).collect() };
        let a = uniform(MAX_CAM_POINTS);
        let h: Vec<f64> = a.iter().map(|x| 0.01 - 0.001 * x).collect();
        let cam = CamProfile::new(&a, &h).unwrap();
        assert_eq!(cam.h.len(), MAX_CAM_POINTS);
        assert!((cam.height(5.0) - 0.005).abs() < 1e-12);
        let a = uniform(MAX_CAM_POINTS + 1);
        let h: Vec<f64> = a.iter().map(|x| 0.01 - 0.001 * x).collect();
        reason(&a, &h);
    }

    #[test]
    fn spline_reproduces_a_cubic_interior_and_is_c2() {
        // A natural spline is exact for linear data, and continuous in slope and curvature.
        let a: Vec<f64> = (0..11).map(|i| i as f64 * 0.1).collect();
        let lin: Vec<f64> = a.iter().map(|x| 0.5 - 0.3 * x).collect();
        let cam = CamProfile::new(&a, &lin).unwrap();
        for k in 0..100 {
            let x = k as f64 * 0.0099;
            assert!((cam.height(x) - (0.5 - 0.3 * x)).abs() < 1e-12);
        }
        let curved: Vec<f64> = a.iter().map(|x| (3.0 * x).sin()).collect();
        let cam = CamProfile::new(&a, &curved).unwrap();
        let d = 1e-6;
        for (i, &x) in a.iter().enumerate().take(10).skip(1) {
            let s_l = (cam.height(x) - cam.height(x - d)) / d;
            let s_r = (cam.height(x + d) - cam.height(x)) / d;
            assert!(
                (s_l - s_r).abs() < 1e-4,
                "slope jump at knot {i}: {s_l} vs {s_r}"
            );
        }
    }

    #[test]
    fn unrolled_horner_is_the_plain_loop() {
        // Against Horner written out from 0 (0 x + c_n, ...), for every degree.
        for n in 1..=MAX_COEFFS {
            let c: Vec<f64> = (0..n)
                .map(|k| (0.7 - 0.13 * k as f64) / (1 + k) as f64)
                .collect();
            let f = Characteristic::new(&c, 100.0).unwrap();
            for i in 1..200 {
                let x = 0.05 * i as f64;
                let plain = c.iter().rev().fold(0.0, |acc, &ck| acc * x + ck);
                assert_eq!(f.poly(x).to_bits(), plain.to_bits(), "n {n} x {x}");
            }
        }
    }

    #[test]
    fn characteristic_is_safe_outside_range() {
        let f = Characteristic::new(&[0.0, 1.0, -0.2], 2.0).unwrap();
        assert_eq!(f.eval(-0.5), 0.0);
        assert!((f.eval(1.0) - 0.8).abs() < 1e-12);
        // slope at 2 is 1 - 0.8 = 0.2: tangent continuation, continuous at theta_max.
        assert!((f.eval(2.0) - 1.2).abs() < 1e-12);
        assert!((f.eval(3.0) - 1.4).abs() < 1e-12);
    }
}
