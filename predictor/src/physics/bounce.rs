//! A bounce on a horizontal surface as one impulse: restitution along the normal, Coulomb friction
//! along the contact point's slip (sliding, or stopping at rolling when friction is enough), and the
//! spin change the tangential impulse implies. The rigid-ball model of Garwin (1969, "Kinematics of an
//! ultraelastic rough ball", Am. J. Phys. 37) without tangential elasticity, as used in Nakashima et
//! al. 2010 for table tennis.
use nalgebra::Vector3;

use super::BallState;

/// How a ball rebounds from one surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    /// Normal coefficient of restitution: v_n' = -e v_n.
    pub restitution: f64,
    /// Coulomb friction coefficient between ball and surface.
    pub friction: f64,
}

/// Applies the bounce of a ball of `radius` and inertia `inertia_factor * m r^2` on a surface with
/// upward normal +z. A ball that is not moving into the surface (v_z >= 0) is returned unchanged.
pub fn bounce(state: &BallState, radius: f64, inertia_factor: f64, surface: &Surface) -> BallState {
    let vn = state.vel.z;
    if vn >= 0.0 || radius <= 0.0 || inertia_factor <= 0.0 {
        return *state;
    }
    let normal = Vector3::z();
    let r_contact = -radius * normal;
    let v_tangential = Vector3::new(state.vel.x, state.vel.y, 0.0);
    // Velocity of the contact point relative to the surface (tangential part).
    let slip = v_tangential + state.spin.cross(&r_contact);
    let slip = Vector3::new(slip.x, slip.y, 0.0);
    let slip_speed = slip.norm();
    let mut out = *state;
    out.vel.z = -surface.restitution * vn;
    if slip_speed > 1e-12 {
        // Per unit mass: the normal impulse is (1 + e)|v_n|; friction gives at most mu times that, and a
        // tangential impulse j changes the slip by j (1 + 1 / inertia_factor), so rolling needs
        // slip / (1 + 1 / inertia_factor).
        let sliding = surface.friction * (1.0 + surface.restitution) * (-vn);
        let rolling = slip_speed / (1.0 + 1.0 / inertia_factor);
        let j = sliding.min(rolling);
        let impulse = -j * slip / slip_speed;
        out.vel += impulse;
        out.spin += r_contact.cross(&impulse) / (inertia_factor * radius * radius);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(vel: Vector3<f64>, spin: Vector3<f64>) -> BallState {
        BallState {
            pos: Vector3::zeros(),
            vel,
            spin,
        }
    }

    #[test]
    fn frictionless_bounce_reflects_the_normal_speed_times_e() {
        let s = state(Vector3::new(3.0, 1.0, -4.0), Vector3::zeros());
        let b = bounce(
            &s,
            0.02,
            2.0 / 3.0,
            &Surface {
                restitution: 0.8,
                friction: 0.0,
            },
        );
        assert_eq!(b.vel, Vector3::new(3.0, 1.0, 3.2));
        assert_eq!(b.spin, Vector3::zeros());
    }

    #[test]
    fn high_friction_ends_in_rolling_contact() {
        let r = 0.02;
        let s = state(Vector3::new(5.0, 0.0, -3.0), Vector3::zeros());
        let b = bounce(
            &s,
            r,
            2.0 / 3.0,
            &Surface {
                restitution: 0.9,
                friction: 10.0,
            },
        );
        let slip = b.vel + b.spin.cross(&Vector3::new(0.0, 0.0, -r));
        assert!(slip.x.abs() < 1e-12 && slip.y.abs() < 1e-12, "{slip:?}");
        // Thin shell: j = 5 / (1 + 3/2) = 2, so v' = 3 and the spin becomes 3 / r about +y (topspin).
        assert!((b.vel.x - 3.0).abs() < 1e-12);
        assert!((b.spin.y - 3.0 / r).abs() < 1e-9, "{:?}", b.spin);
    }

    #[test]
    fn sliding_bounce_loses_mu_times_the_normal_impulse() {
        let s = state(Vector3::new(10.0, 0.0, -2.0), Vector3::zeros());
        let b = bounce(
            &s,
            0.02,
            2.0 / 3.0,
            &Surface {
                restitution: 0.5,
                friction: 0.2,
            },
        );
        // j = 0.2 * 1.5 * 2 = 0.6 < rolling limit 4.
        assert!((b.vel.x - 9.4).abs() < 1e-12);
        assert_eq!(b.vel.z, 1.0);
        // Not moving into the surface: unchanged.
        let up = state(Vector3::new(1.0, 0.0, 1.0), Vector3::zeros());
        assert_eq!(
            bounce(
                &up,
                0.02,
                0.4,
                &Surface {
                    restitution: 0.5,
                    friction: 0.2
                }
            ),
            up
        );
    }
}
