//! The parabola method: constant acceleration per axis (no drag, no spin), each world coordinate a
//! least-squares quadratic in t over the latest [`ParabolaParams::window`] points, extrapolated to the
//! landing plane or the horizon. The simplest ballistic forecaster, and the one the others must beat.
//!
//! z's acceleration is fitted too ([`ParabolaParams::gravity`] `None`) unless a fixed -g is asked
//! for: on the training flights (tt-aarinkhadpe folds 0-3, jugglebot-throws sessions 3, 4, 7) the free
//! fit over a short window forecasts better than a fixed -g, which ignores drag (see [`DEFAULT`]).
//! Pure and fixed-size: no allocation beyond `out.samples`' capacity.
use crate::{FittedConstants, Landing, Method, Point, PredictError, PredictOptions, Prediction};

/// The window and the z acceleration of the parabola fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParabolaParams {
    /// Latest points fitted (at least 3).
    pub window: usize,
    /// `Some(g)`: z's acceleration held at `-g` (m/s^2), only its offset and slope fitted;
    /// `None`: fitted like x and y.
    pub gravity: Option<f64>,
}

/// What `Method::Parabola` uses: the latest 20 points, every acceleration fitted. Chosen by streaming
/// the training flights (tt folds 0-3, throws sessions 3, 4, 7) through `predict` for windows
/// {8, 10, 15, 20, 30} and free or fixed -g z; see the auto-parabola report in the repository history.
pub const DEFAULT: ParabolaParams = ParabolaParams {
    window: 20,
    gravity: None,
};

/// One coordinate's quadratic `c0 + c1 t + c2 t^2`, t from the latest point.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Quadratic {
    pub c: [f64; 3],
}

impl Quadratic {
    #[inline]
    pub fn eval(&self, t: f64) -> f64 {
        self.c[0] + t * (self.c[1] + t * self.c[2])
    }
}

/// Least-squares quadratics (x, y, z) of `points` (t relative to the latest point, positions relative
/// to it), and the RMS 3D residual. `Err` when the times cannot determine the fit.
pub fn fit(points: &[Point], gravity: Option<f64>) -> Result<([Quadratic; 3], f64), PredictError> {
    let n = points.len();
    if n < 3 {
        return Err(PredictError::Degenerate(format!(
            "the parabola needs at least 3 points, got {n}"
        )));
    }
    let last = points[n - 1];
    // Times scaled by the window's span so the normal equations are well conditioned.
    let span = last.t - points[0].t;
    if !(span > 0.0 && span.is_finite()) {
        return Err(PredictError::Degenerate(
            "the parabola's points span no time".into(),
        ));
    }
    let inv = 1.0 / span;
    let mut s = [0.0f64; 5]; // sums of u^k, k = 0..4
    let mut r = [[0.0f64; 3]; 3]; // per axis: sums of v u^k, k = 0..2
    let g_term = |u: f64| gravity.map_or(0.0, |g| -0.5 * g * (u * span).powi(2));
    for p in points {
        let u = (p.t - last.t) * inv;
        let v = [p.x - last.x, p.y - last.y, p.z - last.z - g_term(u)];
        let mut uk = 1.0;
        for sk in &mut s {
            *sk += uk;
            uk *= u;
        }
        for (axis, ra) in r.iter_mut().enumerate() {
            ra[0] += v[axis];
            ra[1] += v[axis] * u;
            ra[2] += v[axis] * u * u;
        }
    }
    let m = [[s[0], s[1], s[2]], [s[1], s[2], s[3]], [s[2], s[3], s[4]]];
    let det3 = det(&m);
    let det2 = s[0] * s[2] - s[1] * s[1];
    if !(det3.abs() > 1e-12 * s[0].powi(3) && det2.abs() > 1e-12 * s[0].powi(2)) {
        return Err(PredictError::Degenerate(
            "the parabola's points have too few distinct times".into(),
        ));
    }
    let mut q = [Quadratic::default(); 3];
    for axis in 0..3 {
        let rhs = r[axis];
        let c = if axis == 2 && gravity.is_some() {
            // Line fit of z + g t^2 / 2; the quadratic term is -g / 2.
            let c0 = (rhs[0] * s[2] - rhs[1] * s[1]) / det2;
            let c1 = (s[0] * rhs[1] - s[1] * rhs[0]) / det2;
            [c0, c1, 0.0]
        } else {
            // Cramer's rule on the 3x3 normal equations.
            let mut c = [0.0; 3];
            for (k, ck) in c.iter_mut().enumerate() {
                let mut mk = m;
                for row in 0..3 {
                    mk[row][k] = rhs[row];
                }
                *ck = det(&mk) / det3;
            }
            c
        };
        // Back to seconds and the latest point's origin.
        let origin = [last.x, last.y, last.z][axis];
        let mut c = [c[0] + origin, c[1] * inv, c[2] * inv * inv];
        if axis == 2
            && let Some(g) = gravity
        {
            c[2] = -0.5 * g;
        }
        q[axis] = Quadratic { c };
    }
    let mut rss = 0.0;
    for p in points {
        let t = p.t - last.t;
        rss += (q[0].eval(t) - p.x).powi(2)
            + (q[1].eval(t) - p.y).powi(2)
            + (q[2].eval(t) - p.z).powi(2);
    }
    Ok((q, (rss / n as f64).sqrt()))
}

