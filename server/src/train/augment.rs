//! Data augmentation (seed Sec. 4.1: "a single trajectory may encompass numerous states ... data
//! diversity can be effectively increased through transformations such as translation and rotation"):
//! rigid motions of whole flights (rotation about the vertical, horizontal translation, a shift of the
//! clock). The pipeline adds late starts (copies that begin mid-flight) and optional tracking noise.
//!
//! Owns: the random draws and the geometry. Must not fit anything: the caller computes features and
//! targets of each transformed flight.
use balltraj_predictor::Point;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// How much augmentation to draw per flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentParams {
    /// Transformed copies per flight, besides the flight as recorded.
    pub copies: usize,
    /// Horizontal translation, uniform in [-t, t] metres per axis.
    pub max_translation_m: f64,
    /// Clock shift, uniform in [-s, s] seconds (camera clocks need not start at 0).
    pub max_time_shift_s: f64,
    /// Rotate copies about the vertical by a uniform angle in [0, 2 pi).
    pub rotate: bool,
    /// Every how many points one state is taken (1: every prefix).
    pub stride: usize,
    /// Probability that a copy starts mid-flight (tracking picked the ball up late).
    pub late_start_probability: f64,
    /// Gaussian tracking noise added to copies, metres per axis (0: none).
    pub noise_m: f64,
}

impl Default for AugmentParams {
    fn default() -> Self {
        Self {
            copies: 3,
            max_translation_m: 5.0,
            max_time_shift_s: 100.0,
            rotate: true,
            stride: 1,
            late_start_probability: 0.3,
            noise_m: 0.0,
        }
    }
}

/// A rigid motion of a flight: rotate about the vertical through the origin, then translate, then shift
/// the clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidMotion {
    pub angle: f64,
    pub dx: f64,
    pub dy: f64,
    pub dt: f64,
}

impl RigidMotion {
    pub const IDENTITY: RigidMotion = RigidMotion {
        angle: 0.0,
        dx: 0.0,
        dy: 0.0,
        dt: 0.0,
    };

    /// Draws a motion within `p`'s bounds.
    pub fn draw(p: &AugmentParams, rng: &mut ChaCha8Rng) -> Self {
        let angle = if p.rotate {
            rng.random_range(0.0..std::f64::consts::TAU)
        } else {
            0.0
        };
        let sym = |rng: &mut ChaCha8Rng, b: f64| {
            if b > 0.0 {
                rng.random_range(-b..b)
            } else {
                0.0
            }
        };
        let dx = sym(rng, p.max_translation_m);
        let dy = sym(rng, p.max_translation_m);
        let dt = sym(rng, p.max_time_shift_s);
        Self { angle, dx, dy, dt }
    }

    pub fn apply(&self, p: &Point) -> Point {
        let (s, c) = self.angle.sin_cos();
        Point::new(
            p.t + self.dt,
            c * p.x - s * p.y + self.dx,
            s * p.x + c * p.y + self.dy,
            p.z,
        )
    }

    pub fn apply_all(&self, points: &[Point]) -> Vec<Point> {
        points.iter().map(|p| self.apply(p)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn rigid_motion_rotates_then_translates_and_shifts_time() {
        let m = RigidMotion {
            angle: std::f64::consts::FRAC_PI_2,
            dx: 1.0,
            dy: -2.0,
            dt: 10.0,
        };
        let q = m.apply(&Point::new(0.5, 1.0, 0.0, 3.0));
        assert!((q.t - 10.5).abs() < 1e-12);
        assert!((q.x - 1.0).abs() < 1e-12, "{q:?}");
        assert!((q.y - -1.0).abs() < 1e-12, "{q:?}");
        assert_eq!(q.z, 3.0);
    }

    #[test]
    fn draws_stay_within_bounds_and_repeat_with_the_seed() {
        let p = AugmentParams {
            max_translation_m: 2.0,
            max_time_shift_s: 5.0,
            ..AugmentParams::default()
        };
        let draw = |seed| RigidMotion::draw(&p, &mut ChaCha8Rng::seed_from_u64(seed));
        for seed in 0..50 {
            let m = draw(seed);
            assert!(
                m.dx.abs() <= 2.0 && m.dy.abs() <= 2.0 && m.dt.abs() <= 5.0,
                "{m:?}"
            );
            assert!((0.0..std::f64::consts::TAU).contains(&m.angle), "{m:?}");
            assert_eq!(m, draw(seed));
        }
        let still = AugmentParams {
            max_translation_m: 0.0,
            max_time_shift_s: 0.0,
            rotate: false,
            ..p
        };
        assert_eq!(
            RigidMotion::draw(&still, &mut ChaCha8Rng::seed_from_u64(1)),
            RigidMotion::IDENTITY
        );
    }
}
