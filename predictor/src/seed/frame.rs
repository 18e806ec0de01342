//! The flight frame (x along the horizontal flight direction, z up, origin at the latest observed point,
//! t = 0 at the latest observed point) and the cubic state of seed Sec. 4.1.
//!
//! Working relative to the latest point keeps large absolute camera clocks and coordinates out of
//! `ln(t + c)` and `exp(c t)`, and makes every quantity here invariant to translation in space and time;
//! deriving the heading from the points makes it equivariant to rotation about the vertical.
use nalgebra::{Matrix4, Matrix4x3, Vector3};

use crate::{Point, PredictError};

/// Number of latest points the cubic state is fitted to (seed Sec. 3.5).
pub const STATE_POINTS: usize = 20;
/// Below this horizontal speed (m/s) the heading is undefined (vertical drop): the previous heading, or 0.
pub const HEADING_MIN_SPEED: f64 = 1e-6;

/// A horizontal rotation and a translation in space and time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightFrame {
    /// Radians from world +x towards world +y of the frame's x axis.
    pub heading: f64,
    cos: f64,
    sin: f64,
    /// World coordinates (and client clock) of the frame origin: the latest observed point.
    pub origin: Point,
}

impl FlightFrame {
    pub fn new(heading: f64, origin: Point) -> Self {
        let (sin, cos) = heading.sin_cos();
        Self {
            heading,
            cos,
            sin,
            origin,
        }
    }

    /// World point -> (t, x, y, z) in the frame.
    #[inline]
    pub fn to_frame(&self, p: &Point) -> [f64; 4] {
        let dx = p.x - self.origin.x;
        let dy = p.y - self.origin.y;
        [
            p.t - self.origin.t,
            self.cos * dx + self.sin * dy,
            -self.sin * dx + self.cos * dy,
            p.z - self.origin.z,
        ]
    }

    /// World-axis vector -> frame-axis vector (rotation only).
    #[inline]
    pub fn rotate_in(&self, v: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(
            self.cos * v.x + self.sin * v.y,
            -self.sin * v.x + self.cos * v.y,
            v.z,
        )
    }

    /// Frame (t, x, y, z) -> world point on the client clock.
    #[inline]
    pub fn to_world(&self, t: f64, x: f64, y: f64, z: f64) -> Point {
        Point {
            t: self.origin.t + t,
            x: self.origin.x + self.cos * x - self.sin * y,
            y: self.origin.y + self.sin * x + self.cos * y,
            z: self.origin.z + z,
        }
    }
}

/// Cubic least-squares state at the latest point: value and derivatives of the fitted cubics at t = 0,
/// in world axes relative to the latest observed point (so `pos` is the fit's offset from that point).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CubicState {
    pub pos: Vector3<f64>,
    pub vel: Vector3<f64>,
    pub acc: Vector3<f64>,
    pub jerk: Vector3<f64>,
}

impl CubicState {
    /// The same state in the axes of `frame` (rotation only).
    pub fn rotated(&self, frame: &FlightFrame) -> CubicState {
        CubicState {
            pos: frame.rotate_in(&self.pos),
            vel: frame.rotate_in(&self.vel),
            acc: frame.rotate_in(&self.acc),
            jerk: frame.rotate_in(&self.jerk),
        }
    }

    /// The 12 MLP features: position, velocity, acceleration, jerk (x, y, z each).
    pub fn features(&self) -> [f64; 12] {
        let mut f = [0.0; 12];
        for (k, v) in [&self.pos, &self.vel, &self.acc, &self.jerk]
            .into_iter()
            .enumerate()
        {
            f[3 * k] = v.x;
            f[3 * k + 1] = v.y;
            f[3 * k + 2] = v.z;
        }
        f
    }
}

/// Cubic least-squares fit of x, y, z against t over the latest `STATE_POINTS` points of
/// `points[..=latest]` (all if fewer; at least 4). Normal equations in the scaled time
/// `s = (t - t_latest) / span` in [-1, 0], solved by a 4x4 Cholesky on the stack: no allocation.
pub fn cubic_state(points: &[Point], latest: usize) -> Result<CubicState, PredictError> {
    let Some(last) = points.get(latest) else {
        return Err(PredictError::Degenerate(format!(
            "index {latest} is past the {} points",
            points.len()
        )));
    };
    let first = (latest + 1).saturating_sub(STATE_POINTS);
    let used = &points[first..=latest];
    if used.len() < 4 {
        return Err(PredictError::Degenerate(format!(
            "the cubic state needs 4 points, got {}",
            used.len()
        )));
    }
    let span = last.t - used[0].t;
    if !(span.is_finite() && span > 0.0) {
        return Err(PredictError::Degenerate(format!(
            "time span {span} s of the state points is not positive"
        )));
    }
    let mut m = Matrix4::<f64>::zeros();
    let mut rhs = Matrix4x3::<f64>::zeros();
    for p in used {
        let s = (p.t - last.t) / span;
        let pw = [1.0, s, s * s, s * s * s];
        let d = [p.x - last.x, p.y - last.y, p.z - last.z];
        for r in 0..4 {
            for c in 0..4 {
                m[(r, c)] += pw[r] * pw[c];
            }
            for (a, dv) in d.iter().enumerate() {
                rhs[(r, a)] += pw[r] * dv;
            }
        }
    }
    let Some(chol) = m.cholesky() else {
        return Err(PredictError::Degenerate(
            "the state points' times do not determine a cubic".into(),
        ));
    };
    let coef = chol.solve(&rhs);
    // Row k holds the s^k coefficients of (x, y, z); d^k/dt^k at s = 0 is k! coef_k / span^k.
    let row = |k: usize, scale: f64| Vector3::new(coef[(k, 0)], coef[(k, 1)], coef[(k, 2)]) * scale;
    let state = CubicState {
        pos: row(0, 1.0),
        vel: row(1, 1.0 / span),
        acc: row(2, 2.0 / (span * span)),
        jerk: row(3, 6.0 / (span * span * span)),
    };
    let all = [state.pos, state.vel, state.acc, state.jerk];
    if all.iter().any(|v| !v.iter().all(|c| c.is_finite())) {
        return Err(PredictError::Degenerate(
            "the cubic state is not finite".into(),
        ));
    }
    Ok(state)
}

/// Heading of the horizontal velocity (radians from world +x towards +y), or `fallback` when the
/// horizontal speed is below `HEADING_MIN_SPEED` (a vertical drop has no direction of flight).
pub fn heading_of(vel: &Vector3<f64>, fallback: f64) -> f64 {
    if vel.x.hypot(vel.y) > HEADING_MIN_SPEED {
        vel.y.atan2(vel.x)
    } else {
        fallback
    }
}

/// The flight frame at `points[latest]` and the cubic state in its axes.
pub fn frame_at(
    points: &[Point],
    latest: usize,
    fallback_heading: f64,
) -> Result<(FlightFrame, CubicState), PredictError> {
    let world = cubic_state(points, latest)?;
    let frame = FlightFrame::new(heading_of(&world.vel, fallback_heading), points[latest]);
    Ok((frame, world.rotated(&frame)))
}
