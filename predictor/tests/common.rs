//! Flight generators shared by the predictor's tests (built in code: no data files).
#![allow(dead_code)]
use balltraj_predictor::Point;
use balltraj_predictor::model::{BallConstants, SeedModel};
use balltraj_predictor::physics::{Aero, BallState, rk4_step};
use nalgebra::Vector3;

/// Constants of the three closed forms in "flight time" tau (tau = 0 at the first point).
#[derive(Debug, Clone, Copy)]
pub struct ClosedForm {
    pub c_x1: f64,
    pub c_x2: f64,
    pub c_x3: f64,
    pub c_y1: f64,
    pub c_y2: f64,
    pub c_y3: f64,
    pub c_y4: f64,
    pub c_z1: f64,
    pub c_z2: f64,
    pub c_z3: f64,
    pub c_z4: f64,
}

impl ClosedForm {
    pub fn eval(&self, tau: f64) -> [f64; 3] {
        [
            self.c_x1 * (tau + self.c_x2).ln() + self.c_x3,
            self.c_y1 * (self.c_y2 * tau).exp() + self.c_y3 * tau + self.c_y4,
            self.c_z1 * (tau + self.c_z2).ln() + self.c_z3 * tau + self.c_z4,
        ]
    }

    /// A table-tennis-like flight: 8 m/s forwards, rising at 2.5 m/s from 1 m.
    /// `lateral`: c_y1; c_y3 is chosen so that dy/dtau = 0 at `tau_latest` (the predictor's heading is
    /// the direction of the horizontal velocity at the latest point).
    pub fn table_tennis(lateral: f64, tau_latest: f64) -> Self {
        let c_y2 = -1.5;
        let (vx0, c_x1) = (8.0, 10.0);
        let c_x2 = c_x1 / vx0;
        let c_z3 = -9.0;
        // v_z(0) = c_z1 / c_z2 + c_z3 = 2.5 and a_z(0) = -c_z1 / c_z2^2 = -g (roughly).
        let c_z2 = (2.5 - c_z3) / 9.8;
        let c_z1 = (2.5 - c_z3) * c_z2;
        Self {
            c_x1,
            c_x2,
            c_x3: -c_x1 * c_x2.ln(),
            c_y1: lateral,
            c_y2,
            c_y3: -lateral * c_y2 * (c_y2 * tau_latest).exp(),
            c_y4: -lateral,
            c_z1,
            c_z2,
            c_z3,
            c_z4: 1.0 - c_z1 * c_z2.ln(),
        }
    }

    /// The MLP targets (c_x3, c_y4, c_z4) in the flight frame at `tau_latest` (origin at the point).
    pub fn targets_at(&self, tau_latest: f64) -> [f64; 3] {
        let p = self.eval(tau_latest);
        [
            self.c_x3 - p[0],
            self.c_y4 - p[1],
            self.c_z4 + self.c_z3 * tau_latest - p[2],
        ]
    }

    pub fn ball(&self) -> BallConstants {
        BallConstants {
            c_y2: self.c_y2,
            c_z3: self.c_z3,
        }
    }
}

/// A rigid motion of the plane plus a time offset: world = R(heading) flight + offset.
#[derive(Debug, Clone, Copy)]
pub struct Placement {
    pub heading: f64,
    pub offset: [f64; 3],
    pub t0: f64,
}

impl Placement {
    pub const IDENTITY: Placement = Placement {
        heading: 0.0,
        offset: [0.0; 3],
        t0: 0.0,
    };
    pub fn place(&self, tau: f64, p: [f64; 3]) -> Point {
        let (s, c) = self.heading.sin_cos();
        Point::new(
            self.t0 + tau,
            self.offset[0] + c * p[0] - s * p[1],
            self.offset[1] + s * p[0] + c * p[1],
            self.offset[2] + p[2],
        )
    }
}

/// Points of a closed-form flight at `rate` Hz, `n` points from tau = 0.
pub fn closed_form_points(cf: &ClosedForm, place: &Placement, rate: f64, n: usize) -> Vec<Point> {
    (0..n)
        .map(|i| i as f64 / rate)
        .map(|tau| place.place(tau, cf.eval(tau)))
        .collect()
}

/// Simulated flight: gravity + quadratic drag integrated with RK4 at 1 kHz, sampled at `rate` Hz until
/// it falls below z = 0 (the returned points are all above). Also returns the true landing (t, x, y).
pub fn simulated_flight(
    aero: &Aero,
    pos: [f64; 3],
    vel: [f64; 3],
    rate: f64,
) -> (Vec<Point>, [f64; 3]) {
    let mut s = BallState {
        pos: Vector3::from(pos),
        vel: Vector3::from(vel),
        spin: Vector3::zeros(),
    };
    let dt = 1e-4;
    let every = (1.0 / rate / dt).round() as usize;
    let mut pts = vec![Point::new(0.0, pos[0], pos[1], pos[2])];
    let mut t = 0.0;
    let mut i = 0usize;
    loop {
        let next = rk4_step(aero, &s, dt);
        i += 1;
        if next.pos.z <= 0.0 {
            let u = s.pos.z / (s.pos.z - next.pos.z);
            let land = s.pos + (next.pos - s.pos) * u;
            return (pts, [t + u * dt, land.x, land.y]);
        }
        t += dt;
        s = next;
        if i.is_multiple_of(every) {
            pts.push(Point::new(t, s.pos.x, s.pos.y, s.pos.z));
        }
    }
}

pub fn model_with_targets(cf: &ClosedForm, targets: [f64; 3]) -> SeedModel {
    SeedModel::with_constant_targets("test_ball", cf.ball(), targets)
}
