//! Flight physics written once: gravity, quadratic drag, Magnus force, spin decay, bounce with
//! restitution and friction. Used by the client's simulator and the predictor's physics baseline.
//! OWNER: client helper (ball catalogue, bounce, to be completed); the integrator API below is shared.
use nalgebra::Vector3;

use crate::units::G;

/// Aerodynamic constants of one ball, as accelerations per unit of state (SI):
/// `a = -g e_z - drag_k |v| v + magnus_k (spin x v)`, `d spin/dt = -spin_decay spin`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aero {
    /// 1/m: rho Cd A / (2 m).
    pub drag_k: f64,
    /// dimensionless per (rad/s * m/s -> m/s^2) factor: rho Cl A r / (2 m) folded into a linear model.
    pub magnus_k: f64,
    /// 1/s.
    pub spin_decay: f64,
}

/// The full state of a ball in flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BallState {
    pub pos: Vector3<f64>,
    pub vel: Vector3<f64>,
    /// Angular velocity, rad/s.
    pub spin: Vector3<f64>,
}

/// d(state)/dt: (velocity, acceleration, spin rate).
pub fn derivative(aero: &Aero, s: &BallState) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let speed = s.vel.norm();
    let acc = Vector3::new(0.0, 0.0, -G) - aero.drag_k * speed * s.vel + aero.magnus_k * s.spin.cross(&s.vel);
    (s.vel, acc, -aero.spin_decay * s.spin)
}

/// One classical Runge-Kutta step of `dt` seconds.
pub fn rk4_step(aero: &Aero, s: &BallState, dt: f64) -> BallState {
    let add = |s: &BallState, k: &(Vector3<f64>, Vector3<f64>, Vector3<f64>), h: f64| BallState {
        pos: s.pos + k.0 * h,
        vel: s.vel + k.1 * h,
        spin: s.spin + k.2 * h,
    };
    let k1 = derivative(aero, s);
    let k2 = derivative(aero, &add(s, &k1, dt / 2.0));
    let k3 = derivative(aero, &add(s, &k2, dt / 2.0));
    let k4 = derivative(aero, &add(s, &k3, dt));
    BallState {
        pos: s.pos + (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0) * (dt / 6.0),
        vel: s.vel + (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1) * (dt / 6.0),
        spin: s.spin + (k1.2 + 2.0 * k2.2 + 2.0 * k3.2 + k4.2) * (dt / 6.0),
    }
}
