//! Flight physics written once: gravity, quadratic drag, Magnus force, spin decay, bounce with
//! restitution and friction. Used by the client's simulator and the predictor's physics baseline.
//! OWNER: client helper (ball catalogue, bounce, to be completed); the integrator API below is shared.
use nalgebra::Vector3;

pub mod balls;
pub mod bounce;
pub mod fit;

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

/// Gravity along -z, m/s^2: the frame's z is the vertical.
pub const DOWN: Vector3<f64> = Vector3::new(0.0, 0.0, -G);

/// d(state)/dt: (velocity, acceleration, spin rate).
pub fn derivative(aero: &Aero, s: &BallState) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    derivative_in(aero, &DOWN, s)
}

/// [`derivative`] with gravity `gravity` (m/s^2, in the state's axes): for a frame whose z is not
/// the vertical.
pub fn derivative_in(
    aero: &Aero,
    gravity: &Vector3<f64>,
    s: &BallState,
) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let speed = s.vel.norm();
    let acc = gravity - aero.drag_k * speed * s.vel + aero.magnus_k * s.spin.cross(&s.vel);
    (s.vel, acc, -aero.spin_decay * s.spin)
}

/// One classical Runge-Kutta step of `dt` seconds.
pub fn rk4_step(aero: &Aero, s: &BallState, dt: f64) -> BallState {
    rk4_step_in(aero, &DOWN, s, dt)
}

/// [`rk4_step`] with gravity `gravity` (see [`derivative_in`]).
pub fn rk4_step_in(aero: &Aero, gravity: &Vector3<f64>, s: &BallState, dt: f64) -> BallState {
    let add = |s: &BallState, k: &(Vector3<f64>, Vector3<f64>, Vector3<f64>), h: f64| BallState {
        pos: s.pos + k.0 * h,
        vel: s.vel + k.1 * h,
        spin: s.spin + k.2 * h,
    };
    let k1 = derivative_in(aero, gravity, s);
    let k2 = derivative_in(aero, gravity, &add(s, &k1, dt / 2.0));
    let k3 = derivative_in(aero, gravity, &add(s, &k2, dt / 2.0));
    let k4 = derivative_in(aero, gravity, &add(s, &k3, dt));
    BallState {
        pos: s.pos + (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0) * (dt / 6.0),
        vel: s.vel + (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1) * (dt / 6.0),
        spin: s.spin + (k1.2 + 2.0 * k2.2 + 2.0 * k3.2 + k4.2) * (dt / 6.0),
    }
}

/// A flight integrated on a fixed time grid with bounces on the plane `z = contact_z` (the ball centre's
/// height at contact): `states[k]` is the state at `k * dt` after the start.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    pub dt: f64,
    pub states: Vec<BallState>,
    /// Times of the contacts (seconds after the start), in order.
    pub contacts: Vec<f64>,
}

/// Integrates `start` for `duration` seconds (or until the `max_contacts`-th contact, which ends the
/// flight at the grid point just before it) with RK4 steps of `dt`, bouncing on `z = contact_z`
/// with `bounce::bounce`. A contact inside a step is located by bisection of the step (to 1e-7 s), the
/// bounce applied there, and the step finished from it, so the grid stays exact.
pub fn integrate_flight(
    spec: &balls::BallSpec,
    start: &BallState,
    contact_z: f64,
    dt: f64,
    duration: f64,
    max_contacts: usize,
) -> Flight {
    let aero = spec.aero();
    let mut flight = Flight {
        dt,
        states: Vec::new(),
        contacts: Vec::new(),
    };
    if !(dt > 0.0 && dt.is_finite() && duration.is_finite() && duration >= 0.0) {
        return flight;
    }
    let steps = (duration / dt).floor() as usize;
    flight.states.reserve(steps + 1);
    let mut s = *start;
    flight.states.push(s);
    for k in 0..steps {
        let next = rk4_step(&aero, &s, dt);
        if next.pos.z >= contact_z || s.vel.z >= 0.0 && next.vel.z >= 0.0 {
            s = next;
            flight.states.push(s);
            continue;
        }
        // Contact inside this step: bisect for the time where z meets the plane.
        let (mut lo, mut hi) = (0.0, dt);
        while hi - lo > 1e-7 {
            let mid = 0.5 * (lo + hi);
            if rk4_step(&aero, &s, mid).pos.z >= contact_z {
                lo = mid
            } else {
                hi = mid
            }
        }
        let at = rk4_step(&aero, &s, hi);
        flight.contacts.push(k as f64 * dt + hi);
        if flight.contacts.len() >= max_contacts {
            break;
        }
        let mut bounced = bounce::bounce(&at, spec.radius, spec.inertia_factor, &spec.surface);
        bounced.pos.z = contact_z;
        s = rk4_step(&aero, &bounced, dt - hi);
        flight.states.push(s);
    }
    flight
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vacuum_drop_contacts_at_the_free_fall_time_and_rebounds_to_e_squared_height() {
        let spec = balls::BallSpec {
            drag_coefficient: 0.0,
            lift_slope: 0.0,
            ..balls::TENNIS
        };
        let r = spec.radius;
        let start = BallState {
            pos: Vector3::new(0.0, 0.0, 1.0 + r),
            vel: Vector3::zeros(),
            spin: Vector3::zeros(),
        };
        let flight = integrate_flight(&spec, &start, r, 0.001, 2.0, 2);
        let t_fall = (2.0 / G).sqrt();
        assert!(
            (flight.contacts[0] - t_fall).abs() < 1e-6,
            "{:?}",
            flight.contacts
        );
        let apex = flight
            .states
            .iter()
            .skip(500)
            .map(|s| s.pos.z)
            .fold(f64::MIN, f64::max);
        let e = spec.surface.restitution;
        assert!((apex - r - e * e).abs() < 1e-4, "apex {apex}");
        // The second contact ends the flight: two contacts, and no state below the plane.
        assert_eq!(flight.contacts.len(), 2);
        assert!(flight.states.iter().all(|s| s.pos.z >= r - 1e-9));
        assert!((flight.contacts[1] - flight.contacts[0] - 2.0 * e * t_fall).abs() < 1e-5);
    }
}
