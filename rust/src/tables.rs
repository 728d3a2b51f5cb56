//! Table inputs: the cam profile y_ref(cam angle) and the characteristic torque f(theta).

use crate::error::{CoreError, CoreResult};

/// Cam profile resampled on a uniform angle grid, so the time loop looks it up in O(1).
#[derive(Debug, Clone)]
pub struct CamProfile {
    /// Grid step [rad].
    d_phi: f64,
    inv_d_phi: f64,
    /// Heights on the grid [m].
    h: Vec<f64>,
}

impl CamProfile {
    /// `angle` [rad], strictly increasing from >= 0; `height` [m].
    pub fn new(angle: &[f64], height: &[f64]) -> CoreResult<Self> {
        let bad = |reason: &str| CoreError::InvalidTable { name: "cam".into(), reason: reason.into() };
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
        let min_step = angle.windows(2).map(|w| w[1] - w[0]).fold(f64::INFINITY, f64::min);
        let span = angle[angle.len() - 1];
        let n = ((span / min_step).ceil() as usize).clamp(2, 200_000);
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
        Ok(Self { d_phi, inv_d_phi: 1.0 / d_phi, h })
    }

    /// Height at cam angle `phi` [rad], held constant beyond the table ends [m].
    #[inline(always)]
    pub fn height(&self, phi: f64) -> f64 {
        let x = phi * self.inv_d_phi;
        if x <= 0.0 {
            return self.h[0];
        }
        let i = x as usize;
        if i + 1 >= self.h.len() {
            return self.h[self.h.len() - 1];
        }
        let w = x - i as f64;
        self.h[i] + w * (self.h[i + 1] - self.h[i])
    }

    /// First cam angle at which the profile crosses `y` going down [rad], if any.
    pub fn first_down_crossing(&self, y: f64) -> Option<f64> {
        self.h.windows(2).enumerate().find_map(|(i, w)| {
            (w[0] > y && w[1] <= y).then(|| (i as f64 + (w[0] - y) / (w[0] - w[1])) * self.d_phi)
        })
    }
}

/// Characteristic torque f(theta) [Nm], theta [rad] from the thread onset: a polynomial
/// with ascending coefficients on [0, theta_max], 0 before the onset, and the tangent line
/// beyond theta_max so nothing turns down or blows up outside the measured range.
#[derive(Debug, Clone)]
pub struct Characteristic {
    coeffs: Vec<f64>,
    theta_max: f64,
    f_max: f64,
    slope_max: f64,
}

impl Characteristic {
    pub fn new(coeffs: &[f64], theta_max: f64) -> CoreResult<Self> {
        if coeffs.is_empty() || coeffs.len() > 16 || coeffs.iter().any(|c| !c.is_finite()) {
            return Err(CoreError::InvalidTable {
                name: "poly".into(),
                reason: "needs 1 to 16 finite coefficients".into(),
            });
        }
        let mut c = Self { coeffs: coeffs.to_vec(), theta_max, f_max: 0.0, slope_max: 0.0 };
        c.f_max = c.poly(theta_max);
        c.slope_max = c.dpoly(theta_max).max(0.0);
        Ok(c)
    }

    #[inline(always)]
    fn poly(&self, x: f64) -> f64 {
        self.coeffs.iter().rev().fold(0.0, |acc, &c| acc * x + c)
    }

    fn dpoly(&self, x: f64) -> f64 {
        self.coeffs
            .iter()
            .enumerate()
            .skip(1)
            .rev()
            .fold(0.0, |acc, (k, &c)| acc * x + k as f64 * c)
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
        assert!((cam.height(1.5) - 0.02).abs() < 1e-12);
        assert_eq!(cam.height(10.0), 0.0);
        assert_eq!(cam.height(-1.0), 0.04);
        assert!((cam.first_down_crossing(0.01).unwrap() - 1.75).abs() < 1e-12);
        assert!(cam.first_down_crossing(-1.0).is_none());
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