fn det(m: &[[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// The parabola prediction of `points` (validated by the caller, at least `MIN_POINTS`): samples every
/// `opts.step` after the latest point until the first downward crossing of `z = opts.landing_z`
/// (inclusive, the crossing itself last) or the horizon. `out.constants`: all seed constants zero (they
/// do not apply), `heading` is the direction of the fitted horizontal velocity at the latest point,
/// `fit_rms` the RMS 3D residual over the fitted points.
pub fn predict_parabola(
    params: &ParabolaParams,
    points: &[Point],
    opts: &PredictOptions,
    out: &mut Prediction,
) -> Result<(), PredictError> {
    out.method = Method::Parabola;
    out.samples.clear();
    out.landing = None;
    let n = points.len();
    let window = &points[n - n.min(params.window.max(3))..];
    let (q, rms) = fit(window, params.gravity)?;
    let last = points[n - 1];
    out.constants = FittedConstants {
        heading: q[1].c[1].atan2(q[0].c[1]),
        fit_rms: rms,
        ..FittedConstants::default()
    };
    let landing_t = landing_time(&q[2], opts.landing_z, opts.horizon);
    let mut k = 1.0;
    loop {
        let t = k * opts.step;
        if t > opts.horizon * (1.0 + 1e-12) || landing_t.is_some_and(|tl| t >= tl) {
            break;
        }
        out.samples.push(Point::new(
            last.t + t,
            q[0].eval(t),
            q[1].eval(t),
            q[2].eval(t),
        ));
        k += 1.0;
    }
    if let Some(tl) = landing_t {
        let p = Point::new(last.t + tl, q[0].eval(tl), q[1].eval(tl), opts.landing_z);
        out.samples.push(p);
        out.landing = Some(Landing {
            point: p,
            time_to_landing: tl,
            uncertainty: None,
        });
    }
    Ok(())
}

/// First time in (0, horizon] where `z(t)` crosses `landing_z` going down, if any.
fn landing_time(z: &Quadratic, landing_z: f64, horizon: f64) -> Option<f64> {
    let [c0, b, a] = z.c;
    let c = c0 - landing_z;
    let roots: [Option<f64>; 2] = if a.abs() < 1e-12 {
        [(b.abs() > 0.0).then(|| -c / b), None]
    } else {
        let disc = b * b - 4.0 * a * c;
        if disc < 0.0 {
            [None, None]
        } else {
            // Numerically stable pair of roots.
            let sq = disc.sqrt();
            let qq = -0.5 * (b + b.signum() * sq);
            let r1 = if qq != 0.0 { c / qq } else { 0.0 };
            let r2 = qq / a;
            [Some(r1.min(r2)), Some(r1.max(r2))]
        }
    };
    roots
        .into_iter()
        .flatten()
        .filter(|&t| t > 0.0 && t <= horizon && t.is_finite())
        // Going down there: the slope is negative.
        .find(|&t| b + 2.0 * a * t < 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flight(n: usize, dt: f64, acc: [f64; 3]) -> Vec<Point> {
        (0..n)
            .map(|i| {
                let t = 10.0 + i as f64 * dt;
                let s = i as f64 * dt;
                Point::new(
                    t,
                    0.3 + 4.0 * s + 0.5 * acc[0] * s * s,
                    -0.2 + 1.0 * s + 0.5 * acc[1] * s * s,
                    0.8 + 2.0 * s + 0.5 * acc[2] * s * s,
                )
            })
            .collect()
    }

    #[test]
    fn a_noiseless_constant_acceleration_flight_is_predicted_exactly() {
        let acc = [-0.7, 0.4, -9.6];
        let pts = flight(40, 0.004, acc);
        let opts = PredictOptions {
            method: Method::Parabola,
            ..PredictOptions::default()
        };
        let mut out = Prediction::default();
        predict_parabola(&DEFAULT, &pts, &opts, &mut out).unwrap();
        assert_eq!(out.method, Method::Parabola);
        assert!(out.constants.fit_rms < 1e-12, "{}", out.constants.fit_rms);
        let truth = |t: f64| {
            let s = t - 10.0;
            [
                0.3 + 4.0 * s + 0.5 * acc[0] * s * s,
                -0.2 + s + 0.5 * acc[1] * s * s,
                0.8 + 2.0 * s + 0.5 * acc[2] * s * s,
            ]
        };
        for p in &out.samples {
            let e = truth(p.t);
            assert!(
                (p.x - e[0]).abs() < 1e-9 && (p.y - e[1]).abs() < 1e-9,
                "{p:?} vs {e:?}"
            );
            assert!(p.z >= -1e-9, "no sample under the landing plane: {p:?}");
        }
        // Landing: 0.8 + 2 s - 4.8 s^2 = 0 at the later root.
        let s_land = (2.0 + (4.0 + 4.0 * 4.8 * 0.8f64).sqrt()) / (2.0 * 4.8);
        let l = out.landing.expect("lands within the horizon");
        let s_last = 39.0 * 0.004;
        assert!(
            (l.time_to_landing - (s_land - s_last)).abs() < 1e-9,
            "{l:?}"
        );
        let e = truth(10.0 + s_land);
        assert!((l.point.x - e[0]).abs() < 1e-9 && l.point.z == 0.0, "{l:?}");
        assert_eq!(out.samples.last(), Some(&l.point));
        // Samples every step from the latest point.
        assert!((out.samples[0].t - (pts[39].t + 0.005)).abs() < 1e-12);
    }

    #[test]
    fn fixed_gravity_holds_z_acceleration_and_fits_the_rest() {
        let pts = flight(20, 0.01, [0.0, 0.0, -crate::units::G]);
        let (q, rms) = fit(&pts, Some(crate::units::G)).unwrap();
        assert!(rms < 1e-12);
        assert_eq!(q[2].c[2], -0.5 * crate::units::G);
        assert!(
            (q[2].c[1] - (2.0 - crate::units::G * 19.0 * 0.01)).abs() < 1e-9,
            "{q:?}"
        );
    }

    #[test]
    fn a_rising_ball_below_the_plane_lands_on_the_way_down_and_degenerate_times_are_refused() {
        // Below the plane and rising: the landing is the second (downward) crossing.
        let q = Quadratic {
            c: [-0.1, 3.0, -4.9],
        };
        let t = landing_time(&q, 0.0, 2.0).unwrap();
        assert!(q.eval(t).abs() < 1e-12 && 3.0 - 9.8 * t < 0.0, "{t}");
        assert_eq!(landing_time(&q, 1.0, 2.0), None, "never reaches 1 m");
        let same_t: Vec<Point> = (0..5)
            .map(|i| Point::new(1.0, i as f64, 0.0, 0.0))
            .collect();
        assert!(fit(&same_t, None).is_err());
    }
}
